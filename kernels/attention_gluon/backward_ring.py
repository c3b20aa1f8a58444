"""What the two Gluon attention backward kernels (``.backward``) share: the walk of a program's
streamed blocks, the TMA ring that carries them, the row statistics and the epilogue store;
and the dK/dV kernel's optional dQ reduction (``reduction_smem``, ``ds_store``, ``dq_issue``,
``dq_add``, ``part_reduction``; split between the parts: ``split_store``, ``split_dq``,
``split_tail``).

A program owns resident rows (keys in dK/dV, queries in dQ) and streams a list of blocks of the
other axis, its walk, through a ring of ``STAGES`` slots: item ``t`` of the walk sits in slot
``t % STAGES`` and is that slot's use ``t // STAGES`` (the barrier phases). The producer side
(``feed``, ``release``) and the consumers map ``t`` to the same ``(head, block)`` by
``walk_item``, so they agree on the list however long it is (zero items included).

A walk is ``(h0, n_per, n_every, lists)``: ``HEADS`` heads ``h0 ..`` (dK/dV under GQA: the
query heads of its kv head; else one), ``n_per`` blocks each. Without a mask these are all
``n_blocks`` loop blocks in order; with one (``HAS_MASK``), the program's row of the block map
(``..attention.blocks``; ``lists`` as ``.masks.row_lists`` gives it): first the ``n_every``
fully allowed blocks, then the partly allowed ones, for each head.
"""
from triton.experimental import gluon
from triton.experimental.gluon import language as gl
from triton.experimental.gluon.language.nvidia.hopper import (fence_async_shared, mbarrier, tma,
                                                              warpgroup_mma, warpgroup_mma_wait)

from .backward_tiles import DQ_SPLIT_BUFFERS
from .masks import listed_block, listed_counts
from .rotation import rotate_values
from .tile_ops import box_tile, mma_layout, tma_reduce_add

__all__ = ["walk_of", "walk_block", "walk_item", "load_block", "feed", "release", "stats_rows",
           "stats_cols", "next_stats", "grads_out", "ds_store", "dq_issue", "dq_add",
           "split_store", "split_dq", "split_meet", "split_tail", "SPLIT_BUFFERS",
           "reduction_smem", "part_reduction", "allocate"]


@gluon.constexpr_function
def ds_layout(rows, cols, dtype):
    """Shared layout of a ``[rows, cols]`` dS^T tile that a wgmma reads transposed (as A)."""
    return gl.NVMMASharedLayout.get_default_for([rows, cols], dtype)


@gluon.jit
def walk_of(lists, h0, n_blocks, HEADS: gl.constexpr, HAS_MASK: gl.constexpr):
    """``(walk, n_items)`` of a program (module docstring); ``lists``: with ``HAS_MASK`` its row
    of the batch's block map (``.masks.row_lists``), else unused."""
    if HAS_MASK:
        n_every, n_per = listed_counts(lists)
    else:
        n_every = n_blocks
        n_per = n_blocks
        lists = n_blocks  # a function returns no None; never read without a mask
    n_items = n_per if HEADS == 1 else HEADS * n_per
    return (h0, n_per, n_every, lists), n_items


@gluon.jit
def walk_block(i, walk, HAS_MASK: gl.constexpr):
    """The loop block of position ``i`` (``< n_per``) of a head's part of ``walk``."""
    h0, n_per, n_every, lists = walk
    if HAS_MASK:
        j = listed_block(lists, n_every, i)
    else:
        j = i
    return j


@gluon.jit
def walk_item(t, walk, HEADS: gl.constexpr, HAS_MASK: gl.constexpr):
    """``(head, block)`` of item ``t`` of ``walk``: the head whose rows it streams and the index
    of its loop block."""
    h0, n_per, n_every, lists = walk
    if HEADS == 1:
        head = h0
        i = t
    else:
        g = t // gl.maximum(n_per, 1)
        head = h0 + g
        i = t - g * n_per
    return head, walk_block(i, walk, HAS_MASK)


@gluon.jit
def load_block(io, t, slot, b, walk, HEADS: gl.constexpr, HAS_MASK: gl.constexpr):
    """Item ``t`` of ``walk`` (both boxes) into ring slot ``slot`` by TMA, on its "ready"
    barrier: ``expect`` (this phase's one arrival) counts the bytes of the two boxes."""
    descs, rings, ready, empty = io
    ROWS: gl.constexpr = rings[0].shape[2]
    head, j = walk_item(t, walk, HEADS, HAS_MASK)
    bar = ready.index(slot)
    mbarrier.expect(bar, descs[0].block_type.nbytes + descs[1].block_type.nbytes)
    for i in gl.static_range(2):
        tma.async_copy_global_to_shared(descs[i], [b, j * ROWS, head, 0], bar,
                                        rings[i].index(slot))


@gluon.jit
def feed(res_descs, res_boxes, res_bar, io, b, h, start, walk, n_items, PRODUCER: gl.constexpr,
         HEADS: gl.constexpr, HAS_MASK: gl.constexpr):
    """The resident pair of every part (``[PARTS, 1, rows, 1, D]`` boxes of head ``h``, part
    ``c`` at token ``start + c rows``; one ``expect`` of all their bytes), then the walk's
    items: all, each once both consumers released its slot (``PRODUCER``: the producer warp),
    or the first ``STAGES`` (one partition: ``release`` loads the rest)."""
    STAGES: gl.constexpr = io[1][0].shape[0]
    PARTS: gl.constexpr = res_boxes[0].shape[0]
    ROWS: gl.constexpr = res_boxes[0].shape[2]
    mbarrier.expect(res_bar, PARTS * (res_descs[0].block_type.nbytes
                                      + res_descs[1].block_type.nbytes))
    for c in gl.static_range(PARTS):
        for i in gl.static_range(2):
            tma.async_copy_global_to_shared(res_descs[i], [b, start + c * ROWS, h, 0], res_bar,
                                            res_boxes[i].index(c))
    for t in range(n_items if PRODUCER else gl.minimum(n_items, STAGES)):
        if PRODUCER:
            mbarrier.wait(io[3].index(t % STAGES), ((t // STAGES) & 1) ^ 1)
        load_block(io, t, t % STAGES, b, walk, HEADS, HAS_MASK)


@gluon.jit
def release(t, io, b, walk, n_items, PRODUCER: gl.constexpr, HEADS: gl.constexpr,
            HAS_MASK: gl.constexpr):
    """Slot ``t % STAGES`` is read no more by this partition: arrive on its "empty" barrier
    (``PRODUCER``), or refill it with item ``t + STAGES`` behind a CTA barrier."""
    STAGES: gl.constexpr = io[1][0].shape[0]
    if PRODUCER:
        mbarrier.arrive(io[3].index(t % STAGES), count=1)
    else:
        gl.thread_barrier()
        if t + STAGES < n_items:
            load_block(io, t + STAGES, t % STAGES, b, walk, HEADS, HAS_MASK)


@gluon.jit
def stats_rows(stats, b, h, HEADS: gl.constexpr):
    """The (b, h) rows of the ``(B, H, S_PAD)`` lse2 and delta (int64 offset); ``H`` is grid
    axis 1 times ``HEADS`` (the query heads per program head)."""
    lse2_ptr, delta_ptr, S_PAD = stats
    if HEADS == 1:
        base = (b.to(gl.int64) * gl.num_programs(1) + h) * S_PAD
    else:
        base = (b.to(gl.int64) * (gl.num_programs(1) * HEADS) + h) * S_PAD
    return lse2_ptr + base, delta_ptr + base


@gluon.jit
def stats_cols(stats, j, BLOCK_M: gl.constexpr, layout: gl.constexpr):
    """``(lse2, delta)`` of query block ``j`` along the columns of ``layout`` (padded rows)."""
    lse2_ptr, delta_ptr = stats
    cols = j * BLOCK_M + gl.arange(0, BLOCK_M, layout=gl.SliceLayout(0, layout))
    return gl.load(lse2_ptr + cols), gl.load(delta_ptr + cols)


@gluon.jit
def next_stats(stats, g, i, walk, BLOCK_M: gl.constexpr, layout: gl.constexpr,
               KV_GROUP: gl.constexpr, HAS_MASK: gl.constexpr):
    """``(lse2, delta)`` of the item after position ``i`` of query head ``g`` of the dK/dV walk,
    along the columns of ``layout``: the next position, the next head's first (its rows are
    ``S_PAD`` further), or past the last item the last position again (read, never used).
    ``stats``: ``(lse2, delta, S_PAD)`` with the rows of head ``g``."""
    lse2_ptr, delta_ptr, S_PAD = stats
    n_per = walk[1]
    i1 = gl.minimum(i + 1, n_per - 1)
    if KV_GROUP > 1:
        wrap = ((i + 1 >= n_per) & (g + 1 < KV_GROUP)).to(gl.int32)
        i1 = i1 * (1 - wrap)
        lse2_ptr += wrap * S_PAD
        delta_ptr += wrap * S_PAD
    return stats_cols((lse2_ptr, delta_ptr), walk_block(i1, walk, HAS_MASK), BLOCK_M, layout)


@gluon.jit
def grads_out(grads, boxes, descs, b, row, h, rope, PART: gl.constexpr, ROTATE: gl.constexpr,
              INTERLEAVED: gl.constexpr):
    """Float32 tiles ``grads`` out through the resident ``boxes``, one TMA store each; tile
    ``ROTATE`` (-1: none) turned back by Geo-RoPE first, by the angles of part ``PART`` in
    ``rope`` (``.rotation.angle_boxes``, copied by ``load_angles`` at the program's start;
    tokens ``row ..`` of batch ``b``)."""
    for i in gl.static_range(len(grads)):
        grad = grads[i]
        if i == ROTATE:
            grad = rotate_values(grad, rope, PART, INTERLEAVED, True)
        box_tile(boxes[i]).store(grad.to(descs[i].dtype))
    fence_async_shared()
    for i in gl.static_range(len(grads)):
        tma.async_copy_shared_to_global(descs[i], [b, row, h, 0], boxes[i])
    tma.store_wait(0)


@gluon.jit
def ds_store(ds_t, tile):
    """The float32 ``ds_t`` (dS^T, ``[keys, queries]``) into the shared ``tile`` for the dK/dV
    kernel's dQ reduction (the part's tile of ``red``): a wgmma's A in registers cannot be
    transposed, so ``dq_issue`` / ``split_dq`` read it from there."""
    tile.store(ds_t.to(tile.dtype))
    fence_async_shared()


@gluon.jit
def dq_issue(k, red, n: gl.constexpr):
    """Issue column chunk ``n`` of ``dS K`` (async; a fresh float32 ``[queries, CHUNK]``
    accumulator, ``CHUNK`` the dQ box's width) from the dS^T tile ``ds_store`` left in ``red``,
    read transposed, and ``CHUNK`` columns of ``k`` (the part's ``[keys, D]`` tile)."""
    ds_tile = red[0]
    COLS: gl.constexpr = ds_tile.shape[1]
    CHUNK: gl.constexpr = red[1].shape[3]
    layout: gl.constexpr = mma_layout(gl.num_warps(), CHUNK)
    return warpgroup_mma(ds_tile.permute((1, 0)), k.slice(n * CHUNK, CHUNK, dim=1),
                         gl.zeros([COLS, CHUNK], gl.float32, layout), use_acc=False,
                         is_async=True)


@gluon.jit
def dq_add(dq, red, b, j, n: gl.constexpr):
    """``c dq`` (column chunk ``n`` of query block ``j`` of batch ``b``, head ``h``) added into
    the float32 dQ by one TMA reduction from the part's box (``red``: ``(dS^T tile(s), dQ box,
    dQ descriptor, h, c, ...)``), once the previous one has read the box."""
    dq_box = red[1]
    BLOCK_M: gl.constexpr = dq.shape[0]
    CHUNK: gl.constexpr = dq.shape[1]
    tma.store_wait(0)
    box_tile(dq_box).store(dq * red[4])
    fence_async_shared()
    tma_reduce_add(red[2], [b, j * BLOCK_M, red[3], n * CHUNK], dq_box)


SPLIT_BUFFERS = gl.constexpr(DQ_SPLIT_BUFFERS)


@gluon.jit
def split_store(ds_t, red, t, PART: gl.constexpr):
    """The split dQ reduction's ``ds_store`` (``red``: ``(dS^T tiles [SPLIT_BUFFERS * PARTS,
    keys, queries], dQ box, dQ descriptor, h, c, K boxes, barriers [SPLIT_BUFFERS])``): once
    every part stored item ``t - 1``'s (barrier ``(t - 1) % SPLIT_BUFFERS``), dS^T of item
    ``t`` into part ``PART``'s tile of buffer ``t % SPLIT_BUFFERS``, then this part's arrival
    on that buffer's barrier. The buffer's previous tiles (item ``t - 3``) were last read in
    step ``t - 2``, which every part finished before storing item ``t - 1``; likewise that
    barrier's previous phase (item ``t - 3``) is complete."""
    PARTS: gl.constexpr = red[5].shape[0]
    split_meet(red, t - 1)
    ds_store(ds_t, red[0].index((t % SPLIT_BUFFERS) * PARTS + PART))
    mbarrier.arrive(red[6].index(t % SPLIT_BUFFERS), count=1)


@gluon.jit
def split_dq(red, t, PART: gl.constexpr):
    """Issue part ``PART``'s columns of ``dS K`` for item ``t`` over every part's keys (async;
    float32 ``[queries, D / PARTS]``, one wgmma per part), from buffer ``t % SPLIT_BUFFERS``
    that ``split_store`` filled: the caller has passed that barrier's phase (in its
    ``split_store`` of item ``t + 1``, or ``split_meet``). ``t = -1`` (before the first item)
    reads a buffer not yet written; its caller drops the product."""
    tiles = red[0]
    k_boxes = red[5]
    PARTS: gl.constexpr = k_boxes.shape[0]
    COLS: gl.constexpr = tiles.shape[2]
    CHUNK: gl.constexpr = red[1].shape[3]
    buf = _split_buffer(t)
    dq = gl.zeros([COLS, CHUNK], gl.float32, mma_layout(gl.num_warps(), CHUNK))
    for p in gl.static_range(PARTS):
        dq = warpgroup_mma(tiles.index(buf * PARTS + p).permute((1, 0)),
                           box_tile(k_boxes.index(p)).slice(PART * CHUNK, CHUNK, dim=1), dq,
                           use_acc=p > 0, is_async=True)
    return dq


@gluon.jit
def _split_buffer(t):
    """The buffer (and barrier) of item ``t``, ``t = -1`` included (``%`` truncates)."""
    return (t + SPLIT_BUFFERS) % SPLIT_BUFFERS


@gluon.jit
def split_meet(red, t):
    """Wait until every part arrived on barrier ``t % SPLIT_BUFFERS`` for item ``t``; for
    ``t = -1`` at once (parity 1 of a fresh barrier: its phase before the first counts as
    complete), so the first step waits without a branch."""
    use = (t + SPLIT_BUFFERS) // SPLIT_BUFFERS - 1  # t // SPLIT_BUFFERS, rounded down
    mbarrier.wait(red[6].index(_split_buffer(t)), use & 1)


@gluon.jit
def split_tail(red, b, n_items, PART: gl.constexpr):
    """After a part's last step: its product of the last item (``n_items - 1``, once every part
    stored it) added into dQ, then every part's arrival for item ``n_items`` (never stored), so
    that no part's epilogue overwrites its K box while another part's last product reads it."""
    last = n_items - 1
    split_meet(red, last)
    dq = warpgroup_mma_wait(0, deps=[split_dq(red, last, PART)])
    dq_add(dq, red, b, last, PART)
    mbarrier.arrive(red[6].index(n_items % SPLIT_BUFFERS), count=1)
    split_meet(red, n_items)


@gluon.jit
def reduction_smem(res_descs, descs, dq_desc, PARTS: gl.constexpr, SPLIT: gl.constexpr):
    """The dK/dV kernel's shared memory for the dQ reduction: dS^T tiles (``[PARTS, keys,
    queries]``; split: ``SPLIT_BUFFERS`` buffers of them), a float32 dQ box per part, and with
    ``SPLIT`` a barrier per buffer (one arrival per part)."""
    ROWS: gl.constexpr = res_descs[0].block_type.shape[1]
    COLS: gl.constexpr = descs[0].block_type.shape[1]
    dtype: gl.constexpr = descs[0].dtype
    tiles = gl.allocate_shared_memory(dtype, [(SPLIT_BUFFERS if SPLIT else 1) * PARTS, ROWS,
                                              COLS], ds_layout(ROWS, COLS, dtype))
    boxes = gl.allocate_shared_memory(gl.float32, [PARTS] + dq_desc.block_type.shape,
                                      dq_desc.layout)
    if SPLIT:
        meet = gl.allocate_shared_memory(gl.int64, [SPLIT_BUFFERS, 1], mbarrier.MBarrierLayout())
        for i in gl.static_range(SPLIT_BUFFERS):
            mbarrier.init(meet.index(i), count=PARTS)
        smem = (tiles, boxes, meet)
    else:
        smem = (tiles, boxes)
    return smem


@gluon.jit
def part_reduction(out_descs, c: gl.constexpr, h, softmax_scale, k_boxes):
    """Part ``c``'s ``red`` for the dK/dV steps (``out_descs``: dK's and dV's descriptors,
    then with the dQ reduction dQ's and ``reduction_smem``'s tiles; ``k_boxes``: the parts'
    resident K boxes): empty without the reduction, else ``(dS^T tile, dQ box, dQ descriptor,
    h, c)``, split between the parts ``(dS^T tiles, dQ box, dQ descriptor, h, c, K boxes,
    barrier)``."""
    if len(out_descs) == 4:
        smem = out_descs[3]
        if len(smem) == 3:  # split between the parts: every tile, the K boxes, the barrier
            red = (smem[0], smem[1].index(c), out_descs[2], h, softmax_scale, k_boxes, smem[2])
        else:
            red = (smem[0].index(c), smem[1].index(c), out_descs[2], h, softmax_scale)
    else:
        red = ()
    return red


@gluon.jit
def allocate(res_descs, descs, PARTS: gl.constexpr, STAGES: gl.constexpr):
    """``(resident boxes [PARTS, 1, rows, 1, D], io, resident barrier)`` in shared memory; io:
    the streamed pair's descriptors, ring of ``STAGES`` slots, "ready" and "empty" barriers."""
    a, b = res_descs
    c, d = descs
    res = (gl.allocate_shared_memory(a.dtype, [PARTS] + a.block_type.shape, a.layout),
           gl.allocate_shared_memory(b.dtype, [PARTS] + b.block_type.shape, b.layout))
    ring = (gl.allocate_shared_memory(c.dtype, [STAGES] + c.block_type.shape, c.layout),
            gl.allocate_shared_memory(d.dtype, [STAGES] + d.block_type.shape, d.layout))
    layout: gl.constexpr = mbarrier.MBarrierLayout()
    res_bar = gl.allocate_shared_memory(gl.int64, [1], layout)
    ready = gl.allocate_shared_memory(gl.int64, [STAGES, 1], layout)
    empty = gl.allocate_shared_memory(gl.int64, [STAGES, 1], layout)
    mbarrier.init(res_bar, count=1)
    for i in gl.static_range(STAGES):
        mbarrier.init(ready.index(i), count=1)
        mbarrier.init(empty.index(i), count=PARTS)
    return res, (descs, ring, ready, empty), res_bar
