"""Triton kernels of ``paiworld``, installed as the subpackage ``paiworld.kernels``.

One op per module; each exposes functions with the signatures of ``paiworld.reference``
(inputs already validated by ``paiworld.ops``). Modules are imported on first use through
``op_module``, so ``import paiworld`` neither imports triton nor touches a GPU.
"""
from __future__ import annotations

import importlib
from types import ModuleType

__all__ = ["op_module"]

_OP_MODULES = {
    "geo_rope": "geo_rope",
    "geo_rope_qk": "geo_rope",
    "cross_view_attention": "cross_view_attention",
    "relation_loss": "relation_loss",
}


def op_module(op: str) -> ModuleType:
    """The kernel module implementing ``op`` (imports triton on first call)."""
    return importlib.import_module(f"{__name__}.{_OP_MODULES[op]}")
