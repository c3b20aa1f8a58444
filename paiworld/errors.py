"""Exceptions of ``paiworld`` (a leaf module: every layer may raise them without import cycles)."""
from __future__ import annotations

__all__ = ["BackendUnavailableError", "double_backward_error"]


class BackendUnavailableError(RuntimeError):
    """The requested backend is not built, not installed, or not usable for the tensors' device."""


def double_backward_error(op: str, backend: str) -> RuntimeError:
    """The error of a backward that was asked to build a graph of its own (``create_graph``):
    the ``backend``'s gradient of ``op`` is not differentiable again."""
    return RuntimeError(f"{op}: double backward (create_graph=True) through the {backend} "
                        "backend is not supported; use backend='reference' for second-order "
                        "gradients")
