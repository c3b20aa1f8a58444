"""The dQ side of the Gluon attention backward (sm_90, ``.backward``): one consumer part's query
rows (resident Q, dO) over the key blocks of its walk (``.backward_ring``), K and V streamed
from the kv head ``h // KV_GROUP``:

    S = Q K^T,  P = 2^(qk_scale S - lse2),  dP = dO V^T,  dS = P (dP - delta),  dQ += dS K

Without a mask every key block, the last (partial) one with s = -inf past S. With a group mask
the block map's fully allowed blocks unmasked, then its partly allowed ones with p = 0 on the
pairs the table forbids (``.masks.mask_tile``); a query with no allowed key (lse = -inf, so the
exponent is +inf) is in no fully allowed block and the select keeps its inf out: dq = 0.
"""
from triton.experimental import gluon
from triton.experimental.gluon import language as gl
from triton.experimental.gluon.language.nvidia.hopper import (mbarrier, warpgroup_mma,
                                                              warpgroup_mma_wait)

from .backward_ring import grads_out, release, stats_rows, walk_of
from .masks import every_block, mask_tile, mask_tile_with, partial_block, tile_entries
from .rotation import load_angles
from .tile_ops import box_tile, issue_nt, keys_below, mma_layout, operand

__all__ = ["dq_part"]


@gluon.jit
def _dq_step(t, j, q, g, dq, lse2, delta, qk_scale, S, io, b, walk, n_items, groups, row0,
             MASKED: gl.constexpr, PAIRS: gl.constexpr, SPAN: gl.constexpr,
             HAS_MASK: gl.constexpr, PRODUCER: gl.constexpr, s_layout: gl.constexpr,
             dq_layout: gl.constexpr):
    """Item ``t`` of the walk, key block ``j``, then its slot released. ``MASKED``: keys at or
    past S get s = -inf (the partial last block); ``PAIRS``: p = 0 where the group mask
    ``groups`` (``(table, GROUP_L, G)``) forbids the pair of query ``row0 ..`` and key."""
    descs, rings, ready, empty = io
    k_ring, v_ring = rings
    STAGES: gl.constexpr = k_ring.shape[0]
    BLOCK_N: gl.constexpr = k_ring.shape[2]
    slot = t % STAGES
    k_box = k_ring.index(slot)
    if PAIRS and SPAN > 0:  # the pair test's table entries, loaded before the wait
        entries = tile_entries(groups, row0, j * BLOCK_N, q.shape[0], s_layout, SPAN, False)
    mbarrier.wait(ready.index(slot), (t // STAGES) & 1)
    s = issue_nt(q, k_box, s_layout)
    dp = issue_nt(g, v_ring.index(slot), s_layout)
    s = warpgroup_mma_wait(1, deps=[s])
    if MASKED:
        s = keys_below(s, j * BLOCK_N, S, s_layout)
    p = gl.exp2(s * qk_scale - gl.expand_dims(lse2, 1))
    if PAIRS and SPAN > 0:
        p = mask_tile_with(p, entries, groups, j * BLOCK_N, 0.0, SPAN)
    elif PAIRS:
        p = mask_tile(p, groups, row0, j * BLOCK_N, 0.0, SPAN, False)
    dp = warpgroup_mma_wait(0, deps=[dp])
    ds_op = operand(p * (dp - gl.expand_dims(delta, 1)), dq_layout, k_ring.dtype)
    dq = warpgroup_mma(ds_op, box_tile(k_box), dq, is_async=True)
    dq, ds_op = warpgroup_mma_wait(0, deps=[dq, ds_op])
    release(t, io, b, walk, n_items, PRODUCER, 1, HAS_MASK)
    return dq


@gluon.jit
def dq_part(c: gl.constexpr, res_boxes, res_bar, outs, io, stats, b, h, start_m, S, n_blocks,
            qk_scale, softmax_scale, rope, mask, PRODUCER: gl.constexpr,
            HAS_ROPE: gl.constexpr, INTERLEAVED: gl.constexpr, KV_GROUP: gl.constexpr,
            HAS_MASK: gl.constexpr, SPAN: gl.constexpr):
    """Part ``c``'s queries (resident Q, dO of head ``h``) over the walk's key blocks; dQ out
    through the Q box (turned back by Geo-RoPE with ``HAS_ROPE``). ``mask``: ``(table, lists,
    GROUP_L, G)`` with ``HAS_MASK`` (the batch's table, the program's block map row)."""
    q_boxes, g_boxes = res_boxes
    lse2_ptr, delta_ptr = stats_rows(stats, b, h, 1)
    ROWS: gl.constexpr = q_boxes.shape[2]
    HEAD_DIM: gl.constexpr = q_boxes.shape[4]
    k_ring = io[1][0]
    BLOCK_N: gl.constexpr = k_ring.shape[2]
    s_layout: gl.constexpr = mma_layout(gl.num_warps(), BLOCK_N)
    dq_layout: gl.constexpr = mma_layout(gl.num_warps(), HEAD_DIM)
    gl.static_assert(ROWS == 16 * gl.num_warps(), "4 warps per 64 query rows")
    table, lists, GROUP_L, G = mask
    walk, n_items = walk_of(lists, h if KV_GROUP == 1 else h // KV_GROUP, n_blocks, 1, HAS_MASK)
    row0 = start_m + c * ROWS
    rows = row0 + gl.arange(0, ROWS, layout=gl.SliceLayout(1, s_layout))
    lse2 = gl.load(lse2_ptr + rows)
    delta = gl.load(delta_ptr + rows)
    q = box_tile(q_boxes.index(c))
    g = box_tile(g_boxes.index(c))
    dq = gl.zeros([ROWS, HEAD_DIM], gl.float32, dq_layout)
    mbarrier.wait(res_bar, 0)
    if HAS_ROPE:  # the epilogue's angles, landed long before it
        load_angles(rope, c, b, row0)
    if HAS_MASK:
        n_every = walk[2]
        groups = (table, GROUP_L, G)
        for i in range(n_every):
            dq = _dq_step(i, every_block(lists, i), q, g, dq, lse2, delta, qk_scale, S, io, b,
                          walk, n_items, groups, row0, False, False, SPAN, HAS_MASK, PRODUCER,
                          s_layout, dq_layout)
        for i in range(n_items - n_every):
            dq = _dq_step(n_every + i, partial_block(lists, i), q, g, dq, lse2, delta,
                          qk_scale, S, io, b, walk, n_items, groups, row0, False, True, SPAN,
                          HAS_MASK, PRODUCER, s_layout, dq_layout)
    else:
        n_full = S // BLOCK_N
        for j in range(n_full):
            dq = _dq_step(j, j, q, g, dq, lse2, delta, qk_scale, S, io, b, walk, n_items, mask,
                          row0, False, False, SPAN, HAS_MASK, PRODUCER, s_layout, dq_layout)
        if n_full < n_blocks:
            dq = _dq_step(n_full, n_full, q, g, dq, lse2, delta, qk_scale, S, io, b, walk,
                          n_items, mask, row0, True, False, SPAN, HAS_MASK, PRODUCER, s_layout,
                          dq_layout)
    grads_out((dq * softmax_scale,), (q_boxes.index(c),), outs, b, row0, h, rope, c,
              0 if HAS_ROPE else -1, INTERLEAVED)
