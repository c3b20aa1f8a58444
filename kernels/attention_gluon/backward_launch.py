"""Launcher of the Gluon attention backward (sm_90): no autograd; inputs validated with asserts
(``.tokens.supported`` says whether a tensor can take this path at all).

Three launches: the row statistics (``.backward_stats``: lse2, delta, padded, per query head),
then dK/dV and dQ (``.backward``), each with the block map of its own tile under a group mask
(``..attention.blocks``); with the tiles' ``dq_reduce`` (full attention, not under
``torch.use_deterministic_algorithms``) the dK/dV kernel also sums dQ into a float32 buffer by
TMA reductions and no dQ kernel runs: the buffer's cast to 16 bits is a copy, or with Geo-RoPE
the Geo-RoPE kernel's inverse rotation (the sum is the rotated q's dQ). The gradients match
``..attention.launch.attention_backward``: ``(dq, dk, dv)`` contiguous, shapes of q, k, v
(GQA: k, v with ``H_kv`` heads), in the tokens' dtype, with geometry with respect to the
unrotated q and k (the epilogues turn dq and dk back; where the dK/dV kernel's tiles leave no
room for the angles, a Geo-RoPE pass over dk follows it).
"""
from __future__ import annotations

import torch

from ..attention.blocks import mask_tensors
from .._launch import LOG2E, cdiv, device_guard, tma_addressable
from ..geo_rope.launch import geo_rope_forward
from .backward import attention_bwd_dkdv_kernel, attention_bwd_dq_kernel
from .backward_stats import attention_bwd_stats_kernel
from .backward_tiles import GluonBackwardTiles, dq_reducible, gluon_backward_tiles
from .masks import check_groups, column_span
from .geometry import check_geometry, rotation_table, table_descriptors
from .tokens import check_tokens, token_descriptor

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


def _check(dout, q, k, v, out, lse, softmax_scale, dlse, geometry, groups) -> None:
    check_tokens(q, k, v, softmax_scale)
    assert q.shape == out.shape == dout.shape, (q.shape, out.shape, dout.shape)
    assert out.dtype == dout.dtype == q.dtype, "one token dtype"
    assert all(x.device == q.device for x in (out, dout, lse)), "one device"
    B, S, H, D = q.shape
    assert lse.shape == (B, H, S) and lse.dtype == torch.float32 and lse.is_contiguous(), (
        lse.shape, lse.dtype, lse.stride())
    assert dlse is None or (dlse.shape == (B, H, S) and dlse.device == q.device), dlse
    check_geometry(q, geometry)
    check_groups(q, groups)


def _mask_args(groups, S: int, rows: int, cols: int, rows_are_keys: bool):
    """``(mask_ptr, map_ptr, GROUP_L, G, stride_mb, stride_mapb)`` and ``SPAN`` of a kernel
    whose programs own ``rows`` tokens and loop over blocks of ``cols``
    (``..attention.blocks.mask_tensors``); all None (constexpr, no argument of the compiled
    kernel) without a mask."""
    if groups is None:
        return (None,) * 6, 0
    pointers, sizes, strides = mask_tensors(groups, S, rows, cols, rows_are_keys)
    return (*pointers, *sizes, *strides), column_span(groups[1], cols)


def _dq_sum(tiles: GluonBackwardTiles, q, k, groups) -> torch.Tensor | None:
    """The zeroed float32 ``(B, S, H, D)`` buffer the dK/dV kernel sums dQ into by TMA
    reduction where ``tiles.reduces_dq`` for this call; else None (the dQ kernel runs)."""
    if tiles.reduces_dq(q, k, groups is not None):
        return torch.zeros(q.shape, dtype=torch.float32, device=q.device)
    return None


def _dq_of_sum(dq: torch.Tensor, dq_sum: torch.Tensor, geometry) -> torch.Tensor:
    """The 16-bit dq of the dK/dV kernel's float32 sum in one pass: a copy into ``dq``, or with
    geometry the Geo-RoPE kernel's inverse rotation (the sum is the rotated q's dQ)."""
    if geometry is None:
        return dq.copy_(dq_sum)
    return geo_rope_forward(dq_sum, None, *geometry, True, out_dtype=dq.dtype)[0]


def _tiles_for(tiles: GluonBackwardTiles | None, q, k, geometry, groups) -> GluonBackwardTiles:
    """``tiles`` checked for the call (with Geo-RoPE's angles where ``geometry``), or the
    policy's: for a call whose dQ may be summed (``dq_reducible``) or not."""
    D = q.shape[-1]
    if tiles is None:
        return gluon_backward_tiles(D, q.dtype, q.shape[1],
                                    reducible=dq_reducible(q, k, groups is not None))
    tiles.check(D, q.element_size(), geometry is not None)
    return tiles


def _angle_tables(tiles: GluonBackwardTiles, q, geometry, reduces: bool):
    """The rotation tables (``.geometry.rotation_table``) by which the dK/dV and the dQ kernel
    turn dk and dq back in their epilogues, each None where it does not: without geometry; the
    dK/dV kernel where its tiles leave no room for the angles (a Geo-RoPE pass over dk follows
    it); the dQ kernel where the dK/dV kernel sums dQ (``reduces``: the sum's cast turns it
    back)."""
    if geometry is None:
        return None, None
    dkdv = tiles.dkdv_holds_angles(q.shape[-1], q.element_size())
    if not dkdv and reduces:
        return None, None
    tables = rotation_table(geometry)
    return (tables if dkdv else None), (None if reduces else tables)


def gluon_attention_backward(dout: torch.Tensor, q: torch.Tensor, k: torch.Tensor,
                             v: torch.Tensor, out: torch.Tensor, lse: torch.Tensor,
                             softmax_scale: float, dlse: torch.Tensor | None = None,
                             tiles: GluonBackwardTiles | None = None, geometry=None,
                             groups=None):
    """Gradients of softmax attention (q and k as the forward used them, rotated), full or
    under a group mask.

    Args:
        dout: ``(B, S, H, D)`` gradient of out.
        q: ``(B, S, H, D)``; k, v: ``(B, S, H_kv, D)`` with ``H_kv`` dividing H (GQA: query
            head h reads kv head ``h // (H / H_kv)``); one dtype (bfloat16 or float16), D 64 or
            128, any batch/sequence/head strides with the last dim contiguous and 16-byte
            aligned strides and base (``.tokens.supported``); dout and out likewise.
        out: ``(B, S, H, D)`` the forward's output. lse: ``(B, H, S)`` float32 contiguous, the
            forward's ``logsumexp(c q k^T, -1)`` over the allowed keys (natural log; -inf for
            a query with none, whose gradients are then 0).
        softmax_scale: ``c`` in ``softmax(c q k^T)``, finite and > 0.
        dlse: ``(B, H, S)`` gradient of lse (any float dtype), or None (lse not used).
        tiles: default ``gluon_backward_tiles(D, q.dtype, S)``, for calls whose dQ may be
            summed (``dq_reducible``) or not.
        geometry: ``(rays, pose, ray_freqs, pose_freqs, num_views, interleaved)`` by which q
            and k were rotated (``paiworld.reference.geo_rope``; ``.geometry``): dq and dk are
            then the gradients with respect to the unrotated q and k. None: plain attention.
        groups: ``(table, group_size)``: int8 ``(B or 1, G, G)`` contiguous on q's device,
            ``G * group_size == S``, ``table[b, i, j]`` nonzero when the queries of group i
            may attend to the keys of group j (the forward's mask); None: full attention.

    Returns:
        ``(dq, dk, dv)``: dq ``(B, S, H, D)``, dk and dv ``(B, S, H_kv, D)``, contiguous in q's
        dtype.
    """
    _check(dout, q, k, v, out, lse, softmax_scale, dlse, geometry, groups)
    (B, S, H, D), H_kv = q.shape, k.shape[2]
    dq = torch.empty((B, S, H, D), dtype=q.dtype, device=q.device)
    dk, dv = (torch.empty((B, S, H_kv, D), dtype=q.dtype, device=q.device) for _ in range(2))
    if B * S * H == 0:
        return dq, dk, dv
    assert all(tma_addressable(x) for x in (dout, q, k, v, out)), "not TMA-addressable"
    tiles = _tiles_for(tiles, q, k, geometry, groups)
    dlse = None if dlse is None else dlse.to(torch.float32).contiguous()
    with device_guard(q):
        pad = max(tiles.dkdv_block_m, tiles.dq_block_m, tiles.delta_rows)
        lse2, delta, s_pad = _stats(dout, out, lse, dlse, tiles.delta_rows, pad)
        dq_sum = _dq_sum(tiles, q, k, groups)
        dkdv_tables, dq_tables = _angle_tables(tiles, q, geometry, dq_sum is not None)
        meta = dict(WARP_SPECIALIZE=tiles.kernel == "ws", CONSUMER_REGS=tiles.consumer_regs,
                    PRODUCER_REGS=tiles.producer_regs,
                    INTERLEAVED=geometry is None or geometry[5], KV_GROUP=H // H_kv,
                    HAS_MASK=groups is not None, maxnreg=tiles.maxnreg)

        def args(rows: int, cols: int, rows_are_keys: bool, angles):
            """The kernels' arguments after the token descriptors, and their meta-parameters
            (``angles``: the rotation tables the kernel turns its gradient back by, or None)."""
            (table, blocks, group_l, G, stride_mb, stride_mapb), span = _mask_args(
                groups, S, rows, cols, rows_are_keys)
            return (*table_descriptors(angles, rows // tiles.parts), lse2, delta, table,
                    blocks, S, s_pad, group_l, G, stride_mb, stride_mapb,
                    softmax_scale * LOG2E, softmax_scale), dict(meta, SPAN=span,
                                                                HAS_ROPE=angles is not None)

        m, n = tiles.dkdv_block_m, tiles.dkdv_block_n // tiles.parts
        rest, kw = args(tiles.dkdv_block_n, tiles.dkdv_block_m, True, dkdv_tables)
        attention_bwd_dkdv_kernel[(cdiv(S, tiles.dkdv_block_n), H_kv, B)](
            *(token_descriptor(x, n) for x in (k, v, dk, dv)),
            token_descriptor(q, m), token_descriptor(dout, m),
            None if dq_sum is None else token_descriptor(dq_sum, m, tiles.dq_reduce_cols(D)),
            *rest, STAGES=tiles.dkdv_stages, DQ_REDUCE=dq_sum is not None,
            DQ_SPLIT=dq_sum is not None and tiles.dq_split, num_warps=tiles.dkdv_warps, **kw)
        if geometry is not None and dkdv_tables is None:
            geo_rope_forward(dk, None, *geometry, True, in_place=True)
        if dq_sum is not None:
            return _dq_of_sum(dq, dq_sum, geometry), dk, dv
        m, n = tiles.dq_block_m // tiles.parts, tiles.dq_block_n
        rest, kw = args(tiles.dq_block_m, tiles.dq_block_n, False, dq_tables)
        attention_bwd_dq_kernel[(cdiv(S, tiles.dq_block_m), H, B)](
            *(token_descriptor(x, m) for x in (q, dout, dq)),
            token_descriptor(k, n), token_descriptor(v, n), *rest,
            STAGES=tiles.dq_stages, num_warps=tiles.dq_warps, **kw)
    return dq, dk, dv
