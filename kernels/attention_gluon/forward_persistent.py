"""Persistent Gluon attention forward for sm_90 (full attention): the kernel of ``forward.py``
with one program per multiprocessor walking the tiles, so a program's next tile loads while its
current one finishes.

A tile is 64 ``CONSUMERS`` query rows of one head and batch; program ``pid`` of ``P`` takes
tiles ``pid, pid + P, ...`` numbered as the non-persistent grid orders its programs (query
tiles fastest, then heads, then batches), so the programs running at once still share their
heads' K and V in L2. Per program and tile ``i`` (the math, the ring and the ping-pong as in
``forward.py``):

- The ring uses and the ping-pong turns count on across tiles: tile i's key block j is ring
  use ``i n_blocks + j`` and its step j's turn ``i (n_blocks - 1) + j - 1``, so the producer
  streams K and V without a break and every barrier's phase follows from the count.
- The Q boxes are double-buffered: set ``i % 2``, with a "ready" barrier (the producer's
  ``expect``) and an "empty" one (count ``CONSUMERS``). The producer loads tile i + 1's Q boxes
  once it has issued tile i's K and V and the set is empty.
- A consumer's epilogue issues the output store through its Q box without waiting for it; it
  waits after the first product of the next tile (``tma.store_wait``), then frees that box's
  set, so the store's latency overlaps the next tile's start instead of preceding it.

With ``HAS_ROPE`` each consumer rotates its Q tile as in ``forward.py`` (q is not stored
rotated; group masks take the non-persistent kernel).
"""
from triton.experimental import gluon
from triton.experimental.gluon import language as gl
from triton.experimental.gluon.language.nvidia.hopper import mbarrier, tma

from .forward import allocate, load_kv, load_q, ws_first_keys, ws_later_keys
from .rotation import q_landed
from .softmax import epilogue
from .tile_ops import box_tile, mma_layout

__all__ = ["attention_fwd_persistent_kernel"]


@gluon.jit
def _tile(sched, i):
    """``(b, h, start_m)`` of the program's tile ``i`` (``sched``: ``(pid, programs, n_m, H,
    BLOCK_M)``, ``n_m`` query tiles of ``BLOCK_M`` rows per head)."""
    pid, programs, n_m, H, BLOCK_M = sched
    t = pid + i * programs
    return t // (n_m * H), (t // n_m) % H, (t % n_m) * BLOCK_M


@gluon.jit
def _producer(descs, rings, bars, sched, n_local, n_blocks, KV_GROUP: gl.constexpr):
    """The producer warp: per tile, its Q boxes into set ``i % 2`` once the set is empty (the
    flipped phase: the first use of each set does not wait), then K and V of every key block
    through the rings (``load_kv``, ring uses counting on)."""
    q_boxes, k_ring = rings[0], rings[1]
    q_ready, q_empty = bars[0], bars[6]
    CONSUMERS: gl.constexpr = q_boxes.shape[0] // 2
    BLOCK_N: gl.constexpr = k_ring.shape[2]
    for i in range(n_local):
        b, h, start_m = _tile(sched, i)
        buf = i % 2
        mbarrier.wait(q_empty.index(buf), ((i // 2) & 1) ^ 1)
        load_q(descs[0], q_boxes, buf * CONSUMERS, q_ready.index(buf), b, h, start_m, CONSUMERS)
        for j in range(n_blocks):
            load_kv(i * n_blocks + j, j * BLOCK_N, descs, rings, bars, b, h // KV_GROUP)


@gluon.jit
def _consumer(c: gl.constexpr, common, PINGPONG: gl.constexpr, HAS_ROPE: gl.constexpr,
              INTERLEAVED: gl.constexpr):
    """Consumer warpgroup ``c``: rows ``start_m + 64 c`` of each of the program's tiles (module
    docstring), the last output store waited for before the program ends."""
    rings, bars, o_desc, lse_ptr, table, sched, n_local, S, n_blocks, qk_scale = common
    q_boxes, k_ring = rings[0], rings[1]
    q_ready, q_empty = bars[0], bars[6]
    CONSUMERS: gl.constexpr = q_boxes.shape[0] // 2
    SUB_M: gl.constexpr = q_boxes.shape[2]
    # the S tile's accumulator (keys of a K box) and O's (a Q box's channels)
    s_layout: gl.constexpr = mma_layout(gl.num_warps(), k_ring.shape[2])
    o_layout: gl.constexpr = mma_layout(gl.num_warps(), q_boxes.shape[4])
    H = sched[3]
    for i in range(n_local):
        b, h, start_m = _tile(sched, i)
        buf = i % 2
        row0 = start_m + c * SUB_M
        q_box = q_boxes.index(buf * CONSUMERS + c)
        q = box_tile(q_box)
        q_landed(q, q_ready, buf, i // 2, table, b, row0, S, HAS_ROPE, INTERLEAVED)
        base = i * n_blocks
        first = ws_first_keys(q, S, base, qk_scale, rings, bars, s_layout, o_layout,
                              o_desc.dtype)
        if i > 0:  # the previous tile's output store (one thread's) has read its box
            tma.store_wait(0)
            gl.thread_barrier()
            mbarrier.arrive(q_empty.index(1 - buf), count=1)
        o, m_i, l_i = ws_later_keys(c, q, first, S, n_blocks, base, i * (n_blocks - 1),
                                    qk_scale, rings, bars, PINGPONG, s_layout, o_layout,
                                    o_desc.dtype)
        epilogue(o, m_i, l_i, q_box, o_desc, lse_ptr, b, h, H, row0, S, s_layout, o_layout,
                 False)
    tma.store_wait(0)


@gluon.jit
def attention_fwd_persistent_kernel(
    # TMA descriptors over q, k, v, out (B, S, H, D) 16-bit: boxes [1, 64, 1, D] (q, out),
    # [1, BLOCK_N, 1, D] (k, v); a 1-D grid of at most one program per multiprocessor
    q_desc, k_desc, v_desc, o_desc,
    # pointers
    lse_ptr,                      # (B, H, S) float32, contiguous
    cos_ptr, sin_ptr,             # HAS_ROPE: (B, S, D/2) float32 tables (geometry.py), unit
                                  # pair stride; else any pointers, never read
    # sizes: tokens per sequence (keys and queries), query heads, batches
    S, H, B,
    # strides (elements): cos/sin tables' batch and token
    stride_tb, stride_ts,
    # scalars
    qk_scale,                     # softmax_scale * log2(e), > 0
    # meta-parameters (as attention_fwd_ws_kernel's)
    STAGES: gl.constexpr,         # slots of the K and V rings
    CONSUMERS: gl.constexpr,      # consumer warpgroups (2 or 3), 64 query rows each
    KV_GROUP: gl.constexpr,       # query heads per kv head (GQA): K, V of head h // KV_GROUP
    PINGPONG: gl.constexpr,       # consumers take turns issuing their wgmmas
    HAS_ROPE: gl.constexpr,       # each consumer rotates its Q tiles by Geo-RoPE (k arrives
                                  # rotated)
    INTERLEAVED: gl.constexpr,    # HAS_ROPE: pairs (2p, 2p+1), else rotate-half
    CONSUMER_REGS: gl.constexpr,  # registers per thread of each worker consumer (setmaxnreg)
    PRODUCER_REGS: gl.constexpr,  # registers per thread of the producer warp (setmaxnreg)
    num_warps: gl.constexpr,      # 4: the default partition is one consumer warpgroup
):
    gl.static_assert(num_warps == 4, "the default partition is one consumer warpgroup")
    SUB_M: gl.constexpr = q_desc.block_type.shape[1]
    rings, bars = allocate(q_desc, k_desc, v_desc, STAGES, CONSUMERS, 2)
    n_blocks = gl.cdiv(S, k_desc.block_type.shape[1])
    n_m = gl.cdiv(S, CONSUMERS * SUB_M)
    pid = gl.program_id(0)
    programs = gl.num_programs(0)
    n_local = gl.cdiv(n_m * H * B - pid, programs)
    sched = (pid, programs, n_m, H, CONSUMERS * SUB_M)
    common = (rings, bars, o_desc, lse_ptr, (cos_ptr, sin_ptr, stride_tb, stride_ts), sched,
              n_local, S, n_blocks, qk_scale)
    descs = (q_desc, k_desc, v_desc)
    if CONSUMERS == 2:
        gl.warp_specialize([
            (_consumer, (0, common, PINGPONG, HAS_ROPE, INTERLEAVED)),
            (_consumer, (1, common, PINGPONG, HAS_ROPE, INTERLEAVED)),
            (_producer, (descs, rings, bars, sched, n_local, n_blocks, KV_GROUP))],
            [4, 1], [CONSUMER_REGS, PRODUCER_REGS])
    else:
        gl.static_assert(CONSUMERS == 3, "2 or 3 consumer warpgroups")
        gl.warp_specialize([
            (_consumer, (0, common, PINGPONG, HAS_ROPE, INTERLEAVED)),
            (_consumer, (1, common, PINGPONG, HAS_ROPE, INTERLEAVED)),
            (_consumer, (2, common, PINGPONG, HAS_ROPE, INTERLEAVED)),
            (_producer, (descs, rings, bars, sched, n_local, n_blocks, KV_GROUP))],
            [4, 4, 1], [CONSUMER_REGS, CONSUMER_REGS, PRODUCER_REGS])
