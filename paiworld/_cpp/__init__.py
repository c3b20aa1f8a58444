"""The ``"cpp"`` backend: the C++ CPU kernels of ``csrc/``, built on first use, as
``torch.library`` ops.

``build`` compiles and caches the extension (``python -m paiworld._cpp build`` does it ahead
of use; the first call of the backend otherwise takes about a minute to compile, once per
version); ``ops`` registers the custom ops and holds the backend's ``geo_rope``,
``geo_rope_qk``, ``rope``, ``rope_qk``, ``qk_norm_rope`` and ``relation_loss``. Without a
usable compiler ``import paiworld`` still works: ``unavailable_reason()`` says why,
``backend="auto"`` falls back to the reference, and ``backend="cpp"`` raises
``paiworld.errors.BackendUnavailableError``.
"""
from __future__ import annotations

from types import ModuleType

from paiworld.errors import BackendUnavailableError

from . import ops
from .build import build_dir, main, unavailable_reason
from .ops import geo_rope, geo_rope_qk, relation_loss, rope, rope_qk

__all__ = ["unavailable_reason", "load", "build_dir", "main", "geo_rope", "geo_rope_qk",
           "rope", "rope_qk", "relation_loss"]


def load() -> ModuleType:
    """The backend's module (``paiworld._cpp.ops``: ``geo_rope``, ``geo_rope_qk``, ``rope``,
    ``rope_qk`` and ``relation_loss``) once the extension is built and loaded; raises
    ``BackendUnavailableError`` when the backend cannot run here."""
    reason = unavailable_reason()
    if reason is not None:
        raise BackendUnavailableError(f"the cpp backend is unavailable: {reason}")
    return ops
