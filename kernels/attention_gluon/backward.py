"""Gluon attention backward kernels for sm_90: TMA loads into mbarrier-guarded shared-memory
rings, wgmma (``warpgroup_mma``) with float32 accumulators for every product, no atomics.

Per batch and head (q, k rotated: plain full softmax attention), with ``g = dL/d out``,
``c = softmax_scale``, ``qk_scale = c log2(e)`` and, from ``.backward_stats``,
``lse2 = lse log2(e)``, ``delta = rowsum(g * out) - dlse``:

    p = 2^(qk_scale q k^T - lse2),  dv = p^T g,  dp = g v^T,  ds = p (dp - delta),
    dq = c ds k,  dk = c ds^T q

- ``attention_bwd_dkdv_kernel``, one program per ``BLOCK_N`` keys: K, V resident in shared
  memory, Q, dO streamed over the query blocks. Keys on the rows, so P^T and dS^T leave their
  wgmmas in the layout of the next one's register A operand: ``S^T = K Q^T,
  P^T = 2^(qk_scale S^T - lse2), dP^T - delta = V dO^T + (-delta)`` (the accumulator starts
  at -delta: no delta live beside P^T, dP^T), ``dS^T = P^T (dP^T - delta), dV += P^T dO,
  dK += dS^T Q``.
- ``attention_bwd_dq_kernel``, one program per ``BLOCK_M`` queries: Q, dO resident, K, V
  streamed: ``S = Q K^T, P = 2^(qk_scale S - lse2), dP = dO V^T, dS = P (dP - delta),
  dQ += dS K``.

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
each pair and both halves in one thread, so no value moves), and the kernels return the
gradients with respect to the unrotated q and k: no rotation pass over dq and dk follows.
"""
from triton.experimental import gluon
from triton.experimental.gluon import language as gl
from triton.experimental.gluon.language.nvidia.hopper import (fence_async_shared, mbarrier,
                                                              tma, warpgroup_mma,
                                                              warpgroup_mma_wait)

from .rotation import rotate_values
from .tile_ops import box_tile, issue_nt, mma_layout

__all__ = ["attention_bwd_dkdv_kernel", "attention_bwd_dq_kernel"]


@gluon.jit
def _load_block(io, j, slot, b, h):
    """Streamed block ``j`` (both boxes) into ring slot ``slot`` by TMA, on its "ready" barrier:
    ``expect`` (this phase's one arrival) counts the bytes of the two boxes."""
    descs, rings, ready, empty = io
    ROWS: gl.constexpr = rings[0].shape[2]
    bar = ready.index(slot)
    mbarrier.expect(bar, descs[0].block_type.nbytes + descs[1].block_type.nbytes)
    for i in gl.static_range(2):
        tma.async_copy_global_to_shared(descs[i], [b, j * ROWS, h, 0], bar, rings[i].index(slot))


@gluon.jit
def _feed(res_descs, res_boxes, res_bar, io, b, h, start, n_blocks, PRODUCER: gl.constexpr):
    """The resident pair of every part (``[PARTS, 1, rows, 1, D]`` boxes, part ``c`` at token
    ``start + c rows``; one ``expect`` of all their bytes), then the streamed blocks: all, each
    once both consumers released its slot (``PRODUCER``: the producer warp), or the first
    ``STAGES`` (one partition: ``_release`` loads the rest)."""
    STAGES: gl.constexpr = io[1][0].shape[0]
    PARTS: gl.constexpr = res_boxes[0].shape[0]
    ROWS: gl.constexpr = res_boxes[0].shape[2]
    mbarrier.expect(res_bar, PARTS * (res_descs[0].block_type.nbytes
                                      + res_descs[1].block_type.nbytes))
    for c in gl.static_range(PARTS):
        for i in gl.static_range(2):
            tma.async_copy_global_to_shared(res_descs[i], [b, start + c * ROWS, h, 0], res_bar,
                                            res_boxes[i].index(c))
    for j in range(n_blocks if PRODUCER else gl.minimum(n_blocks, STAGES)):
        if PRODUCER:
            mbarrier.wait(io[3].index(j % STAGES), ((j // STAGES) & 1) ^ 1)
        _load_block(io, j, j % STAGES, b, h)


@gluon.jit
def _release(j, io, b, h, n_blocks, PRODUCER: gl.constexpr):
    """Slot ``j % STAGES`` is read no more by this partition: arrive on its "empty" barrier
    (``PRODUCER``), or refill it with block ``j + STAGES`` behind a CTA barrier."""
    STAGES: gl.constexpr = io[1][0].shape[0]
    if PRODUCER:
        mbarrier.arrive(io[3].index(j % STAGES), count=1)
    else:
        gl.thread_barrier()
        if j + STAGES < n_blocks:
            _load_block(io, j + STAGES, j % STAGES, b, h)


@gluon.jit
def _stats_rows(stats, b, h):
    """The (b, h) rows of the ``(B, H, S_PAD)`` lse2 and delta (int64 offset)."""
    lse2_ptr, delta_ptr, S_PAD = stats
    base = (b.to(gl.int64) * gl.num_programs(1) + h) * S_PAD
    return lse2_ptr + base, delta_ptr + base


@gluon.jit
def _operand(x, acc_layout: gl.constexpr, dtype: gl.constexpr):
    """Float32 tile ``x`` in ``dtype`` as the register A operand of a wgmma into ``acc_layout``."""
    layout: gl.constexpr = gl.DotOperandLayout(operand_index=0, parent=acc_layout, k_width=2)
    return gl.convert_layout(x.to(dtype), layout)


@gluon.jit
def _grads_out(grads, boxes, descs, b, row, h, rope, ROTATE: gl.constexpr,
               INTERLEAVED: gl.constexpr):
    """Float32 tiles ``grads`` out through the resident ``boxes``, one TMA store each; tile
    ``ROTATE`` (-1: none) turned back by Geo-RoPE first (``rope``: ``(table, S)``; tokens
    ``row ..`` of batch ``b``)."""
    for i in gl.static_range(len(grads)):
        grad = grads[i]
        if i == ROTATE:
            table, S = rope
            grad = rotate_values(grad, table, b, row, S, INTERLEAVED, True)
        box_tile(boxes[i]).store(grad.to(descs[i].dtype))
    fence_async_shared()
    for i in gl.static_range(len(grads)):
        tma.async_copy_shared_to_global(descs[i], [b, row, h, 0], boxes[i])
    tma.store_wait(0)


@gluon.jit
def _stats_cols(stats, j, BLOCK_M: gl.constexpr, layout: gl.constexpr):
    """``(lse2, delta)`` of query block ``j`` along the columns of ``layout`` (padded rows)."""
    lse2_ptr, delta_ptr = stats
    cols = j * BLOCK_M + gl.arange(0, BLOCK_M, layout=gl.SliceLayout(0, layout))
    return gl.load(lse2_ptr + cols), gl.load(delta_ptr + cols)


@gluon.jit
def _dkdv_step(j, k, v, dk, dv, lse2, delta, qk_scale, stats, io, b, h, n_blocks,
               PRODUCER: gl.constexpr, st_layout: gl.constexpr, kv_layout: gl.constexpr):
    """Query block ``j`` (its ``lse2``, ``delta`` given), then its slot released; returns dK,
    dV and the next block's stats, loaded while the accumulating wgmmas run."""
    descs, rings, ready, empty = io
    q_ring, g_ring = rings
    STAGES: gl.constexpr = q_ring.shape[0]
    BLOCK_M: gl.constexpr = q_ring.shape[2]
    ROWS: gl.constexpr = k.shape[0]
    slot = j % STAGES
    q_box = q_ring.index(slot)
    g_box = g_ring.index(slot)
    mbarrier.wait(ready.index(slot), (j // STAGES) & 1)
    acc = gl.zeros([ROWS, BLOCK_M], gl.float32, st_layout) - gl.expand_dims(delta, 0)
    dpt = warpgroup_mma(v, box_tile(g_box).permute((1, 0)), acc, is_async=True)
    st = issue_nt(k, q_box, st_layout)
    dpt, st = warpgroup_mma_wait(0, deps=[dpt, st])
    pt = gl.exp2(st * qk_scale - gl.expand_dims(lse2, 0))
    dst_op = _operand(pt * dpt, kv_layout, q_ring.dtype)
    pt_op = _operand(pt, kv_layout, q_ring.dtype)
    dv = warpgroup_mma(pt_op, box_tile(g_box), dv, is_async=True)
    dk = warpgroup_mma(dst_op, box_tile(q_box), dk, is_async=True)
    lse2, delta = _stats_cols(stats, gl.minimum(j + 1, n_blocks - 1), BLOCK_M, st_layout)
    dk, dv, pt_op, dst_op = warpgroup_mma_wait(0, deps=[dk, dv, pt_op, dst_op])
    _release(j, io, b, h, n_blocks, PRODUCER)
    return dk, dv, lse2, delta


@gluon.jit
def _dkdv_part(c: gl.constexpr, res_boxes, res_bar, out_descs, io, stats, b, h, start_n, S,
               n_blocks, qk_scale, softmax_scale, rope, PRODUCER: gl.constexpr,
               HAS_ROPE: gl.constexpr, INTERLEAVED: gl.constexpr):
    """Part ``c``'s keys (resident K, V boxes) over all query blocks; dK, dV out through them
    (dK turned back by Geo-RoPE with ``HAS_ROPE``)."""
    k_boxes, v_boxes = res_boxes
    dk_desc, dv_desc = out_descs
    ROWS: gl.constexpr = k_boxes.shape[2]
    HEAD_DIM: gl.constexpr = k_boxes.shape[4]
    BLOCK_M: gl.constexpr = io[1][0].shape[2]
    st_layout: gl.constexpr = mma_layout(gl.num_warps(), BLOCK_M)
    kv_layout: gl.constexpr = mma_layout(gl.num_warps(), HEAD_DIM)
    gl.static_assert(ROWS == 16 * gl.num_warps(), "4 warps per 64 key rows")
    k_box = k_boxes.index(c)
    v_box = v_boxes.index(c)
    stats = _stats_rows(stats, b, h)
    lse2, delta = _stats_cols(stats, 0, BLOCK_M, st_layout)
    dk = gl.zeros([ROWS, HEAD_DIM], gl.float32, kv_layout)
    dv = gl.zeros([ROWS, HEAD_DIM], gl.float32, kv_layout)
    mbarrier.wait(res_bar, 0)
    for j in range(n_blocks):
        dk, dv, lse2, delta = _dkdv_step(j, box_tile(k_box), box_tile(v_box), dk, dv, lse2, delta,
                                         qk_scale, stats, io, b, h, n_blocks, PRODUCER,
                                         st_layout, kv_layout)
    _grads_out((dv, dk * softmax_scale), (v_box, k_box), (dv_desc, dk_desc), b,
               start_n + c * ROWS, h, rope, 1 if HAS_ROPE else -1, INTERLEAVED)


@gluon.jit
def _dq_step(j, q, g, dq, lse2, delta, qk_scale, S, io, b, h, n_blocks, MASKED: gl.constexpr,
             PRODUCER: gl.constexpr, s_layout: gl.constexpr, dq_layout: gl.constexpr):
    """Key block ``j`` of the dQ kernel (module docstring), then its slot released.
    ``MASKED``: keys at or past S get s = -inf (the partial last block)."""
    descs, rings, ready, empty = io
    k_ring, v_ring = rings
    STAGES: gl.constexpr = k_ring.shape[0]
    BLOCK_N: gl.constexpr = k_ring.shape[2]
    slot = j % STAGES
    k_box = k_ring.index(slot)
    mbarrier.wait(ready.index(slot), (j // STAGES) & 1)
    s = issue_nt(q, k_box, s_layout)
    dp = issue_nt(g, v_ring.index(slot), s_layout)
    s = warpgroup_mma_wait(1, deps=[s])
    if MASKED:
        cols = j * BLOCK_N + gl.arange(0, BLOCK_N, layout=gl.SliceLayout(0, s_layout))
        s = gl.where(gl.expand_dims(cols < S, 0), s, float("-inf"))
    p = gl.exp2(s * qk_scale - gl.expand_dims(lse2, 1))
    dp = warpgroup_mma_wait(0, deps=[dp])
    ds_op = _operand(p * (dp - gl.expand_dims(delta, 1)), dq_layout, k_ring.dtype)
    dq = warpgroup_mma(ds_op, box_tile(k_box), dq, is_async=True)
    dq, ds_op = warpgroup_mma_wait(0, deps=[dq, ds_op])
    _release(j, io, b, h, n_blocks, PRODUCER)
    return dq


@gluon.jit
def _dq_part(c: gl.constexpr, res_boxes, res_bar, outs, io, stats, b, h, start_m, S, n_blocks,
             qk_scale, softmax_scale, rope, PRODUCER: gl.constexpr, HAS_ROPE: gl.constexpr,
             INTERLEAVED: gl.constexpr):
    """Part ``c``'s queries (resident Q, dO) over all key blocks; dQ out through the Q box
    (turned back by Geo-RoPE with ``HAS_ROPE``)."""
    q_boxes, g_boxes = res_boxes
    lse2_ptr, delta_ptr = _stats_rows(stats, b, h)
    ROWS: gl.constexpr = q_boxes.shape[2]
    HEAD_DIM: gl.constexpr = q_boxes.shape[4]
    k_ring = io[1][0]
    BLOCK_N: gl.constexpr = k_ring.shape[2]
    s_layout: gl.constexpr = mma_layout(gl.num_warps(), BLOCK_N)
    dq_layout: gl.constexpr = mma_layout(gl.num_warps(), HEAD_DIM)
    gl.static_assert(ROWS == 16 * gl.num_warps(), "4 warps per 64 query rows")
    row0 = start_m + c * ROWS
    rows = row0 + gl.arange(0, ROWS, layout=gl.SliceLayout(1, s_layout))
    lse2 = gl.load(lse2_ptr + rows)
    delta = gl.load(delta_ptr + rows)
    q = box_tile(q_boxes.index(c))
    g = box_tile(g_boxes.index(c))
    dq = gl.zeros([ROWS, HEAD_DIM], gl.float32, dq_layout)
    mbarrier.wait(res_bar, 0)
    n_full = S // BLOCK_N
    for j in range(n_full):
        dq = _dq_step(j, q, g, dq, lse2, delta, qk_scale, S, io, b, h, n_blocks, False,
                      PRODUCER, s_layout, dq_layout)
    if n_full < n_blocks:
        dq = _dq_step(n_full, q, g, dq, lse2, delta, qk_scale, S, io, b, h, n_blocks, True,
                      PRODUCER, s_layout, dq_layout)
    _grads_out((dq * softmax_scale,), (q_boxes.index(c),), outs, b, row0, h, rope,
               0 if HAS_ROPE else -1, INTERLEAVED)


@gluon.jit
def _allocate(res_descs, descs, PARTS: gl.constexpr, STAGES: gl.constexpr):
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


@gluon.jit
def _run(res_descs, descs, outs, stats, S, qk_scale, softmax_scale, rope, DKDV: gl.constexpr,
         STAGES: gl.constexpr, WARP_SPECIALIZE: gl.constexpr, CONSUMER_REGS: gl.constexpr,
         PRODUCER_REGS: gl.constexpr, HAS_ROPE: gl.constexpr, INTERLEAVED: gl.constexpr):
    """A kernel: ``_part`` over its resident rows, in one partition or 2 beside a producer."""
    PARTS: gl.constexpr = 2 if WARP_SPECIALIZE else 1
    h = gl.program_id(1)
    b = gl.program_id(2)
    start = gl.program_id(0) * (PARTS * res_descs[0].block_type.shape[1])
    res, io, res_bar = _allocate(res_descs, descs, PARTS, STAGES)
    n_blocks = gl.cdiv(S, descs[0].block_type.shape[1])
    if WARP_SPECIALIZE:
        gl.warp_specialize([
            (_dkdv_part if DKDV else _dq_part, (0, res, res_bar, outs, io, stats, b, h, start,
                                                S, n_blocks, qk_scale, softmax_scale, rope,
                                                True, HAS_ROPE, INTERLEAVED)),
            (_dkdv_part if DKDV else _dq_part, (1, res, res_bar, outs, io, stats, b, h, start,
                                                S, n_blocks, qk_scale, softmax_scale, rope,
                                                True, HAS_ROPE, INTERLEAVED)),
            (_feed, (res_descs, res, res_bar, io, b, h, start, n_blocks, True))],
            [4, 1], [CONSUMER_REGS, PRODUCER_REGS])
    else:
        _feed(res_descs, res, res_bar, io, b, h, start, n_blocks, False)
        # constexpr arguments go by name: a tuple would carry them as runtime values
        args = (0, res, res_bar, outs, io, stats, b, h, start, S, n_blocks, qk_scale,
                softmax_scale, rope)
        if DKDV:
            _dkdv_part(*args, PRODUCER=False, HAS_ROPE=HAS_ROPE, INTERLEAVED=INTERLEAVED)
        else:
            _dq_part(*args, PRODUCER=False, HAS_ROPE=HAS_ROPE, INTERLEAVED=INTERLEAVED)


@gluon.jit
def attention_bwd_dkdv_kernel(
    # TMA descriptors over (B, S, H, D) 16-bit tensors, boxes [1, BLOCK_N / PARTS, 1, D] (k,
    # v, dk, dv), [1, BLOCK_M, 1, D] (q, dout); a program per (BLOCK_N keys, head, batch)
    k_desc, v_desc, dk_desc, dv_desc, q_desc, g_desc,
    # pointers
    lse2_ptr, delta_ptr,            # (B, H, S_PAD) float32: attention_bwd_stats_kernel's
    cos_ptr, sin_ptr,               # HAS_ROPE: (B, S, D/2) float32 tables (geometry.py), unit
                                    # pair stride; else any pointers, never read
    # sizes
    S, S_PAD,                       # tokens per sequence; the stats' row length
    # strides (elements) of the tables: batch, token
    stride_tb, stride_ts,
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
    num_warps: gl.constexpr,        # one partition: BLOCK_N / 16; ws: 4 (consumer 0)
):
    table = (cos_ptr, sin_ptr, stride_tb, stride_ts)
    _run((k_desc, v_desc), (q_desc, g_desc), (dk_desc, dv_desc), (lse2_ptr, delta_ptr, S_PAD),
         S, qk_scale, softmax_scale, (table, S), True, STAGES, WARP_SPECIALIZE, CONSUMER_REGS,
         PRODUCER_REGS, HAS_ROPE, INTERLEAVED)


@gluon.jit
def attention_bwd_dq_kernel(
    # TMA descriptors over (B, S, H, D) 16-bit tensors, boxes [1, BLOCK_M / PARTS, 1, D] (q,
    # dout, dq), [1, BLOCK_N, 1, D] (k, v); a program per (BLOCK_M queries, head, batch)
    q_desc, g_desc, dq_desc, k_desc, v_desc,
    # pointers
    lse2_ptr, delta_ptr,            # (B, H, S_PAD) float32: attention_bwd_stats_kernel's
    cos_ptr, sin_ptr,               # HAS_ROPE: (B, S, D/2) float32 tables (geometry.py), unit
                                    # pair stride; else any pointers, never read
    # sizes
    S, S_PAD,                       # tokens per sequence; the stats' row length
    # strides (elements) of the tables: batch, token
    stride_tb, stride_ts,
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
    num_warps: gl.constexpr,        # one partition: BLOCK_M / 16; ws: 4 (consumer 0)
):
    table = (cos_ptr, sin_ptr, stride_tb, stride_ts)
    _run((q_desc, g_desc), (k_desc, v_desc), (dq_desc,), (lse2_ptr, delta_ptr, S_PAD), S,
         qk_scale, softmax_scale, (table, S), False, STAGES, WARP_SPECIALIZE, CONSUMER_REGS,
         PRODUCER_REGS, HAS_ROPE, INTERLEAVED)
