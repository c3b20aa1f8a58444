"""Gluon attention forward kernel for sm_90: TMA loads into mbarrier-guarded shared-memory
rings, wgmma (``warpgroup_mma``) for both products, FlashAttention-3's intra-warpgroup overlap,
warp specialisation (a TMA producer warp, consumer warpgroups).

Math per batch ``b`` and head ``h`` over ``S`` tokens (k arrives rotated by Geo-RoPE; q too,
or with ``HAS_ROPE`` each consumer rotates its Q tile, ``rotation.py``):

    s = c q k^T  (c = softmax_scale > 0),  lse = logsumexp(s, -1),  out = exp(s - lse) v

(lse natural log, float32, ``(B, H, S)``). Online softmax over key blocks in base 2
(``softmax.py``), with ``qk_scale = c log2(e)``:

    m' = max(m, qk_scale * rowmax(q k^T)),   p = 2^(qk_scale q k^T - m'),
    alpha = 2^(m - m'),   l' = alpha l + rowsum(p),   o' = alpha o + p v,

then ``out = o / l`` and ``lse = ln(2) (m + log2(l))``. The row max is taken before the scale
(valid because c > 0), so each score costs one FMA and one exp2. Accumulators are float32; p is
rounded to the token dtype as the register A operand of the P V wgmma.

Token I/O: 4-D TMA descriptors over the ``(B, S, H, D)`` tensors (any batch/sequence/head
strides), each tile one box ``[1, rows, 1, D]``. Rows past S are zero-filled on load and dropped
on store by the hardware per batch, so a tail block never reads or writes another batch's
tokens; key columns past S get ``s = -inf`` (block 0 and a partial last block, both peeled off
the loop), and zero V rows add nothing. The output tile goes out through the Q tile's shared
memory (its last reader, the final Q K^T wgmma, has completed) with one TMA store.

With ``HAS_MASK`` a group table (``masks.py``) and its block map for this tile
(``..attention.blocks``) set the loop: producer and consumers walk the program's key blocks,
every pair allowed then some, as one sequence of ring uses (their phases agree however long it
is; an empty row uses none: out = 0, lse = -inf), masking the first and the partly allowed.
A consumer reads the next partly allowed block's index a step ahead, and a masked step's table
entries before it waits for K, so neither load's latency sits between S and the softmax.

Per warpgroup of 64 query rows the key loop is pipelined across the two products:

    iteration j:  issue S_j = Q K_j^T (async);  issue O += P_{j-1} V_{j-1} (async);
                  wait until only the newer wgmma is in flight (S_j done);
                  softmax of S_j (P_j, alpha_j) while the tensor cores run P_{j-1} V_{j-1};
                  wait for O (P_{j-1} stays live until then: it is a register operand;
                  P_j passes through the same wait);
                  O *= alpha_j.

``gl.warp_specialize`` runs ``CONSUMERS`` consumer warpgroups (the default partition and
``CONSUMERS - 1`` workers, one 64-row Q tile each) and a 1-warp producer that loads the Q tiles
and streams K and V through rings of ``STAGES`` slots, with separate barriers (S_j starts once
K_j lands): per slot a "ready" barrier (count 1: the producer's ``expect`` counts one box's
bytes) and an "empty" one (count ``CONSUMERS``: each consumer arrives once per use, after the
wgmma reading it completed), which the producer waits with the flipped phase, so the first pass
over the ring does not block. ``setmaxnreg`` moves registers to the consumers (the launch's
``maxnreg`` sets the total). With ``PINGPONG`` the consumers issue their wgmmas in turn.

With ``HAS_ROPE`` a consumer rotates its Q tile in shared memory between the Q barrier and its
first wgmma (the other tiles and the K/V loads are not held up), its cosines and sines loaded
before the barrier is waited for; with ``SAVE_Q_ROT`` it also stores it (one TMA store, waited
for before the epilogue reuses the tile) for the backward.

One program per tile here; ``forward_persistent.py`` runs the same key loop
(``ws_first_keys``, ``ws_later_keys``) in a persistent grid, its ring uses and turns counting on
over a program's tiles, hence the loop's ring-use and turn arguments.
"""
from triton.experimental import gluon
from triton.experimental.gluon import language as gl
from triton.experimental.gluon.language.nvidia.hopper import (mbarrier, tma, warpgroup_mma,
                                                              warpgroup_mma_wait)

from .masks import listed_block, listed_row
from .rotation import q_landed
from .softmax import NO_MASK, PAIR_MASK, TAIL_MASK, epilogue, softmax_step, with_entries
from .tile_ops import box_tile, issue_nt, mma_layout

__all__ = ["attention_fwd_ws_kernel", "allocate", "load_q", "load_kv", "ws_first_keys",
           "ws_later_keys"]


@gluon.jit
def load_q(desc, q_boxes, first, bar, b, h, start_m, CONSUMERS: gl.constexpr):
    """A tile's Q boxes by TMA on ``bar`` (one ``expect`` of their bytes): consumer c's rows
    ``start_m + 64 c`` of head ``h`` into box ``first + c``."""
    SUB_M: gl.constexpr = q_boxes.shape[2]
    mbarrier.expect(bar, CONSUMERS * desc.block_type.nbytes)
    for c in gl.static_range(CONSUMERS):
        tma.async_copy_global_to_shared(desc, [b, start_m + c * SUB_M, h, 0], bar,
                                        q_boxes.index(first + c))


@gluon.jit
def load_kv(j, start_n, descs, rings, bars, b, h_kv):
    """Ring use ``j`` (slot ``j % STAGES``, whose use ``j // STAGES`` sets the phases): K, then
    V, of keys ``start_n ..`` by TMA once all consumers released the slot; its "ready" barrier
    completes when the box has landed (``expect``: the phase's one arrival)."""
    STAGES: gl.constexpr = rings[1].shape[0]
    slot = j % STAGES
    phase = (j // STAGES) & 1
    for i in gl.static_range(1, 3):  # K (descs, rings 1, bars 1-2), then V (2, 3-4)
        mbarrier.wait(bars[2 * i].index(slot), phase ^ 1)
        bar = bars[2 * i - 1].index(slot)
        mbarrier.expect(bar, descs[i].block_type.nbytes)
        tma.async_copy_global_to_shared(descs[i], [b, start_n, h_kv, 0], bar,
                                        rings[i].index(slot))


@gluon.jit
def _ws_producer(descs, rings, bars, b, h, h_kv, start_m, n_blocks, walk,
                 HAS_MASK: gl.constexpr):
    """The producer warp: the Q tiles (head ``h``) on one barrier, then K and V (head ``h_kv``)
    of every key block (``HAS_MASK``: those ``walk`` lists) through the rings (``load_kv``)."""
    BLOCK_N: gl.constexpr = rings[1].shape[2]
    load_q(descs[0], rings[0], 0, bars[0].index(0), b, h, start_m, rings[0].shape[0])
    if HAS_MASK:
        lists, n_every, n = walk
        for j in range(n):
            load_kv(j, listed_block(lists, n_every, j) * BLOCK_N, descs, rings, bars, b, h_kv)
    else:
        for j in range(n_blocks):
            load_kv(j, j * BLOCK_N, descs, rings, bars, b, h_kv)


@gluon.jit
def _ws_step(j, turn, start_n, c: gl.constexpr, q, p, o, m_i, l_i, qk_scale, S, mask, rings,
             bars, MASKED: gl.constexpr, PINGPONG: gl.constexpr, s_layout: gl.constexpr,
             o_layout: gl.constexpr, dtype: gl.constexpr):
    """Ring use ``j`` (keys ``start_n ..``; ``MASKED``, ``mask``: ``softmax_step``) of
    consumer ``c``, after ring use ``j - 1`` of the same row: frees K_j's slot once S_j is
    done, V_{j-1}'s once O is. ``PINGPONG``: the consumers issue their two wgmmas in turn (c
    waits for its turn barrier, then passes it to c + 1), so one's softmax overlaps the
    others' products; consumer 0 goes first; ``turn``: the consumer's steps before this one."""
    k_ring, v_ring = rings[1], rings[2]
    k_ready, k_empty, v_ready, v_empty, turns = bars[1:6]
    CONSUMERS: gl.constexpr = turns.shape[0]
    STAGES: gl.constexpr = k_ring.shape[0]
    FIRST: gl.constexpr = 1 if c == 0 else 0
    NEXT: gl.constexpr = (c + 1) % CONSUMERS
    slot = j % STAGES
    prev = (j - 1) % STAGES
    if MASKED > PAIR_MASK:
        mask = with_entries(mask, start_n, MASKED - PAIR_MASK, s_layout, q.shape[0])
    mbarrier.wait(k_ready.index(slot), (j // STAGES) & 1)
    if PINGPONG:
        mbarrier.wait(turns.index(c), (turn + FIRST) & 1)
    s = issue_nt(q, k_ring.index(slot), s_layout)
    mbarrier.wait(v_ready.index(prev), ((j - 1) // STAGES) & 1)
    o = warpgroup_mma(p, box_tile(v_ring.index(prev)), o, is_async=True)
    if PINGPONG:
        mbarrier.arrive(turns.index(NEXT), count=1)
    s = warpgroup_mma_wait(1, deps=[s])
    mbarrier.arrive(k_empty.index(slot), count=1)
    p_next, alpha, m_i, l_i = softmax_step(s, m_i, l_i, qk_scale, start_n, S, mask, MASKED,
                                           s_layout, o_layout, dtype)
    # P_j goes through the wait with P_{j-1}: packed into the registers of the next step's
    # operand before it, it could overwrite the ones this P V wgmma still reads (ptxas then
    # serialises every wgmma of the kernel) or be repacked after it with byte permutes.
    o, p, p_next = warpgroup_mma_wait(0, deps=[o, p, p_next])
    mbarrier.arrive(v_empty.index(prev), count=1)
    o = o * gl.expand_dims(alpha, 1)
    return p_next, o, m_i, l_i


@gluon.jit
def _ws_first(j, q, S, start_n, mask, qk_scale, rings, bars, MASKED: gl.constexpr,
              s_layout: gl.constexpr, o_layout: gl.constexpr, dtype: gl.constexpr):
    """Ring use ``j``, a row's first (keys ``start_n ..``): ``(p, m, l)`` of S = Q K^T from
    m = -inf, l = 0."""
    SUB_M: gl.constexpr = q.shape[0]
    STAGES: gl.constexpr = rings[1].shape[0]
    if MASKED > PAIR_MASK:
        mask = with_entries(mask, start_n, MASKED - PAIR_MASK, s_layout, SUB_M)
    slot = j % STAGES
    mbarrier.wait(bars[1].index(slot), (j // STAGES) & 1)
    s = warpgroup_mma_wait(0, deps=[issue_nt(q, rings[1].index(slot), s_layout)])
    mbarrier.arrive(bars[2].index(slot), count=1)
    m_i = gl.full([SUB_M], float("-inf"), gl.float32, gl.SliceLayout(1, s_layout))
    l_i = gl.zeros([SUB_M], gl.float32, gl.SliceLayout(1, s_layout))
    p, alpha, m_i, l_i = softmax_step(s, m_i, l_i, qk_scale, start_n, S, mask, MASKED,
                                      s_layout, o_layout, dtype)
    return p, m_i, l_i


@gluon.jit
def _ws_last(p, o, n, rings, bars):
    """O += P V of ring use ``n - 1``, a row's last, waited for; then V's slot is freed (the
    persistent kernel's producer refills it for its next tile)."""
    STAGES: gl.constexpr = rings[2].shape[0]
    last = (n - 1) % STAGES
    mbarrier.wait(bars[3].index(last), ((n - 1) // STAGES) & 1)
    o = warpgroup_mma(p, box_tile(rings[2].index(last)), o, is_async=True)
    o, p = warpgroup_mma_wait(0, deps=[o, p])
    mbarrier.arrive(bars[4].index(last), count=1)
    return o


@gluon.jit
def ws_first_keys(q, S, base, qk_scale, rings, bars, s_layout: gl.constexpr,
                  o_layout: gl.constexpr, dtype: gl.constexpr):
    """``(p, m, l)`` of key block 0 (ring use ``base``), masked by S, for ``ws_later_keys``."""
    return _ws_first(base, q, S, 0, None, qk_scale, rings, bars, TAIL_MASK, s_layout, o_layout,
                     dtype)


@gluon.jit
def ws_later_keys(c: gl.constexpr, q, first, S, n_blocks, base, turn, qk_scale, rings, bars,
                  PINGPONG: gl.constexpr, s_layout: gl.constexpr, o_layout: gl.constexpr,
                  dtype: gl.constexpr):
    """``(o, m, l)`` of consumer ``c`` over every key block, block 0's ``first``
    (``ws_first_keys``) given: block j is ring use ``base + j`` and the step's turn ``turn + j
    - 1``; a partial last block masked by S."""
    SUB_M: gl.constexpr = q.shape[0]
    HEAD_DIM: gl.constexpr = q.shape[1]
    BLOCK_N: gl.constexpr = rings[1].shape[2]
    p, m_i, l_i = first
    o = gl.zeros([SUB_M, HEAD_DIM], gl.float32, o_layout)
    n_full = S // BLOCK_N
    for j in range(1, n_full):
        p, o, m_i, l_i = _ws_step(base + j, turn + j - 1, j * BLOCK_N, c, q, p, o, m_i, l_i,
                                  qk_scale, S, None, rings, bars, NO_MASK, PINGPONG, s_layout,
                                  o_layout, dtype)
    if (n_full > 0) & (n_full < n_blocks):
        p, o, m_i, l_i = _ws_step(base + n_full, turn + n_full - 1, n_full * BLOCK_N, c, q, p,
                                  o, m_i, l_i, qk_scale, S, None, rings, bars, TAIL_MASK,
                                  PINGPONG, s_layout, o_layout, dtype)
    return _ws_last(p, o, base + n_blocks, rings, bars), m_i, l_i


@gluon.jit
def _ws_listed_keys(c: gl.constexpr, q, S, walk, mask, qk_scale, rings, bars,
                    PAIRS: gl.constexpr, PINGPONG: gl.constexpr, s_layout: gl.constexpr,
                    o_layout: gl.constexpr, dtype: gl.constexpr):
    """``(o, m, l)`` of consumer ``c`` over the blocks of the program's block-map row (``walk``:
    ``masks.listed_row``): ring use j is its item j (kind 0 first), as the producer counts.
    The first block is masked pair by pair whatever its kind
    (``mask``, ``PAIRS``: ``softmax_step``), the other kind-0 blocks run unmasked. An empty
    row touches no ring barrier: ``o = 0, m = -inf, l = 0``."""
    SUB_M: gl.constexpr = q.shape[0]
    HEAD_DIM: gl.constexpr = q.shape[1]
    BLOCK_N: gl.constexpr = rings[1].shape[2]
    lists, n_every, n = walk
    m_i = gl.full([SUB_M], float("-inf"), gl.float32, gl.SliceLayout(1, s_layout))
    l_i = gl.zeros([SUB_M], gl.float32, gl.SliceLayout(1, s_layout))
    o = gl.zeros([SUB_M, HEAD_DIM], gl.float32, o_layout)
    if n > 0:
        first = listed_block(lists, n_every, 0) * BLOCK_N
        p, m_i, l_i = _ws_first(0, q, S, first, mask, qk_scale, rings, bars, PAIRS, s_layout,
                                o_layout, dtype)
        for j in range(1, n_every):
            p, o, m_i, l_i = _ws_step(j, j - 1, 0, c, q, p, o, m_i, l_i, qk_scale, S, mask,
                                      rings, bars, NO_MASK, PINGPONG, s_layout, o_layout, dtype)
        j0 = gl.maximum(n_every, 1)
        block = listed_block(lists, n_every, gl.minimum(j0, n - 1))
        for j in range(j0, n):
            start_n = block * BLOCK_N
            block = listed_block(lists, n_every, gl.minimum(j + 1, n - 1))  # loaded a step ahead
            p, o, m_i, l_i = _ws_step(j, j - 1, start_n, c, q, p, o, m_i, l_i, qk_scale, S,
                                      mask, rings, bars, PAIRS, PINGPONG, s_layout, o_layout,
                                      dtype)
        o = _ws_last(p, o, n, rings, bars)
    return o, m_i, l_i


@gluon.jit
def _ws_consumer(c: gl.constexpr, common, PINGPONG: gl.constexpr, HAS_ROPE: gl.constexpr,
                 INTERLEAVED: gl.constexpr, SAVE_Q_ROT: gl.constexpr, PAIRS: gl.constexpr):
    """Consumer warpgroup ``c``: the 64 query rows ``start_m + 64 c`` (rotated in shared memory
    first with ``HAS_ROPE``) through the pipelined key loop (module docstring; every key
    block, or with a mask, ``PAIRS`` its ``softmax_step`` mode, those its block-map row
    lists), then its epilogue."""
    rings, bars, outs, table, groups, walk, b, h, H, start_m, S, n_blocks, qk_scale = common
    q_boxes, k_ring = rings[0], rings[1]
    o_desc, q_rot_desc, lse_ptr = outs
    gl.static_assert(c < q_boxes.shape[0], "consumer index")
    gl.static_assert(HAS_ROPE or not SAVE_Q_ROT, "SAVE_Q_ROT stores the rotated Q tile")
    SUB_M: gl.constexpr = q_boxes.shape[2]
    BLOCK_N: gl.constexpr = k_ring.shape[2]
    HEAD_DIM: gl.constexpr = q_boxes.shape[4]
    dtype: gl.constexpr = o_desc.dtype
    s_layout: gl.constexpr = mma_layout(gl.num_warps(), BLOCK_N)
    o_layout: gl.constexpr = mma_layout(gl.num_warps(), HEAD_DIM)
    row0 = start_m + c * SUB_M
    q_box = q_boxes.index(c)
    q = box_tile(q_box)
    q_landed(q, bars[0], 0, 0, table, b, row0, S, HAS_ROPE, INTERLEAVED)
    if SAVE_Q_ROT:
        tma.async_copy_shared_to_global(q_rot_desc, [b, row0, h, 0], q_box)
    if PAIRS != NO_MASK:
        o, m_i, l_i = _ws_listed_keys(c, q, S, walk, (groups, row0), qk_scale, rings, bars,
                                      PAIRS, PINGPONG, s_layout, o_layout, dtype)
    else:
        first = ws_first_keys(q, S, 0, qk_scale, rings, bars, s_layout, o_layout, dtype)
        o, m_i, l_i = ws_later_keys(c, q, first, S, n_blocks, 0, 0, qk_scale, rings, bars,
                                    PINGPONG, s_layout, o_layout, dtype)
    if SAVE_Q_ROT:  # the epilogue overwrites the tile that the q_rot store reads
        tma.store_wait(0)
    epilogue(o, m_i, l_i, q_box, o_desc, lse_ptr, b, h, H, row0, S, s_layout, o_layout,
             PAIRS != NO_MASK)
    tma.store_wait(0)


@gluon.jit
def allocate(q_desc, k_desc, v_desc, STAGES: gl.constexpr, CONSUMERS: gl.constexpr,
             Q_BUFFERS: gl.constexpr):
    """``(rings, bars)``: ``Q_BUFFERS`` sets of Q boxes (box ``CONSUMERS i + c`` is consumer
    c's of set i) and the K, V rings in shared memory, and their initialised barriers
    ``(q_ready, k_ready, k_empty, v_ready, v_empty, turns, q_empty)`` (module docstring;
    ``q_ready[i]`` completes when set i has landed, ``q_empty[i]`` once every consumer is done
    with it: the persistent kernel's, ``forward_persistent.py``)."""
    dtype: gl.constexpr = q_desc.dtype
    q_boxes = gl.allocate_shared_memory(dtype, [Q_BUFFERS * CONSUMERS] + q_desc.block_type.shape,
                                        q_desc.layout)
    k_ring = gl.allocate_shared_memory(dtype, [STAGES] + k_desc.block_type.shape, k_desc.layout)
    v_ring = gl.allocate_shared_memory(dtype, [STAGES] + v_desc.block_type.shape, v_desc.layout)
    bar_layout: gl.constexpr = mbarrier.MBarrierLayout()
    q_ready = gl.allocate_shared_memory(gl.int64, [Q_BUFFERS, 1], bar_layout)
    q_empty = gl.allocate_shared_memory(gl.int64, [Q_BUFFERS, 1], bar_layout)
    k_ready = gl.allocate_shared_memory(gl.int64, [STAGES, 1], bar_layout)
    k_empty = gl.allocate_shared_memory(gl.int64, [STAGES, 1], bar_layout)
    v_ready = gl.allocate_shared_memory(gl.int64, [STAGES, 1], bar_layout)
    v_empty = gl.allocate_shared_memory(gl.int64, [STAGES, 1], bar_layout)
    turns = gl.allocate_shared_memory(gl.int64, [CONSUMERS, 1], bar_layout)
    for i in gl.static_range(Q_BUFFERS):
        mbarrier.init(q_ready.index(i), count=1)
        mbarrier.init(q_empty.index(i), count=CONSUMERS)
    for i in gl.static_range(STAGES):
        mbarrier.init(k_ready.index(i), count=1)
        mbarrier.init(v_ready.index(i), count=1)
        mbarrier.init(k_empty.index(i), count=CONSUMERS)
        mbarrier.init(v_empty.index(i), count=CONSUMERS)
    for i in gl.static_range(CONSUMERS):
        mbarrier.init(turns.index(i), count=1)
    return (q_boxes, k_ring, v_ring), (q_ready, k_ready, k_empty, v_ready, v_empty, turns,
                                       q_empty)


@gluon.jit
def attention_fwd_ws_kernel(
    # TMA descriptors over q, k, v, out, q_rot (B, S, H, D) 16-bit: boxes [1, 64, 1, D] (q, out,
    # q_rot), [1, BLOCK_N, 1, D] (k, v); one program per (64 CONSUMERS query rows, head, batch)
    q_desc, k_desc, v_desc, o_desc,
    q_rot_desc,                   # SAVE_Q_ROT: the rotated q's (else out's, never stored to)
    # pointers
    lse_ptr,                      # (B, H, S) float32, contiguous
    cos_ptr, sin_ptr,             # HAS_ROPE: (B, S, D/2) float32 tables (geometry.py), unit
                                  # pair stride; else any pointers, never read
    mask_ptr, block_map_ptr,      # HAS_MASK: int8 group table (B or 1, G, G) and its int32
                                  # block map for this tile (..attention.blocks); else unread
    # sizes: tokens per sequence (keys and queries); HAS_MASK: per group, groups (G GROUP_L = S)
    S, GROUP_L, G,
    # strides (elements): cos/sin tables' batch and token, group table's and block map's batch
    stride_tb, stride_ts, stride_mb, stride_bb,  # (the last two 0: one table for all)
    # scalars
    qk_scale,                     # softmax_scale * log2(e), > 0
    # meta-parameters
    STAGES: gl.constexpr,         # slots of the K and V rings
    CONSUMERS: gl.constexpr,      # consumer warpgroups (2 or 3), 64 query rows each
    KV_GROUP: gl.constexpr,       # query heads per kv head (GQA): K, V of head h // KV_GROUP
    PINGPONG: gl.constexpr,       # consumers take turns issuing their wgmmas (_ws_step)
    # HAS_ROPE: each consumer rotates its Q tile by Geo-RoPE in shared memory (q needs no pass
    # through the Geo-RoPE kernel); k takes that pass, in the launcher: every Q block reads
    # every K tile, so rotating K here would repeat the work once per Q block.
    HAS_ROPE: gl.constexpr,
    INTERLEAVED: gl.constexpr,    # HAS_ROPE: pairs (2p, 2p+1), else rotate-half
    SAVE_Q_ROT: gl.constexpr,     # HAS_ROPE: also store the rotated Q tiles (for a backward)
    HAS_MASK: gl.constexpr,       # a group mask: the key blocks its block map lists
    GROUP_SPAN: gl.constexpr,     # HAS_MASK: masks.column_span(GROUP_L, BLOCK_N)
    CONSUMER_REGS: gl.constexpr,  # registers per thread of each worker consumer (setmaxnreg)
    PRODUCER_REGS: gl.constexpr,  # registers per thread of the producer warp (setmaxnreg)
    num_warps: gl.constexpr,      # 4: the default partition is one consumer warpgroup
):
    gl.static_assert(num_warps == 4, "the default partition is one consumer warpgroup")
    SUB_M: gl.constexpr = q_desc.block_type.shape[1]
    h = gl.program_id(1)
    b = gl.program_id(2)
    start_m = gl.program_id(0) * (CONSUMERS * SUB_M)
    rings, bars = allocate(q_desc, k_desc, v_desc, STAGES, CONSUMERS, 1)
    n_blocks = gl.cdiv(S, k_desc.block_type.shape[1])
    table = (cos_ptr, sin_ptr, stride_tb, stride_ts)
    walk = ((block_map_ptr, 0), 0, 0)  # HAS_MASK: this program's row of the block map
    if HAS_MASK:
        walk = listed_row(block_map_ptr, b, stride_bb, gl.program_id(0), n_blocks)
    groups = (mask_ptr + b.to(gl.int64) * stride_mb, GROUP_L, G)
    common = (rings, bars, (o_desc, q_rot_desc, lse_ptr), table, groups, walk, b, h,
              gl.num_programs(1), start_m, S, n_blocks, qk_scale)
    descs = (q_desc, k_desc, v_desc)
    PAIRS: gl.constexpr = PAIR_MASK + GROUP_SPAN if HAS_MASK else NO_MASK
    if CONSUMERS == 2:
        gl.warp_specialize([
            (_ws_consumer, (0, common, PINGPONG, HAS_ROPE, INTERLEAVED, SAVE_Q_ROT, PAIRS)),
            (_ws_consumer, (1, common, PINGPONG, HAS_ROPE, INTERLEAVED, SAVE_Q_ROT, PAIRS)),
            (_ws_producer, (descs, rings, bars, b, h, h // KV_GROUP, start_m, n_blocks, walk,
                            HAS_MASK))], [4, 1], [CONSUMER_REGS, PRODUCER_REGS])
    else:
        gl.static_assert(CONSUMERS == 3, "2 or 3 consumer warpgroups")
        gl.warp_specialize([
            (_ws_consumer, (0, common, PINGPONG, HAS_ROPE, INTERLEAVED, SAVE_Q_ROT, PAIRS)),
            (_ws_consumer, (1, common, PINGPONG, HAS_ROPE, INTERLEAVED, SAVE_Q_ROT, PAIRS)),
            (_ws_consumer, (2, common, PINGPONG, HAS_ROPE, INTERLEAVED, SAVE_Q_ROT, PAIRS)),
            (_ws_producer, (descs, rings, bars, b, h, h // KV_GROUP, start_m, n_blocks, walk,
                            HAS_MASK))], [4, 4, 1],
            [CONSUMER_REGS, CONSUMER_REGS, PRODUCER_REGS])
