"""Triton kernels of ``paiworld``, installed as the subpackage ``paiworld.kernels``.

One op per module; each exposes functions with the signatures of ``paiworld.reference``
(inputs already validated by ``paiworld.ops``). Modules are imported on first use, so
``import paiworld`` neither imports triton nor touches a GPU.
"""
from __future__ import annotations

import importlib

__all__ = ["geo_rope", "geo_rope_qk", "cross_view_attention", "relation_loss"]

_OP_MODULES = {
    "geo_rope": "geo_rope",
    "geo_rope_qk": "geo_rope",
    "cross_view_attention": "cross_view_attention",
    "relation_loss": "relation_loss",
}


def __getattr__(name: str):
    if name not in _OP_MODULES:
        raise AttributeError(f"module 'paiworld.kernels' has no attribute {name!r}")
    module = importlib.import_module(f"{__name__}.{_OP_MODULES[name]}")
    return getattr(module, name)
