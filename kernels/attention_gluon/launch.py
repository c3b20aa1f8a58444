"""Launcher of the Gluon attention forward (sm_90): no autograd; inputs validated with asserts
(``supported`` says whether a tensor can take this path at all).

The outputs match ``..attention.launch.attention_forward``: out ``(B, S, H, D)`` contiguous in
the tokens' dtype and lse ``(B, H, S)`` float32 contiguous (natural log), and with geometry the
rotated q and k where asked, so the Triton backward can consume them. With geometry k goes
through the Geo-RoPE kernel (``..geo_rope.launch.geo_rope_forward``) and the attention kernel
rotates each Q tile itself (``HAS_ROPE``).
"""
from __future__ import annotations

import math

import torch

from .._launch import LOG2E, MAX_GRID_YZ, cdiv, device_guard, tma_addressable
from ..geo_rope.launch import geo_rope_forward
from .forward import attention_fwd_ws_kernel
from .geometry import check_geometry, geometry_args
from .tiles import GluonAttentionTiles, gluon_attention_tiles
from .tokens import GL_DTYPES, supported, token_descriptor

__all__ = ["gluon_attention_forward", "supported"]


def _check_inputs(q, k, v, softmax_scale: float, geometry, save_rotated: bool) -> None:
    """Asserts on the arguments of ``gluon_attention_forward`` (TMA addressing aside)."""
    assert q.dim() == 4 and k.shape == v.shape, (q.shape, k.shape, v.shape)
    assert k.dim() == 4 and k.shape[:2] == q.shape[:2] and k.shape[3] == q.shape[3], k.shape
    assert q.shape[2] % max(k.shape[2], 1) == 0, (q.shape, k.shape)  # GQA: whole groups
    assert q.dtype in GL_DTYPES and k.dtype == v.dtype == q.dtype, (q.dtype, k.dtype, v.dtype)
    assert q.device == k.device == v.device, (q.device, k.device, v.device)
    assert math.isfinite(softmax_scale) and softmax_scale > 0, softmax_scale
    B, S, H, D = q.shape
    assert D in (64, 128), D
    assert B <= MAX_GRID_YZ and H <= MAX_GRID_YZ, (B, H)
    assert geometry is not None or not save_rotated, "save_rotated: rotated by what geometry?"
    check_geometry(q, geometry)


def _launch(q, k, v, out, lse, q_rot, softmax_scale: float, tiles: GluonAttentionTiles,
            geometry) -> None:
    """One launch of the kernel on TMA-addressable q, k, v (k rotated where geometry is given);
    ``q_rot`` None: the rotated Q tiles are not stored."""
    B, S, H, D = q.shape
    rows = tiles.q_rows
    o_desc = token_descriptor(out, rows)
    descs = (token_descriptor(q, rows), token_descriptor(k, tiles.block_n),
             token_descriptor(v, tiles.block_n), o_desc,
             o_desc if q_rot is None else token_descriptor(q_rot, rows))
    cos, sin, stride_tb, stride_ts, interleaved = geometry_args(geometry, lse)
    grid = (cdiv(S, tiles.block_m), H, B)
    attention_fwd_ws_kernel[grid](
        *descs, lse, cos, sin, S, stride_tb, stride_ts, softmax_scale * LOG2E,
        STAGES=tiles.stages, CONSUMERS=tiles.consumers, KV_GROUP=H // k.shape[2],
        PINGPONG=tiles.pingpong,
        HAS_ROPE=geometry is not None, INTERLEAVED=interleaved, SAVE_Q_ROT=q_rot is not None,
        CONSUMER_REGS=tiles.consumer_regs, PRODUCER_REGS=tiles.producer_regs,
        num_warps=tiles.num_warps, maxnreg=tiles.maxnreg)


def gluon_attention_forward(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                            softmax_scale: float, tiles: GluonAttentionTiles | None = None,
                            geometry=None, save_rotated: bool = False):
    """Full softmax attention forward of q and k as given, or rotated by Geo-RoPE.

    Args:
        q: ``(B, S, H, D)``; k, v: ``(B, S, H_kv, D)`` with ``H_kv`` dividing ``H`` (GQA:
            query head h reads kv head ``h // (H / H_kv)``); one dtype (bfloat16 or float16),
            D 64 or 128, any batch/sequence/head strides with the last dim contiguous and
            16-byte aligned strides and base (``supported``; k need not be with geometry: it
            is rotated into a new contiguous tensor).
        softmax_scale: ``c`` in ``softmax(c q k^T)``, finite and > 0.
        tiles: default ``gluon_attention_tiles(D, q.dtype, S)``.
        geometry: ``(rays, pose, ray_freqs, pose_freqs, num_views, interleaved)``: rotate q and
            k by Geo-RoPE (``paiworld.reference.geo_rope``) with rays ``(B, S, 3)``, pose
            ``(B, V, 12)`` (``V = num_views`` dividing S), ray_freqs and pose_freqs
            ``(D/4,)``, float32/float64 on q's device, any strides; ``interleaved`` (bool): the
            pair layout. k goes through the Geo-RoPE kernel, q is rotated in the attention
            kernel. None: q and k arrive rotated.
        save_rotated: also return the rotated q and k (needs geometry).

    Returns:
        ``(out, lse)``: out ``(B, S, H, D)`` contiguous in q's dtype, lse ``(B, H, S)`` float32
        contiguous, ``lse = logsumexp(c q_r k_r^T, -1)`` (natural log; q_r, k_r the rotated
        q and k, or q and k themselves without geometry). With ``save_rotated``
        ``(out, lse, q_rot, k_rot)``: q_rot and k_rot (shapes of q and k) contiguous in q's
        dtype.
    """
    _check_inputs(q, k, v, softmax_scale, geometry, save_rotated)
    B, S, H, D = q.shape
    out = torch.empty((B, S, H, D), dtype=q.dtype, device=q.device)
    lse = torch.empty((B, H, S), dtype=torch.float32, device=q.device)
    q_rot = torch.empty_like(out) if save_rotated else None
    if B * S * H == 0:
        k_rot = torch.empty(k.shape, dtype=q.dtype, device=q.device)
        return (out, lse, q_rot, k_rot) if save_rotated else (out, lse)
    with device_guard(q):
        if geometry is not None:
            k = geo_rope_forward(k, None, *geometry, False)[0]
        assert all(tma_addressable(x) for x in (q, k, v)), "q, k, v: not TMA-addressable"
        _launch(q, k, v, out, lse, q_rot, softmax_scale,
                gluon_attention_tiles(D, q.dtype, S) if tiles is None else tiles, geometry)
    return (out, lse, q_rot, k) if save_rotated else (out, lse)
