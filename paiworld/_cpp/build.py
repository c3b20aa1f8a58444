"""Build, cache and load the C++ CPU kernels of ``csrc/``.

The extension is compiled by ``torch.utils.cpp_extension.load`` (ninja) the first time the
backend is asked for, or ahead of time with ``python -m paiworld._cpp build``. It is cached in
``$PAIWORLD_CACHE_DIR/cpp/<key>`` (default ``~/.cache/paiworld/cpp/<key>``), where the key
names the paiworld, torch and Python versions and the CPU capability and ends with a hash of
the sources and compiler flags, so any change rebuilds into a new directory. Concurrent
builds are serialised by an ``fcntl`` lock; a cached load imports the library directly (no
compiler, no ninja, no output). Without a usable compiler ``unavailable_reason()`` says why.
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import os
import platform
import shlex
import shutil
import sys
import threading
from pathlib import Path
from types import ModuleType

import torch

from paiworld._paths import cache_root
from paiworld._version import __version__
from paiworld.errors import BackendUnavailableError

__all__ = ["unavailable_reason", "extension", "build_dir", "main"]

_EXT_NAME = "paiworld_cpp"
_SOURCES = ("geo_rope.cpp", "rope.cpp", "qk_norm_rope.cpp", "relation_loss.cpp",
            "bindings.cpp")
_HEADERS = ("paiworld_cpu.h", "rotary.h")
_MARKER = "build.ok"


def _source_dir() -> Path:
    """``csrc/``: ``paiworld/csrc`` in an installed wheel, the repository's in a source tree."""
    here = Path(__file__).resolve().parent.parent  # the paiworld package directory
    for candidate in (here / "csrc", here.parent / "csrc"):
        if all((candidate / f).is_file() for f in _SOURCES + _HEADERS):
            return candidate
    raise FileNotFoundError(f"the C++ sources {_SOURCES + _HEADERS} are not installed "
                            f"(looked in {here / 'csrc'} and {here.parent / 'csrc'})")


def _cflags() -> list[str]:
    """-O3; OpenMP (at::parallel_for's threads and ``omp simd`` reductions); no FMA contraction
    (products round like the eager reference's); no errno and no FP traps, as PyTorch builds,
    so branches on floats if-convert and the loops vectorise; and the vector ISA PyTorch itself
    dispatches to on this CPU (part of the cache key)."""
    flags = ["-O3", "-fopenmp", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math"]
    if platform.machine().lower() in ("x86_64", "amd64"):
        capability = torch.backends.cpu.get_cpu_capability()
        if capability in ("AVX2", "AVX512"):
            flags += ["-mavx2", "-mfma", "-mf16c"]
        if capability == "AVX512":
            flags += ["-mavx512f", "-mavx512bw", "-mavx512vl", "-mavx512dq"]
    return flags


def _key() -> str:
    digest = hashlib.sha256()
    src = _source_dir()
    for name in sorted(_SOURCES + _HEADERS):
        digest.update(name.encode() + b"\0" + (src / name).read_bytes() + b"\0")
    digest.update(" ".join(_cflags()).encode())
    capability = torch.backends.cpu.get_cpu_capability().lower()
    py = f"{sys.version_info.major}{sys.version_info.minor}"
    return (f"paiworld-{__version__}_torch-{torch.__version__}_py{py}_{capability}_"
            f"{digest.hexdigest()[:16]}")


def build_dir() -> Path:
    """Where this paiworld, torch and source version's extension is (or will be) built."""
    return cache_root() / "cpp" / _key()


def _toolchain_problem() -> str | None:
    cxx = os.environ.get("CXX", "c++")
    argv = shlex.split(cxx)
    if not argv or shutil.which(argv[0]) is None:
        return (f"no C++ compiler found (CXX={cxx!r} is not an executable); install g++ or "
                "clang++, or point CXX at one")
    if shutil.which("ninja") is None:
        return "ninja is not installed (pip install ninja)"
    return None


@contextlib.contextmanager
def _file_lock(path: Path):
    """An exclusive ``flock`` on ``path``: one process builds, the others wait for it."""
    import fcntl

    with open(path, "a") as handle:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


def _import_library(path: Path) -> ModuleType:
    import importlib.util

    spec = importlib.util.spec_from_file_location(_EXT_NAME, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class _Unavailable(Exception):
    """The cpp backend cannot be built or loaded here; the message says why."""


def _compile(directory: Path) -> ModuleType:
    from torch.utils import cpp_extension

    src = _source_dir()
    print(f"paiworld: compiling the C++ CPU kernels into {directory} (once per version, "
          "about a minute)", file=sys.stderr, flush=True)
    try:
        module = cpp_extension.load(
            name=_EXT_NAME,
            sources=[str(src / f) for f in _SOURCES],
            extra_cflags=_cflags(),
            extra_ldflags=["-fopenmp"],
            build_directory=str(directory),
            verbose=False,
        )
    except Exception as err:  # the compiler's own message, shortened to its end
        message = str(err).strip()
        if len(message) > 4000:
            message = "..." + message[-4000:]
        raise _Unavailable(f"build failed: {message}") from err
    tmp = directory / (_MARKER + ".tmp")
    tmp.write_text(f"{_key()} {_digest(directory / f'{_EXT_NAME}.so')}\n")
    os.replace(tmp, directory / _MARKER)
    return module


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _built(directory: Path) -> bool:
    """The library is there and is the file its build finished: the marker, written last,
    holds its digest. A build killed mid-write or a full disk can leave a truncated library,
    which would crash the process on import."""
    library, marker = directory / f"{_EXT_NAME}.so", directory / _MARKER
    if not (marker.is_file() and library.is_file()):
        return False
    fields = marker.read_text().split()
    return len(fields) == 2 and fields[1] == _digest(library)


def _load_extension() -> ModuleType:
    directory = build_dir()
    if _built(directory):
        return _import_library(directory / f"{_EXT_NAME}.so")
    problem = _toolchain_problem()
    if problem is not None:
        raise _Unavailable(problem)
    directory.mkdir(parents=True, exist_ok=True)
    with _file_lock(directory.parent / f"{directory.name}.lock"):
        if _built(directory):  # another process built it meanwhile
            return _import_library(directory / f"{_EXT_NAME}.so")
        # Whatever an unfinished build left (a truncated library, objects) goes: ninja would
        # take a library newer than its objects for a finished one.
        shutil.rmtree(directory)
        directory.mkdir()
        return _compile(directory)


@dataclasses.dataclass
class _State:
    """The outcome of the process's first build-or-load attempt, kept for its lifetime."""

    resolved: bool = False
    module: ModuleType | None = None
    reason: str | None = None


_state = _State()
_state_lock = threading.Lock()


# A constant for the life of the process: torch.compile calls it once while tracing (the
# first call's build and lock run then, eagerly) and keeps the answer in the graph.
@torch.compiler.assume_constant_result
def unavailable_reason() -> str | None:
    """Why the cpp backend cannot run here, or None when it can.

    The first call builds the extension if it is not cached (about a minute), then loads it;
    the answer is kept for the life of the process.
    """
    if not _state.resolved:
        with _state_lock:
            if not _state.resolved:
                try:
                    _state.module = _load_extension()
                except _Unavailable as err:
                    _state.reason = str(err)
                except Exception as err:  # a broken cache or environment: report, don't raise
                    _state.reason = f"could not load the C++ extension: {type(err).__name__}: {err}"
                _state.resolved = True
    return _state.reason


def extension() -> ModuleType:
    """The loaded C++ extension; raises ``paiworld.errors.BackendUnavailableError`` when the
    backend cannot run here (``unavailable_reason`` says why)."""
    reason = unavailable_reason()
    if reason is not None:
        raise BackendUnavailableError(f"the cpp backend is unavailable: {reason}")
    return _state.module


def main(argv: list[str] | None = None) -> int:
    """``python -m paiworld._cpp build``: build (or find) the extension, print where it is."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m paiworld._cpp",
                                     description="Build the paiworld C++ CPU kernels ahead of use.")
    parser.add_argument("command", choices=["build"])
    parser.parse_args(argv)
    reason = unavailable_reason()
    if reason is not None:
        print(f"paiworld: the cpp backend is unavailable: {reason}", file=sys.stderr)
        return 1
    print(build_dir())
    return 0


