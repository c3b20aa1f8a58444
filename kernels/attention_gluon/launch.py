"""Launcher of the Gluon attention forward (sm_90): no autograd; inputs validated with asserts
(``supported`` says whether a tensor can take this path at all).

The outputs match ``..attention.launch.attention_forward``: out ``(B, S, H, D)`` contiguous in
the tokens' dtype and lse ``(B, H, S)`` float32 contiguous (natural log), and with geometry the
rotated q and k where asked, so the Triton backward can consume them. With geometry k goes
through the Geo-RoPE kernel (``..geo_rope.launch.geo_rope_forward``) and the attention kernel
rotates each Q tile itself (``HAS_ROPE``). A group mask (``groups``, as the Triton launcher
takes it) goes to the kernel as its table and the block map of the kernel's tile
(``..attention.blocks.block_map``: query rows per program x keys per block). Tiles with
``persistent`` launch ``.forward_persistent`` instead: a grid of one program per multiprocessor
(full attention, no stored rotated q).
"""
from __future__ import annotations

import torch

from .._launch import LOG2E, cdiv, device_guard, tma_addressable
from .._target import target_of
from ..attention.blocks import mask_tensors, no_mask_tensors
from ..geo_rope.launch import geo_rope_forward
from .forward import attention_fwd_ws_kernel
from .forward_persistent import attention_fwd_persistent_kernel
from .geometry import check_geometry, geometry_args
from .masks import check_groups, column_span
from .tiles import GluonAttentionTiles, gluon_attention_tiles
from .tokens import check_tokens, supported, token_descriptor

__all__ = ["gluon_attention_forward", "supported"]


def _mask_args(groups, S: int, tiles: GluonAttentionTiles, like: torch.Tensor):
    """``(pointers, (group_size, G), batch strides, GROUP_SPAN)`` of the kernel's group mask
    (``..attention.blocks.mask_tensors`` for the kernel's tile); ``like`` stands in (never
    read) without one."""
    if groups is None:
        return (*no_mask_tensors(like), 0)
    return (*mask_tensors(groups, S, tiles.block_m, tiles.block_n),
            column_span(groups[1], tiles.block_n))


def _programs(q: torch.Tensor) -> int:
    """Programs of the persistent grid: one per multiprocessor of q's GPU (its tiles' shared
    memory holds one program per multiprocessor); any count for the compile-only stand-in of
    ``benchmarks/ptxas_report.py`` (CPU tensors), whose kernel does not depend on it."""
    if q.device.type != "cuda":
        return 1
    return target_of(q.device).multiprocessors


def _check_inputs(q, k, v, softmax_scale: float, geometry, save_rotated: bool) -> None:
    """Asserts on the arguments of ``gluon_attention_forward`` (TMA addressing aside)."""
    check_tokens(q, k, v, softmax_scale)
    assert geometry is not None or not save_rotated, "save_rotated: rotated by what geometry?"
    check_geometry(q, geometry)


def _launch(q, k, v, out, lse, q_rot, softmax_scale: float, tiles: GluonAttentionTiles,
            geometry, groups) -> None:
    """One launch of the kernel on TMA-addressable q, k, v (k rotated where geometry is given);
    ``q_rot`` None: the rotated Q tiles are not stored; ``groups`` None: no mask."""
    B, S, H, D = q.shape
    rows = tiles.q_rows
    o_desc = token_descriptor(out, rows)
    descs = (token_descriptor(q, rows), token_descriptor(k, tiles.block_n),
             token_descriptor(v, tiles.block_n), o_desc,
             o_desc if q_rot is None else token_descriptor(q_rot, rows))
    cos, sin, stride_tb, stride_ts, interleaved = geometry_args(geometry, lse)
    if tiles.persistent:
        assert groups is None and q_rot is None, "persistent: full attention, q_rot not stored"
        n_tiles = cdiv(S, tiles.block_m) * H * B
        attention_fwd_persistent_kernel[(min(n_tiles, _programs(q)),)](
            *descs[:4], lse, cos, sin, S, H, B, stride_tb, stride_ts, softmax_scale * LOG2E,
            STAGES=tiles.stages, CONSUMERS=tiles.consumers, KV_GROUP=H // k.shape[2],
            PINGPONG=tiles.pingpong, HAS_ROPE=geometry is not None, INTERLEAVED=interleaved,
            CONSUMER_REGS=tiles.consumer_regs, PRODUCER_REGS=tiles.producer_regs,
            num_warps=tiles.num_warps, maxnreg=tiles.maxnreg)
        return
    mask_ptrs, mask_sizes, mask_strides, span = _mask_args(groups, S, tiles, lse)
    grid = (cdiv(S, tiles.block_m), H, B)
    attention_fwd_ws_kernel[grid](
        *descs, lse, cos, sin, *mask_ptrs, S, *mask_sizes, stride_tb, stride_ts, *mask_strides,
        softmax_scale * LOG2E,
        STAGES=tiles.stages, CONSUMERS=tiles.consumers, KV_GROUP=H // k.shape[2],
        PINGPONG=tiles.pingpong,
        HAS_ROPE=geometry is not None, INTERLEAVED=interleaved, SAVE_Q_ROT=q_rot is not None,
        HAS_MASK=groups is not None, GROUP_SPAN=span,
        CONSUMER_REGS=tiles.consumer_regs, PRODUCER_REGS=tiles.producer_regs,
        num_warps=tiles.num_warps, maxnreg=tiles.maxnreg)


def gluon_attention_forward(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                            softmax_scale: float, tiles: GluonAttentionTiles | None = None,
                            geometry=None, save_rotated: bool = False, groups=None):
    """Softmax attention forward of q and k as given, or rotated by Geo-RoPE, over all keys or
    those a group mask allows.

    Args:
        q: ``(B, S, H, D)``; k, v: ``(B, S, H_kv, D)`` with ``H_kv`` dividing ``H`` (GQA:
            query head h reads kv head ``h // (H / H_kv)``); one dtype (bfloat16 or float16),
            D 64 or 128, any batch/sequence/head strides with the last dim contiguous and
            16-byte aligned strides and base (``supported``; k need not be with geometry: it
            is rotated into a new contiguous tensor).
        softmax_scale: ``c`` in ``softmax(c q k^T)``, finite and > 0.
        tiles: default ``gluon_attention_tiles(D, q.dtype, S, group_size, save_rotated)``
            (group_size None without a mask).
        geometry: ``(rays, pose, ray_freqs, pose_freqs, num_views, interleaved)``: rotate q and
            k by Geo-RoPE (``paiworld.reference.geo_rope``) with rays ``(B, S, 3)``, pose
            ``(B, V, 12)`` (``V = num_views`` dividing S), ray_freqs and pose_freqs
            ``(D/4,)``, float32/float64 on q's device, any strides; ``interleaved`` (bool): the
            pair layout. k goes through the Geo-RoPE kernel, q is rotated in the attention
            kernel. None: q and k arrive rotated.
        save_rotated: also return the rotated q and k (needs geometry).
        groups: ``(table, group_size)``: the int8 ``(B or 1, G, G)`` contiguous table (on q's
            device, ``G * group_size == S``) of which group of ``group_size`` tokens attends
            to which (``table[b, i, j] != 0``: the queries of group i may attend to the keys
            of group j); None: no mask.

    Returns:
        ``(out, lse)``: out ``(B, S, H, D)`` contiguous in q's dtype, lse ``(B, H, S)`` float32
        contiguous, ``lse = logsumexp(c q_r k_r^T, -1)`` (natural log; q_r, k_r the rotated
        q and k, or q and k themselves without geometry) over the allowed keys; a query with
        no allowed key gets lse = -inf and out = 0. With ``save_rotated``
        ``(out, lse, q_rot, k_rot)``: q_rot and k_rot (shapes of q and k) contiguous in q's
        dtype.
    """
    _check_inputs(q, k, v, softmax_scale, geometry, save_rotated)
    check_groups(q, groups)
    B, S, H, D = q.shape
    out = torch.empty((B, S, H, D), dtype=q.dtype, device=q.device)
    lse = torch.empty((B, H, S), dtype=torch.float32, device=q.device)
    q_rot = torch.empty_like(out) if save_rotated else None
    if B * S * H == 0:
        k_rot = torch.empty(k.shape, dtype=q.dtype, device=q.device)
        return (out, lse, q_rot, k_rot) if save_rotated else (out, lse)
    if tiles is None:
        tiles = gluon_attention_tiles(D, q.dtype, S, None if groups is None else groups[1],
                                      save_rotated)
    with device_guard(q):
        if geometry is not None:
            k = geo_rope_forward(k, None, *geometry, False)[0]
        assert all(tma_addressable(x) for x in (q, k, v)), "q, k, v: not TMA-addressable"
        _launch(q, k, v, out, lse, q_rot, softmax_scale, tiles, geometry, groups)
    return (out, lse, q_rot, k) if save_rotated else (out, lse)
