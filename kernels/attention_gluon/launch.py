"""Launcher of the Gluon attention forward (sm_90): no autograd; inputs validated with asserts
(``supported`` says whether a tensor can take this path at all).

The outputs match ``..attention.launch.attention_forward`` for plain attention: out
``(B, S, H, D)`` contiguous in the tokens' dtype and lse ``(B, H, S)`` float32 contiguous
(natural log), so the Triton backward can consume them.
"""
from __future__ import annotations

import math

import torch
import triton
from triton.experimental.gluon import language as gl
from triton.experimental.gluon.nvidia.hopper import TensorDescriptor

from .._launch import device_guard
from .forward import attention_fwd_pipelined_kernel, attention_fwd_ws_kernel
from .tiles import GluonAttentionTiles, gluon_attention_tiles

__all__ = ["gluon_attention_forward", "supported"]

_LOG2E = 1.4426950408889634
_GL_DTYPES = {torch.bfloat16: gl.bfloat16, torch.float16: gl.float16}
# CUDA caps grid axes 1 and 2 (heads, batch) at 65535 programs.
_MAX_GRID_YZ = 65535


def _tma_addressable(x: torch.Tensor) -> bool:
    """16-byte aligned base and strides, last dim contiguous (what a TMA descriptor needs)."""
    size = x.element_size()
    return (x.data_ptr() % 16 == 0 and x.stride(-1) == 1
            and all(st > 0 and st * size % 16 == 0 for st in x.stride()[:-1]))


def supported(q: torch.Tensor) -> bool:
    """Whether tokens like ``q`` (``(B, S, H, D)``) can take the Gluon forward: a CUDA tensor on
    a compute capability 9.0 device, bfloat16 or float16, D 64 or 128, TMA-addressable."""
    return (q.dim() == 4 and q.device.type == "cuda" and q.dtype in _GL_DTYPES
            and q.shape[-1] in (64, 128) and torch.version.hip is None
            and torch.cuda.get_device_capability(q.device) == (9, 0)
            and (q.numel() == 0 or _tma_addressable(q)))


def _descriptor(x: torch.Tensor, rows: int) -> TensorDescriptor:
    """4-D descriptor of a ``(B, S, H, D)`` tensor with boxes ``[1, rows, 1, D]``."""
    box = [1, rows, 1, x.shape[-1]]
    layout = gl.NVMMASharedLayout.get_default_for(box, _GL_DTYPES[x.dtype])
    return TensorDescriptor(x, list(x.shape), list(x.stride()), box, layout)


def gluon_attention_forward(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                            softmax_scale: float, tiles: GluonAttentionTiles | None = None):
    """Plain full softmax attention forward (q and k already rotated).

    Args:
        q, k, v: ``(B, S, H, D)``, one shape and dtype (bfloat16 or float16), D 64 or 128, any
            batch/sequence/head strides with the last dim contiguous and 16-byte aligned
            strides and base (``supported``).
        softmax_scale: ``c`` in ``softmax(c q k^T)``, finite and > 0.
        tiles: default ``gluon_attention_tiles(D, q.dtype, S)``.

    Returns:
        ``(out, lse)``: out ``(B, S, H, D)`` contiguous in q's dtype, lse ``(B, H, S)`` float32
        contiguous, ``lse = logsumexp(c q k^T, -1)`` (natural log).
    """
    assert q.dim() == 4 and q.shape == k.shape == v.shape, (q.shape, k.shape, v.shape)
    assert q.dtype in _GL_DTYPES and k.dtype == v.dtype == q.dtype, (q.dtype, k.dtype, v.dtype)
    assert q.device == k.device == v.device, (q.device, k.device, v.device)
    assert math.isfinite(softmax_scale) and softmax_scale > 0, softmax_scale
    B, S, H, D = q.shape
    assert D in (64, 128), D
    assert B <= _MAX_GRID_YZ and H <= _MAX_GRID_YZ, (B, H)
    out = torch.empty((B, S, H, D), dtype=q.dtype, device=q.device)
    lse = torch.empty((B, H, S), dtype=torch.float32, device=q.device)
    if B * S * H == 0:
        return out, lse
    assert all(_tma_addressable(x) for x in (q, k, v)), "q, k, v: not TMA-addressable"
    if tiles is None:
        tiles = gluon_attention_tiles(D, q.dtype, S)
    descs = (_descriptor(q, tiles.q_rows), _descriptor(k, tiles.block_n),
             _descriptor(v, tiles.block_n), _descriptor(out, tiles.q_rows))
    grid = (triton.cdiv(S, tiles.block_m), H, B)
    qk_scale = softmax_scale * _LOG2E
    with device_guard(q):
        if tiles.kernel == "ws":
            attention_fwd_ws_kernel[grid](
                *descs, lse, S, qk_scale, STAGES=tiles.stages, CONSUMERS=tiles.consumers,
                PINGPONG=tiles.pingpong, CONSUMER_REGS=tiles.consumer_regs,
                PRODUCER_REGS=tiles.producer_regs, num_warps=tiles.num_warps,
                maxnreg=tiles.maxnreg)
        else:
            attention_fwd_pipelined_kernel[grid](*descs, lse, S, qk_scale, STAGES=tiles.stages,
                                                 num_warps=tiles.num_warps)
    return out, lse
