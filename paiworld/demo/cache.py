"""The demo's on-disk data cache and atomic file writes.

``load_or_build(directory, kind, settings, build)`` returns the flat ``dict[str, Tensor]``
stored under ``<directory>/<kind>-<key>.pt``, where the key hashes ``kind``, ``settings``
(every setting that changes the tensors), ``FORMAT`` and the paiworld and torch versions; on
a miss it calls ``build()`` and stores the result. A stored file holds its key and a CRC-32
of its tensors' bytes: a file that torch cannot read (truncated, garbage), whose key or
tensor names differ or whose bytes do not match their checksum is reported on stderr and
built again, never trusted. Files are written to a temporary name in the same directory and
moved into place with ``os.replace``, so readers (other runs, other ranks) see a whole file
or none. A cache that cannot be written (read-only, disk full) is reported and skipped.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import zlib
from typing import Callable

import torch

from paiworld._paths import cache_root
from paiworld._version import __version__

__all__ = ["FORMAT", "_brief", "atomic_save", "cache_key", "default_cache_dir", "load_or_build"]

FORMAT = 1  # layout of a cache file; part of every key


def default_cache_dir() -> str:
    """``$PAIWORLD_CACHE_DIR/demo`` (the root the C++ build cache also uses), else
    ``$XDG_CACHE_HOME/paiworld/demo``, else ``~/.cache/paiworld/demo``."""
    return str(cache_root() / "demo")


def cache_key(kind: str, settings: dict) -> str:
    """A 24-hex-digit hash of ``kind``, the JSON of ``settings``, ``FORMAT`` and the paiworld
    and torch versions."""
    text = json.dumps({"kind": kind, "format": FORMAT, "paiworld": __version__,
                       "torch": torch.__version__, "settings": settings},
                      sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def _brief(exc: BaseException) -> str:
    """``Type: first sentence`` of an exception (torch's load errors run to paragraphs)."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"{type(exc).__name__}: {text.split('. ')[0][:200]}"


def _warn(text: str) -> None:
    print(f"warning: {text}", file=sys.stderr, flush=True)


def atomic_save(obj, path: str) -> None:
    """``torch.save(obj)`` to ``path`` through a temporary file in its directory and
    ``os.replace``; the temporary file is removed when the write fails (the error is
    raised)."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    tmp = os.path.join(directory, f".{os.path.basename(path)}.{os.getpid()}.tmp")
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _digest(tensors: dict[str, torch.Tensor]) -> int:
    crc = 0
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        crc = zlib.crc32(f"{name}:{t.dtype}:{tuple(t.shape)};".encode(), crc)
        if t.numel():
            crc = zlib.crc32(memoryview(t.reshape(-1).view(torch.uint8).numpy()), crc)
    return crc


def _problem(blob, key: str) -> str | None:
    """Why a loaded cache file cannot be used, or None."""
    if not isinstance(blob, dict) or not isinstance(blob.get("tensors"), dict):
        return "not a paiworld demo cache file"
    if blob.get("key") != key:
        return f"stored key {blob.get('key')!r}, expected {key!r}"
    tensors = blob["tensors"]
    if sorted(tensors) != blob.get("names") or not all(
            isinstance(t, torch.Tensor) for t in tensors.values()):
        return "its tensors do not match its index"
    if _digest(tensors) != blob.get("crc32"):
        return "checksum mismatch"
    return None


def _load(path: str, key: str) -> dict[str, torch.Tensor] | None:
    if not os.path.exists(path):
        return None
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        problem = _problem(blob, key)
    except Exception as exc:   # any unreadable file is rebuilt, whatever torch.load raised
        problem = _brief(exc)
    if problem is not None:
        _warn(f"ignoring the unusable data cache file {path} ({problem}); building it again")
        return None
    return blob["tensors"]


def load_or_build(directory: str | None, kind: str, settings: dict,
                  build: Callable[[], dict[str, torch.Tensor]], *,
                  write: bool = True) -> tuple[dict[str, torch.Tensor], str | None]:
    """The tensors cached for ``(kind, settings)`` in ``directory``, else ``build()``'s.

    Args:
        directory: the cache directory; None disables the cache (``build()`` is returned).
        kind: a file-name prefix (``"clips"``, ``"teacher"``); part of the key.
        settings: JSON-serialisable values of every setting that changes the tensors.
        build: makes the tensors, a flat ``dict[str, Tensor]`` (stored on the CPU).
        write: store a built result (False: only read, e.g. on the non-zero ranks).

    Returns:
        ``(tensors, path)``: ``path`` is the file they were loaded from, None when built.
    """
    if directory is None:
        return build(), None
    key = cache_key(kind, settings)
    path = os.path.join(directory, f"{kind}-{key}.pt")
    tensors = _load(path, key)
    if tensors is not None:
        return tensors, path
    tensors = {k: v.detach().cpu() for k, v in build().items()}
    if write:
        blob = {"key": key, "kind": kind, "settings": json.loads(json.dumps(settings,
                                                                            default=str)),
                "names": sorted(tensors), "crc32": _digest(tensors), "tensors": tensors}
        try:
            atomic_save(blob, path)
        except OSError as exc:
            _warn(f"could not write the data cache file {path} ({exc}); continuing without it")
    return tensors, None
