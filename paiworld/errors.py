"""Exceptions of ``paiworld`` (a leaf module: every layer may raise them without import cycles)."""
from __future__ import annotations

__all__ = ["BackendUnavailableError"]


class BackendUnavailableError(RuntimeError):
    """The requested backend is not built, not installed, or not usable for the tensors' device."""
