"""Host side the Gluon attention launchers share: which token tensors the kernels can read, the
asserts on them, and their TMA descriptors."""
from __future__ import annotations

import math

import torch
from triton.experimental.gluon import language as gl
from triton.experimental.gluon.nvidia.hopper import TensorDescriptor

from .._launch import MAX_GRID_YZ, tma_addressable

__all__ = ["GL_DTYPES", "supported", "check_tokens", "token_descriptor"]

GL_DTYPES = {torch.bfloat16: gl.bfloat16, torch.float16: gl.float16}
# The float32 accumulator the backward's dK/dV kernel may reduce dQ into (never a token).
_DESCRIPTOR_DTYPES = {**GL_DTYPES, torch.float32: gl.float32}


def supported(q: torch.Tensor) -> bool:
    """Whether tokens like ``q`` (``(B, S, H, D)``) can take the Gluon kernels: a CUDA tensor on
    a compute capability 9.0 device, bfloat16 or float16, D 64 or 128, TMA-addressable."""
    return (q.dim() == 4 and q.device.type == "cuda" and q.dtype in GL_DTYPES
            and q.shape[-1] in (64, 128) and torch.version.hip is None
            and torch.cuda.get_device_capability(q.device) == (9, 0)
            and (q.numel() == 0 or tma_addressable(q)))


def check_tokens(q, k, v, softmax_scale: float) -> None:
    """Asserts that q ``(B, S, H, D)`` and k, v ``(B, S, H_kv, D)`` (``H_kv`` dividing H) are
    tokens of one dtype (``GL_DTYPES``) and device, D 64 or 128, B and H within the grid, and
    that ``softmax_scale`` is finite and > 0 (TMA addressing aside)."""
    assert q.dim() == 4 and k.dim() == 4 and k.shape == v.shape, (q.shape, k.shape, v.shape)
    B, S, H, D = q.shape
    H_kv = k.shape[2]
    assert k.shape == (B, S, H_kv, D) and H_kv > 0 and H % H_kv == 0, (q.shape, k.shape)
    assert q.dtype in GL_DTYPES and k.dtype == v.dtype == q.dtype, (q.dtype, k.dtype, v.dtype)
    assert q.device == k.device == v.device, (q.device, k.device, v.device)
    assert math.isfinite(softmax_scale) and softmax_scale > 0, softmax_scale
    assert D in (64, 128), D
    assert B <= MAX_GRID_YZ and H <= MAX_GRID_YZ, (B, H)


def token_descriptor(x: torch.Tensor, rows: int, cols: int | None = None) -> TensorDescriptor:
    """4-D descriptor of a ``(B, S, H, D)`` tensor (16-bit tokens, or a float32 accumulator)
    with boxes ``[1, rows, 1, cols]`` (default ``cols``: D)."""
    box = [1, rows, 1, x.shape[-1] if cols is None else cols]
    layout = gl.NVMMASharedLayout.get_default_for(box, _DESCRIPTOR_DTYPES[x.dtype])
    return TensorDescriptor(x, list(x.shape), list(x.stride()), box, layout)
