"""Launcher of the Gluon attention backward (sm_90): no autograd; inputs validated with asserts
(``.tokens.supported`` says whether a tensor can take this path at all).

Three launches: the row statistics (``.backward_stats``: lse2, delta, padded), then dK/dV and
dQ (``.backward``). The gradients match ``..attention.launch.attention_backward``: ``(dq, dk,
dv)`` contiguous ``(B, S, H, D)`` in the tokens' dtype, with geometry with respect to the
unrotated q and k (the epilogues turn dq and dk back).
"""
from __future__ import annotations

import math

import torch

from .._launch import LOG2E, MAX_GRID_YZ, cdiv, device_guard, tma_addressable
from .backward import attention_bwd_dkdv_kernel, attention_bwd_dq_kernel
from .backward_stats import attention_bwd_stats_kernel
from .backward_tiles import GluonBackwardTiles, gluon_backward_tiles
from .geometry import check_geometry, geometry_args
from .tokens import GL_DTYPES, token_descriptor

__all__ = ["gluon_attention_backward"]


def _stats(dout, out, lse, dlse, rows: int, pad: int):
    """``(lse2, delta, S_PAD)``: ``lse log2(e)`` and ``rowsum(dout * out) - dlse``, ``(B, H,
    S_PAD)`` float32 with S rounded up to a multiple of ``pad`` (padding: +inf and 0)."""
    B, S, H, D = out.shape
    s_pad = cdiv(S, pad) * pad
    lse2, delta = (torch.empty((B, H, s_pad), dtype=torch.float32, device=out.device)
                   for _ in range(2))
    attention_bwd_stats_kernel[(s_pad // rows, H, B)](
        out, dout, lse, dlse if dlse is not None else lse, lse2, delta, S, s_pad,
        out.stride(0), out.stride(1), out.stride(2),
        dout.stride(0), dout.stride(1), dout.stride(2),
        HEAD_DIM=D, ROWS=rows, HAS_DLSE=dlse is not None, num_warps=4)
    return lse2, delta, s_pad


def _check(dout, q, k, v, out, lse, softmax_scale, dlse, geometry) -> None:
    assert q.dim() == 4 and q.shape == k.shape == v.shape == out.shape == dout.shape, (
        q.shape, k.shape, v.shape, out.shape, dout.shape)
    assert q.dtype in GL_DTYPES, q.dtype
    assert all(x.dtype == q.dtype for x in (k, v, out, dout)), "one token dtype"
    assert all(x.device == q.device for x in (k, v, out, dout, lse)), "one device"
    assert math.isfinite(softmax_scale) and softmax_scale > 0, softmax_scale
    B, S, H, D = q.shape
    assert D in (64, 128), D
    assert B <= MAX_GRID_YZ and H <= MAX_GRID_YZ, (B, H)
    assert lse.shape == (B, H, S) and lse.dtype == torch.float32 and lse.is_contiguous(), (
        lse.shape, lse.dtype, lse.stride())
    assert dlse is None or (dlse.shape == (B, H, S) and dlse.device == q.device), dlse
    check_geometry(q, geometry)


def gluon_attention_backward(dout: torch.Tensor, q: torch.Tensor, k: torch.Tensor,
                             v: torch.Tensor, out: torch.Tensor, lse: torch.Tensor,
                             softmax_scale: float, dlse: torch.Tensor | None = None,
                             tiles: GluonBackwardTiles | None = None, geometry=None):
    """Gradients of full softmax attention (q and k as the forward used them, rotated).

    Args:
        dout: ``(B, S, H, D)`` gradient of out.
        q, k, v: ``(B, S, H, D)``, one shape and dtype (bfloat16 or float16), D 64 or 128, any
            batch/sequence/head strides with the last dim contiguous and 16-byte aligned
            strides and base (``.tokens.supported``); dout and out likewise.
        out: ``(B, S, H, D)`` the forward's output. lse: ``(B, H, S)`` float32 contiguous, the
            forward's ``logsumexp(c q k^T, -1)`` (natural log).
        softmax_scale: ``c`` in ``softmax(c q k^T)``, finite and > 0.
        dlse: ``(B, H, S)`` gradient of lse (any float dtype), or None (lse not used).
        tiles: default ``gluon_backward_tiles(D, q.dtype, S)``.
        geometry: ``(rays, pose, ray_freqs, pose_freqs, num_views, interleaved)`` by which q
            and k were rotated (``paiworld.reference.geo_rope``; ``.geometry``): dq and dk are
            then the gradients with respect to the unrotated q and k. None: plain attention.

    Returns:
        ``(dq, dk, dv)``: ``(B, S, H, D)`` contiguous in q's dtype.
    """
    _check(dout, q, k, v, out, lse, softmax_scale, dlse, geometry)
    B, S, H, D = q.shape
    dq, dk, dv = (torch.empty((B, S, H, D), dtype=q.dtype, device=q.device) for _ in range(3))
    if B * S * H == 0:
        return dq, dk, dv
    assert all(tma_addressable(x) for x in (dout, q, k, v, out)), "not TMA-addressable"
    if tiles is None:
        tiles = gluon_backward_tiles(D, q.dtype, S)
    tiles.check(D, q.element_size())
    if dlse is not None:
        dlse = dlse.to(torch.float32).contiguous()
    scales = (softmax_scale * LOG2E, softmax_scale)
    with device_guard(q):
        pad = max(tiles.dkdv_block_m, tiles.dq_block_m, tiles.delta_rows)
        lse2, delta, s_pad = _stats(dout, out, lse, dlse, tiles.delta_rows, pad)
        cos, sin, stride_tb, stride_ts, interleaved = geometry_args(geometry, lse)
        common = (cos, sin, S, s_pad, stride_tb, stride_ts, *scales)
        ws = dict(WARP_SPECIALIZE=tiles.kernel == "ws", CONSUMER_REGS=tiles.consumer_regs,
                  PRODUCER_REGS=tiles.producer_regs, HAS_ROPE=geometry is not None,
                  INTERLEAVED=interleaved, maxnreg=tiles.maxnreg)
        m, n = tiles.dkdv_block_m, tiles.dkdv_block_n // tiles.parts
        attention_bwd_dkdv_kernel[(cdiv(S, tiles.dkdv_block_n), H, B)](
            *(token_descriptor(x, n) for x in (k, v, dk, dv)),
            token_descriptor(q, m), token_descriptor(dout, m), lse2, delta, *common,
            STAGES=tiles.dkdv_stages, num_warps=tiles.dkdv_warps, **ws)
        m, n = tiles.dq_block_m // tiles.parts, tiles.dq_block_n
        attention_bwd_dq_kernel[(cdiv(S, tiles.dq_block_m), H, B)](
            *(token_descriptor(x, m) for x in (q, dout, dq)),
            token_descriptor(k, n), token_descriptor(v, n), lse2, delta, *common,
            STAGES=tiles.dq_stages, num_warps=tiles.dq_warps, **ws)
    return dq, dk, dv
