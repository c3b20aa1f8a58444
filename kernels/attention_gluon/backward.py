"""Gluon attention backward kernels for sm_90: TMA loads into mbarrier-guarded shared-memory
rings, wgmma (``warpgroup_mma``) with float32 accumulators for every product, no atomics
(except the dK/dV kernel's optional dQ reduction, ``DQ_REDUCE``).

Per batch and query head (q, k rotated: softmax attention, full or under a group mask), with
``g = dL/d out``,
``c = softmax_scale``, ``qk_scale = c log2(e)`` and, from ``.backward_stats``,
``lse2 = lse log2(e)``, ``delta = rowsum(g * out) - dlse``:

    p = 2^(qk_scale q k^T - lse2),  dv = p^T g,  dp = g v^T,  ds = p (dp - delta),
    dq = c ds k,  dk = c ds^T q

- ``attention_bwd_dkdv_kernel``, one program per ``BLOCK_N`` keys of a kv head: K, V resident
  in shared memory, Q, dO streamed over the query blocks of its ``KV_GROUP`` query heads (GQA:
  query head ``h`` reads kv head ``h // KV_GROUP``), dK and dV summed over all of them in
  registers (no atomics: deterministic). Keys on the rows, so P^T and dS^T leave their
  wgmmas in the layout of the next one's register A operand: ``S^T = K Q^T,
  P^T = 2^(qk_scale S^T - lse2), dP^T - delta = V dO^T + (-delta)`` (the accumulator starts
  at -delta: no delta live beside P^T, dP^T), ``dS^T = P^T (dP^T - delta), dV += P^T dO,
  dK += dS^T Q``.
- ``attention_bwd_dq_kernel`` (``.backward_dq``), one program per ``BLOCK_M`` queries: Q, dO
  resident, K, V streamed: ``S = Q K^T, P = 2^(qk_scale S - lse2), dP = dO V^T,
  dS = P (dP - delta), dQ += dS K``.

What a program streams is its walk (``.backward_ring``): every loop block, or with a group mask
(``HAS_MASK``) the blocks its row of the block map lists (``..attention.blocks``, built for the
kernel's own tile): the fully allowed ones unmasked, then the partly allowed ones with p = 0 on
the pairs the table forbids (``.masks.mask_tile``), never the rest. Producer and consumers walk
the same list, so the ring's phases hold for any length; a program with none stores dK = dV = 0
(or dQ = 0). A query with no allowed key has lse = -inf: it is in no fully allowed block, and the
select (on p, not on s: 2^(-inf + inf) would be NaN) keeps its +inf exponent out, so it adds
exactly 0 and gets dq = 0.

The streamed pair goes through ``STAGES`` slots with a "ready" barrier each (``expect``: both
boxes' bytes), the resident pair has its own. A step issues its two independent products back
to back (async): the dQ kernel computes P while dP runs; the dK/dV kernel issues dP^T first
(ptxas waits for every wgmma in flight before one whose accumulator other instructions wrote,
here -delta) and computes P^T once both are done. One partition (``WARP_SPECIALIZE`` off,
4 warps per 64 resident rows): the same warps refill a slot with block ``j + STAGES`` after the
step's last wgmma, behind a CTA barrier (each warpgroup waits only for its own wgmmas; one
thread issues the TMA). Warp-specialised: 2 consumer warpgroups (64 resident rows each, own
boxes and epilogue) and a 1-warp producer loading the resident boxes and the ring; each slot's
"empty" barrier (count 2) gets one arrival per consumer once its wgmmas reading the slot are
done; the producer waits it with the flipped phase, so the first pass does not block (a fresh
barrier's previous phase counts as complete). ``setmaxnreg`` moves registers to the consumers.

Token I/O: 4-D TMA descriptors over ``(B, S, H, D)``, boxes ``[1, rows, 1, D]``: rows past S
are zero-filled on load and dropped on store per batch. Padding adds exactly nothing: queries
past S have ``lse2 = +inf`` (p = 0), keys past S get ``s = -inf`` in the dQ kernel's partial
last block, the dK/dV kernel's padding keys are accumulator rows the store drops. Epilogues
scale dK, dQ by c and store through the resident tiles (their last readers are done). With
``HAS_ROPE`` (q and k were rotated by Geo-RoPE before the forward) the epilogues turn the dQ
and dK accumulators back in registers, in float32 before the 16-bit store
(``rotation.rotate_values``, by -theta: the transposed rotation; the accumulator layout keeps
each pair and both halves in one thread, so no value moves; the rows' cosines and sines are
copied into shared memory by TMA when the part starts, ``rotation.load_angles``), and the
kernels return the gradients with respect to the unrotated q and k: no rotation pass over dq
and dk follows (with ``DQ_REDUCE`` only dK: the summed dQ is the rotated q's, and the
launcher's float32 to 16-bit cast of it is a Geo-RoPE pass by -theta).
"""
from triton.experimental import gluon
from triton.experimental.gluon import language as gl
from triton.experimental.gluon.language.nvidia.hopper import (mbarrier, warpgroup_mma,
                                                              warpgroup_mma_wait)

from .backward_dq import dq_part
from .backward_ring import (allocate, dq_add, dq_issue, ds_store, feed, grads_out, next_stats,
                            part_reduction, reduction_smem, release, split_dq, split_store,
                            split_tail, stats_cols, stats_rows, walk_block, walk_of)
from .masks import mask_tile, mask_tile_with, row_lists, tile_entries
from .rotation import angle_boxes, load_angles
from .tile_ops import box_tile, issue_nt, mma_layout, operand

__all__ = ["attention_bwd_dkdv_kernel", "attention_bwd_dq_kernel"]


@gluon.jit
def _dkdv_step(t, g, i, j, k, v, dk, dv, lse2, delta, qk_scale, stats, io, b, walk, n_items,
               groups, row0, red, PAIRS: gl.constexpr, SPAN: gl.constexpr,
               KV_GROUP: gl.constexpr, HAS_MASK: gl.constexpr, PRODUCER: gl.constexpr,
               st_layout: gl.constexpr, kv_layout: gl.constexpr, PART: gl.constexpr = 0):
    """Item ``t`` of the walk (position ``i`` of query head ``g``, query block ``j``; its
    ``lse2``, ``delta`` given), then its slot released; returns dK, dV and the next item's
    stats, loaded while the accumulating wgmmas run (``stats``: the rows of head ``g``, with
    ``S_PAD`` beside a GQA or masked walk). ``PAIRS``: p = 0 where the group mask ``groups``
    (``(table, GROUP_L, G)``) forbids the pair of key ``row0 ..`` and query. ``red``: empty,
    or for the dQ reduction ``(dS^T tile, dQ box, dQ descriptor, h, c)``: also ``c dS K`` of
    these keys, added to the float32 dQ of query head ``h`` by TMA reductions; split between
    the parts (part ``PART``), ``(dS^T tiles, dQ box, dQ descriptor, h, c, K boxes,
    barriers)``: the previous item's product, issued beside this one's dK and dV."""
    DQ_REDUCE: gl.constexpr = len(red) > 0
    SPLIT: gl.constexpr = len(red) == 7
    # dQ in one column chunk (D 64): issued beside dK and dV; in several (D 128: registers)
    # after them; split: the previous item's beside dK and dV
    CHUNKS: gl.constexpr = k.shape[1] // red[1].shape[3] if DQ_REDUCE else 0
    EARLY_DQ: gl.constexpr = CHUNKS == 1 and not SPLIT
    LATE_DQ: gl.constexpr = DQ_REDUCE and not EARLY_DQ and not SPLIT
    descs, rings, ready, empty = io
    q_ring, g_ring = rings
    STAGES: gl.constexpr = q_ring.shape[0]
    BLOCK_M: gl.constexpr = q_ring.shape[2]
    ROWS: gl.constexpr = k.shape[0]
    slot = t % STAGES
    q_box = q_ring.index(slot)
    g_box = g_ring.index(slot)
    if PAIRS and SPAN > 0:  # the pair test's table entries, loaded before the wait
        entries = tile_entries(groups, row0, j * BLOCK_M, ROWS, st_layout, SPAN, True)
    mbarrier.wait(ready.index(slot), (t // STAGES) & 1)
    acc = gl.zeros([ROWS, BLOCK_M], gl.float32, st_layout) - gl.expand_dims(delta, 0)
    dpt = warpgroup_mma(v, box_tile(g_box).permute((1, 0)), acc, is_async=True)
    st = issue_nt(k, q_box, st_layout)
    dpt, st = warpgroup_mma_wait(0, deps=[dpt, st])
    pt = gl.exp2(st * qk_scale - gl.expand_dims(lse2, 0))
    if PAIRS and SPAN > 0:
        pt = mask_tile_with(pt, entries, groups, j * BLOCK_M, 0.0, SPAN)
    elif PAIRS:
        pt = mask_tile(pt, groups, row0, j * BLOCK_M, 0.0, SPAN, True)
    dst = pt * dpt
    dst_op = operand(dst, kv_layout, q_ring.dtype)
    pt_op = operand(pt, kv_layout, q_ring.dtype)
    if SPLIT:  # dS^T out before the issue: its float32 registers free for dQ's
        split_store(dst, red, t, PART)
    dv = warpgroup_mma(pt_op, box_tile(g_box), dv, is_async=True)
    dk = warpgroup_mma(dst_op, box_tile(q_box), dk, is_async=True)
    if SPLIT:  # the previous item's dQ columns beside this one's dK and dV
        dq = split_dq(red, t - 1, PART)
    elif DQ_REDUCE:
        ds_store(dst, red[0])
    if EARLY_DQ:
        dq = dq_issue(k, red, 0)
    if KV_GROUP == 1 and not HAS_MASK:
        if not (LATE_DQ or SPLIT):
            lse2, delta = stats_cols(stats, gl.minimum(t + 1, n_items - 1), BLOCK_M, st_layout)
    else:
        lse2, delta = next_stats(stats, g, i, walk, BLOCK_M, st_layout, KV_GROUP, HAS_MASK)
    if EARLY_DQ:
        dk, dv, dq, pt_op, dst_op = warpgroup_mma_wait(0, deps=[dk, dv, dq, pt_op, dst_op])
        release(t, io, b, walk, n_items, PRODUCER, KV_GROUP, HAS_MASK)
        dq_add(dq, red, b, j, 0)
    elif SPLIT:  # dK and dV (and the slot) first, then dQ's product (one wgmma per part)
        PARTS: gl.constexpr = red[5].shape[0]
        dk, dv, pt_op, dst_op = warpgroup_mma_wait(PARTS, deps=[dk, dv, pt_op, dst_op])
        release(t, io, b, walk, n_items, PRODUCER, KV_GROUP, HAS_MASK)
        lse2, delta = stats_cols(stats, gl.minimum(t + 1, n_items - 1), BLOCK_M, st_layout)
        dq = warpgroup_mma_wait(0, deps=[dq])
        if t > 0:  # none before the first item
            dq_add(dq, red, b, j - 1, PART)
    else:
        dk, dv, pt_op, dst_op = warpgroup_mma_wait(0, deps=[dk, dv, pt_op, dst_op])
        release(t, io, b, walk, n_items, PRODUCER, KV_GROUP, HAS_MASK)
        if LATE_DQ:  # dQ's column chunks after dK and dV, the operands' registers free
            for n in gl.static_range(CHUNKS):
                dq = warpgroup_mma_wait(0, deps=[dq_issue(k, red, n)])
                dq_add(dq, red, b, j, n)
        if LATE_DQ:
            lse2, delta = stats_cols(stats, gl.minimum(t + 1, n_items - 1), BLOCK_M, st_layout)
    return dk, dv, lse2, delta


@gluon.jit
def _dkdv_part(c: gl.constexpr, res_boxes, res_bar, out_descs, io, stats, b, h, start_n, S,
               n_blocks, qk_scale, softmax_scale, rope, mask, PRODUCER: gl.constexpr,
               HAS_ROPE: gl.constexpr, INTERLEAVED: gl.constexpr, KV_GROUP: gl.constexpr,
               HAS_MASK: gl.constexpr, SPAN: gl.constexpr):
    """Part ``c``'s keys (resident K, V boxes of kv head ``h``) over the walk's query blocks;
    dK, dV out through them (dK turned back by Geo-RoPE with ``HAS_ROPE``). ``mask``:
    ``(table, lists, GROUP_L, G)`` with ``HAS_MASK``. ``out_descs``: dK's and dV's
    descriptors, then for the dQ reduction (full attention only) dQ's and the per-part
    ``(dS^T tiles, dQ boxes)``."""
    k_boxes, v_boxes = res_boxes
    dk_desc = out_descs[0]
    dv_desc = out_descs[1]
    red = part_reduction(out_descs, c, h, softmax_scale, k_boxes)
    gl.static_assert(len(red) == 0 or (KV_GROUP == 1 and not HAS_MASK),
                     "dQ reduction: one query head per kv head, no mask")
    SPLIT: gl.constexpr = len(red) == 7
    ROWS: gl.constexpr = k_boxes.shape[2]
    HEAD_DIM: gl.constexpr = k_boxes.shape[4]
    BLOCK_M: gl.constexpr = io[1][0].shape[2]
    st_layout: gl.constexpr = mma_layout(gl.num_warps(), BLOCK_M)
    kv_layout: gl.constexpr = mma_layout(gl.num_warps(), HEAD_DIM)
    gl.static_assert(ROWS == 16 * gl.num_warps(), "4 warps per 64 key rows")
    k_box = k_boxes.index(c)
    v_box = v_boxes.index(c)
    table, lists, GROUP_L, G = mask
    walk, n_items = walk_of(lists, h if KV_GROUP == 1 else h * KV_GROUP, n_blocks, KV_GROUP,
                            HAS_MASK)
    PLAIN: gl.constexpr = KV_GROUP == 1 and not HAS_MASK
    if PLAIN:
        stats = stats_rows(stats, b, h, 1)
        lse2, delta = stats_cols(stats, 0, BLOCK_M, st_layout)
    else:
        lse2_ptr, delta_ptr = stats_rows(stats, b, walk[0], KV_GROUP)
        S_PAD = stats[2]
        lse2, delta = stats_cols((lse2_ptr, delta_ptr), walk_block(0, walk, HAS_MASK), BLOCK_M,
                                 st_layout)
    dk = gl.zeros([ROWS, HEAD_DIM], gl.float32, kv_layout)
    dv = gl.zeros([ROWS, HEAD_DIM], gl.float32, kv_layout)
    mbarrier.wait(res_bar, 0)
    row0 = start_n + c * ROWS
    if HAS_ROPE:  # the epilogue's angles, landed long before it
        load_angles(rope, c, b, row0)
    groups = (table, GROUP_L, G)
    n_per = walk[1]
    n_every = walk[2]
    if PLAIN:
        for t in range(n_items):
            dk, dv, lse2, delta = _dkdv_step(t, 0, t, t, box_tile(k_box), box_tile(v_box), dk,
                                             dv, lse2, delta, qk_scale, stats, io, b, walk,
                                             n_items, groups, row0, red, False, SPAN, KV_GROUP,
                                             HAS_MASK, PRODUCER, st_layout, kv_layout, PART=c)
    else:
        for g in range(KV_GROUP):
            # the rows of query head g; with a mask: the fully allowed blocks (positions
            # < n_every) unmasked, then the rest
            stats = (lse2_ptr + g * S_PAD, delta_ptr + g * S_PAD, S_PAD)
            for i in range(n_every):
                dk, dv, lse2, delta = _dkdv_step(
                    g * n_per + i, g, i, walk_block(i, walk, HAS_MASK), box_tile(k_box),
                    box_tile(v_box), dk, dv, lse2, delta, qk_scale, stats, io, b, walk, n_items,
                    groups, row0, (), False, SPAN, KV_GROUP, HAS_MASK, PRODUCER, st_layout,
                    kv_layout)
            if HAS_MASK:
                for i in range(n_every, n_per):
                    dk, dv, lse2, delta = _dkdv_step(
                        g * n_per + i, g, i, walk_block(i, walk, HAS_MASK), box_tile(k_box),
                        box_tile(v_box), dk, dv, lse2, delta, qk_scale, stats, io, b, walk,
                        n_items, groups, row0, (), True, SPAN, KV_GROUP, HAS_MASK, PRODUCER,
                        st_layout, kv_layout)
    if SPLIT:  # the last item's dQ columns; every part's reads this part's K box, which the
        split_tail(red, b, n_items, c)  # epilogue overwrites with dK
    grads_out((dv, dk * softmax_scale), (v_box, k_box), (dv_desc, dk_desc), b, row0, h, rope,
              c, 1 if HAS_ROPE else -1, INTERLEAVED)


@gluon.jit
def _stream(res_descs, res_boxes, res_bar, io, b, h, start, n_blocks, mask,
            PRODUCER: gl.constexpr, DKDV: gl.constexpr, KV_GROUP: gl.constexpr,
            HAS_MASK: gl.constexpr):
    """``feed`` of the kernel's walk: the dK/dV kernel's over the query heads of kv head ``h``,
    the dQ kernel's over the kv head of query head ``h``."""
    HEADS: gl.constexpr = KV_GROUP if DKDV else 1
    if KV_GROUP == 1:
        h0 = h
    elif DKDV:
        h0 = h * KV_GROUP
    else:
        h0 = h // KV_GROUP
    walk, n_items = walk_of(mask[1], h0, n_blocks, HEADS, HAS_MASK)
    feed(res_descs, res_boxes, res_bar, io, b, h, start, walk, n_items, PRODUCER, HEADS,
         HAS_MASK)


@gluon.jit
def _run(res_descs, descs, outs, stats, S, qk_scale, softmax_scale, rope, mask_args,
         DKDV: gl.constexpr, STAGES: gl.constexpr, WARP_SPECIALIZE: gl.constexpr,
         CONSUMER_REGS: gl.constexpr, PRODUCER_REGS: gl.constexpr, HAS_ROPE: gl.constexpr,
         INTERLEAVED: gl.constexpr, KV_GROUP: gl.constexpr, HAS_MASK: gl.constexpr,
         SPAN: gl.constexpr, DQ_SPLIT: gl.constexpr = False):
    """A kernel: ``_part`` over its resident rows, in one partition or 2 beside a producer."""
    PARTS: gl.constexpr = 2 if WARP_SPECIALIZE else 1
    h = gl.program_id(1)
    b = gl.program_id(2)
    start = gl.program_id(0) * (PARTS * res_descs[0].block_type.shape[1])
    res, io, res_bar = allocate(res_descs, descs, PARTS, STAGES)
    if HAS_ROPE:
        rope = angle_boxes(rope, PARTS)
    if DKDV:
        if len(outs) == 3:  # the dQ reduction
            outs = (outs[0], outs[1], outs[2],
                    reduction_smem(res_descs, descs, outs[2], PARTS, DQ_SPLIT))
    n_blocks = gl.cdiv(S, descs[0].block_type.shape[1])
    table, maps, GROUP_L, G, stride_mb, stride_mapb = mask_args
    if HAS_MASK:
        # the batch's table; the program's row of its block map
        mask = (table + b.to(gl.int64) * stride_mb,
                row_lists(maps, b, stride_mapb, gl.program_id(0), n_blocks), GROUP_L, G)
    else:
        mask = (table, maps, GROUP_L, G)
    if WARP_SPECIALIZE:
        gl.warp_specialize([
            (_dkdv_part if DKDV else dq_part, (0, res, res_bar, outs, io, stats, b, h, start, S,
                                               n_blocks, qk_scale, softmax_scale, rope, mask,
                                               True, HAS_ROPE, INTERLEAVED, KV_GROUP, HAS_MASK,
                                               SPAN)),
            (_dkdv_part if DKDV else dq_part, (1, res, res_bar, outs, io, stats, b, h, start, S,
                                               n_blocks, qk_scale, softmax_scale, rope, mask,
                                               True, HAS_ROPE, INTERLEAVED, KV_GROUP, HAS_MASK,
                                               SPAN)),
            (_stream, (res_descs, res, res_bar, io, b, h, start, n_blocks, mask, True, DKDV,
                       KV_GROUP, HAS_MASK))],
            [4, 1], [CONSUMER_REGS, PRODUCER_REGS])
    else:
        _stream(res_descs, res, res_bar, io, b, h, start, n_blocks, mask, False, DKDV, KV_GROUP,
                HAS_MASK)
        # constexpr arguments go by name: a tuple would carry them as runtime values
        args = (0, res, res_bar, outs, io, stats, b, h, start, S, n_blocks, qk_scale,
                softmax_scale, rope, mask)
        if DKDV:
            _dkdv_part(*args, PRODUCER=False, HAS_ROPE=HAS_ROPE, INTERLEAVED=INTERLEAVED,
                       KV_GROUP=KV_GROUP, HAS_MASK=HAS_MASK, SPAN=SPAN)
        else:
            dq_part(*args, PRODUCER=False, HAS_ROPE=HAS_ROPE, INTERLEAVED=INTERLEAVED,
                    KV_GROUP=KV_GROUP, HAS_MASK=HAS_MASK, SPAN=SPAN)


@gluon.jit
def attention_bwd_dkdv_kernel(
    # TMA descriptors over (B, S, H_kv, D) 16-bit tensors (k, v, dk, dv; boxes [1, BLOCK_N /
    # PARTS, 1, D]) and (B, S, H, D) ones (q, dout; [1, BLOCK_M, 1, D]); a program per
    # (BLOCK_N keys, kv head, batch)
    k_desc, v_desc, dk_desc, dv_desc, q_desc, g_desc,
    dq_desc,                        # DQ_REDUCE: float32 (B, S, H, D), boxes [1, BLOCK_M, 1,
                                    # GluonBackwardTiles.dq_reduce_cols(D)]
    cos_desc, sin_desc,             # HAS_ROPE: float32 (B, S, D/2) tables (geometry.py), boxes
                                    # [1, BLOCK_N / PARTS, D/4]; else None
    # pointers
    lse2_ptr, delta_ptr,            # (B, H, S_PAD) float32: attention_bwd_stats_kernel's
    mask_ptr, map_ptr,              # HAS_MASK: int8 (B or 1, G, G) table, int32 block map of
                                    # this tile with keys on the rows (..attention.blocks)
    # sizes
    S, S_PAD,                       # tokens per sequence; the stats' row length
    GROUP_L, G,                     # HAS_MASK: tokens per group, groups (G GROUP_L = S)
    # strides (elements) of the mask's table and map: batch
    stride_mb, stride_mapb,
    # scalars
    qk_scale,                       # softmax_scale * log2(e), > 0
    softmax_scale,                  # c, applied to dk in the epilogue
    # meta-parameters
    STAGES: gl.constexpr,           # slots of the Q/dO ring (2 boxes per slot)
    WARP_SPECIALIZE: gl.constexpr,  # a producer warp and 2 consumer warpgroups (PARTS = 2)
    CONSUMER_REGS: gl.constexpr,    # ws: registers per thread of the worker consumer
    PRODUCER_REGS: gl.constexpr,    # ws: registers per thread of the producer warp
    # HAS_ROPE: q and k were rotated by Geo-RoPE; the epilogue turns dK back by -theta, where
    # the tile already sits in shared memory, instead of a pass over all of dk afterwards.
    HAS_ROPE: gl.constexpr,
    INTERLEAVED: gl.constexpr,      # HAS_ROPE: pairs (2p, 2p+1), else rotate-half
    KV_GROUP: gl.constexpr,         # query heads per kv head (H / H_kv)
    HAS_MASK: gl.constexpr,         # a group mask: the query blocks of the block map's row
    SPAN: gl.constexpr,             # HAS_MASK: masks.column_span(GROUP_L, BLOCK_M)
    # DQ_REDUCE (ws, full attention): each step also adds c dS K into dq_desc's float32 dQ by
    # TMA reductions of its boxes' column chunks, so no dQ kernel recomputes S and dP (5
    # products instead of 7); the order of the adds is not fixed (not deterministic). With
    # HAS_ROPE the sum is the rotated q's dQ (the launcher turns it back).
    DQ_REDUCE: gl.constexpr,
    # DQ_SPLIT (with DQ_REDUCE): each part adds half of dQ's columns over both parts' keys,
    # each item's a step late (backward_ring.split_store)
    DQ_SPLIT: gl.constexpr,
    num_warps: gl.constexpr,        # one partition: BLOCK_N / 16; ws: 4 (consumer 0)
):
    if DQ_REDUCE:
        outs = (dk_desc, dv_desc, dq_desc)
    else:
        outs = (dk_desc, dv_desc)
    _run((k_desc, v_desc), (q_desc, g_desc), outs, (lse2_ptr, delta_ptr, S_PAD),
         S, qk_scale, softmax_scale, (cos_desc, sin_desc),
         (mask_ptr, map_ptr, GROUP_L, G, stride_mb, stride_mapb), True, STAGES,
         WARP_SPECIALIZE, CONSUMER_REGS, PRODUCER_REGS, HAS_ROPE, INTERLEAVED, KV_GROUP,
         HAS_MASK, SPAN, DQ_SPLIT)


@gluon.jit
def attention_bwd_dq_kernel(
    # TMA descriptors over (B, S, H, D) 16-bit tensors (q, dout, dq; boxes [1, BLOCK_M /
    # PARTS, 1, D]) and (B, S, H_kv, D) ones (k, v; [1, BLOCK_N, 1, D]); a program per
    # (BLOCK_M queries, head, batch)
    q_desc, g_desc, dq_desc, k_desc, v_desc,
    cos_desc, sin_desc,             # HAS_ROPE: float32 (B, S, D/2) tables (geometry.py), boxes
                                    # [1, BLOCK_M / PARTS, D/4]; else None
    # pointers
    lse2_ptr, delta_ptr,            # (B, H, S_PAD) float32: attention_bwd_stats_kernel's
    mask_ptr, map_ptr,              # HAS_MASK: int8 (B or 1, G, G) table, int32 block map of
                                    # this tile (..attention.blocks)
    # sizes
    S, S_PAD,                       # tokens per sequence; the stats' row length
    GROUP_L, G,                     # HAS_MASK: tokens per group, groups (G GROUP_L = S)
    # strides (elements) of the mask's table and map: batch
    stride_mb, stride_mapb,
    # scalars
    qk_scale,                       # softmax_scale * log2(e), > 0
    softmax_scale,                  # c, applied to dq in the epilogue
    # meta-parameters
    STAGES: gl.constexpr,           # slots of the K/V ring (2 boxes per slot)
    WARP_SPECIALIZE: gl.constexpr,  # a producer warp and 2 consumer warpgroups (PARTS = 2)
    CONSUMER_REGS: gl.constexpr,    # ws: registers per thread of the worker consumer
    PRODUCER_REGS: gl.constexpr,    # ws: registers per thread of the producer warp
    HAS_ROPE: gl.constexpr,         # as the dK/dV kernel's, for dQ
    INTERLEAVED: gl.constexpr,      # HAS_ROPE: pairs (2p, 2p+1), else rotate-half
    KV_GROUP: gl.constexpr,         # query heads per kv head: K, V of head h // KV_GROUP
    HAS_MASK: gl.constexpr,         # a group mask: the key blocks of the block map's row
    SPAN: gl.constexpr,             # HAS_MASK: masks.column_span(GROUP_L, BLOCK_N)
    num_warps: gl.constexpr,        # one partition: BLOCK_M / 16; ws: 4 (consumer 0)
):
    _run((q_desc, g_desc), (k_desc, v_desc), (dq_desc,), (lse2_ptr, delta_ptr, S_PAD), S,
         qk_scale, softmax_scale, (cos_desc, sin_desc),
         (mask_ptr, map_ptr, GROUP_L, G, stride_mb, stride_mapb), False, STAGES,
         WARP_SPECIALIZE, CONSUMER_REGS, PRODUCER_REGS, HAS_ROPE, INTERLEAVED, KV_GROUP,
         HAS_MASK, SPAN)
