"""Loader of the C++ CPU kernels in ``csrc/`` (the ``"cpp"`` backend).

The extension is not part of this build yet: the backend reports itself unavailable, and
asking for it explicitly raises ``paiworld.ops.BackendUnavailableError``.
"""
from __future__ import annotations

from types import ModuleType

__all__ = ["unavailable_reason", "load"]


def unavailable_reason() -> str | None:
    """Why the cpp backend cannot run here, or None when it can."""
    return "the C++ extension is not part of this build"


def load() -> ModuleType:
    """The built extension module; raises RuntimeError when it is unavailable."""
    raise RuntimeError(unavailable_reason())
