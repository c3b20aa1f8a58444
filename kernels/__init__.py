"""Triton kernels of ``paiworld``, installed as the subpackage ``paiworld.kernels``.

One op per module; each exposes functions with the signatures of ``paiworld.reference``
(inputs already validated by ``paiworld.ops``). Modules are imported on first use through
``op_module``, so ``import paiworld`` neither imports triton nor touches a GPU.
"""
from __future__ import annotations

from types import ModuleType

__all__ = ["op_module"]


def op_module(op: str) -> ModuleType:
    """The kernel module implementing ``op`` (imports triton on first call). Plain import
    statements, not importlib, so that torch.compile traces the dispatch without a break."""
    if op in ("geo_rope", "geo_rope_qk"):
        from . import geo_rope as module
    elif op == "cross_view_attention":
        from . import cross_view_attention as module
    elif op == "relation_loss":
        from . import relation_loss as module
    else:
        raise KeyError(f"no Triton kernel module for op {op!r}")
    return module
