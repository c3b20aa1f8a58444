"""The attention backward kernels: ``delta``, then dK/dV and dQ in kernels of their own (no
atomics).

With ``g = dL/d out`` and ``dlse = dL/d lse`` (when lse is used downstream):

    delta = rowsum(g * out) - dlse
    dv = p^T g,  dp = g v^T,  ds = p * (dp - delta)
    dq = c * R(theta)^T (ds k_r),  dk = c * R(theta)^T (ds^T q_r)

The dK/dV kernel runs one program per K block (of a kv head) looping over Q blocks (of every
query head that reads that kv head: GQA sums there, without atomics), the dQ kernel one per
Q block looping over K blocks. With a group mask both loop over the blocks their row of the
block map lists (``..blocks``, built for their own tile): fully allowed pairs unmasked, partial
ones masked pair by pair, forbidden ones never visited (``p = 0`` there, so a query with no key,
``lse = -inf``, adds nothing). Both read the rotated q and k that the forward saved; the
transposed rotation ``R(-theta)`` of dk and dq happens in their epilogues, on the float32
accumulators, so there is no extra pass over dq/dk. Padding rows and keys load as zeros and
add exactly zero to the gradients, so only loads are masked in the loops.
"""
import triton
import triton.language as tl

from .tile_ops import (columns, grad_epilogue, listed_blocks, load_tile, pair_allowed, rows_at,
                       store_tile)

__all__ = ["attention_delta_kernel", "attention_dkdv_kernel", "attention_dq_kernel"]


@triton.jit
def attention_delta_kernel(
    # pointers
    out_ptr, dout_ptr, dlse_ptr, delta_ptr,
    # sizes
    S,
    # strides
    stride_ob, stride_os, stride_oh,
    stride_gb, stride_gs, stride_gh,
    # meta-parameters
    HEAD_DIM: tl.constexpr,  # D: channel mask
    D_PAD: tl.constexpr,     # tile width (power of two)
    BLOCK_M: tl.constexpr,   # rows per program
    HAS_DLSE: tl.constexpr,  # lse was used downstream: subtract its gradient
):
    # delta = rowsum(dO * O) - dlse: the softmax-gradient term shared by a query's row.
    pid_m = tl.program_id(0)
    h = tl.program_id(1).to(tl.int64)
    b = tl.program_id(2).to(tl.int64)
    H = tl.num_programs(1)
    offs_m = pid_m * BLOCK_M + tl.arange(0, BLOCK_M)
    d = tl.arange(0, D_PAD)
    mask = (offs_m < S)[:, None] & (d < HEAD_DIM)[None, :]
    rows = offs_m.to(tl.int64)[:, None]
    o = tl.load(out_ptr + b * stride_ob + h * stride_oh + rows * stride_os + d[None, :],
                mask=mask, other=0.0)
    g = tl.load(dout_ptr + b * stride_gb + h * stride_gh + rows * stride_gs + d[None, :],
                mask=mask, other=0.0)
    delta = tl.sum(o.to(tl.float32) * g.to(tl.float32), axis=1)
    stats = (b * H + h) * S + offs_m
    if HAS_DLSE:
        delta -= tl.load(dlse_ptr + stats, mask=offs_m < S, other=0.0)
    tl.store(delta_ptr + stats, delta, mask=offs_m < S)


@triton.jit
def _dkdv_block(dk, dv, k, v, q_ptrs, g_ptrs, lse_ptrs, delta_ptrs, offs_m, S, col_ok, qk_scale,
                MASK_M: tl.constexpr, MASK_COLS: tl.constexpr, DOT_PRECISION: tl.constexpr):
    # Transposed tiles (keys on rows): p^T = 2^(t^T - lse2), dv += p^T g,
    # ds^T = p^T (v g^T - delta), dk += ds^T q. Padding queries load as 0 and add exactly 0.
    m_ok = offs_m < S
    q = load_tile(q_ptrs, m_ok, col_ok, MASK_M, MASK_COLS)
    g = load_tile(g_ptrs, m_ok, col_ok, MASK_M, MASK_COLS)
    if MASK_M:
        lse2 = tl.load(lse_ptrs, mask=m_ok, other=0.0) * 1.4426950408889634
        delta = tl.load(delta_ptrs, mask=m_ok, other=0.0)
    else:
        lse2 = tl.load(lse_ptrs) * 1.4426950408889634
        delta = tl.load(delta_ptrs)
    s_t = tl.dot(k, tl.trans(q), input_precision=DOT_PRECISION)
    p_t = tl.exp2(s_t * qk_scale - lse2[None, :])
    dv = tl.dot(p_t.to(g.dtype), g, dv, input_precision=DOT_PRECISION)
    dp_t = tl.dot(v, tl.trans(g), input_precision=DOT_PRECISION)
    ds_t = p_t * (dp_t - delta[None, :])
    dk = tl.dot(ds_t.to(q.dtype), q, dk, input_precision=DOT_PRECISION)
    return dk, dv


@triton.jit
def _dkdv_block_masked(dk, dv, k, v, q_ptrs, g_ptrs, lse_ptrs, delta_ptrs, offs_m, offs_n, n_ok, S,
                       col_ok, qk_scale, table, GROUP_L, G, WIDE_GROUPS: tl.constexpr,
                       MASK_COLS: tl.constexpr, DOT_PRECISION: tl.constexpr):
    # _dkdv_block with p^T = 0 on the pairs the group table forbids (and padding queries).
    m_ok = offs_m < S
    q = load_tile(q_ptrs, m_ok, col_ok, True, MASK_COLS)
    g = load_tile(g_ptrs, m_ok, col_ok, True, MASK_COLS)
    lse2 = tl.load(lse_ptrs, mask=m_ok, other=0.0) * 1.4426950408889634
    delta = tl.load(delta_ptrs, mask=m_ok, other=0.0)
    ok = tl.trans(pair_allowed(table, offs_m, m_ok, offs_n, n_ok, GROUP_L, G, WIDE_GROUPS))
    s_t = tl.dot(k, tl.trans(q), input_precision=DOT_PRECISION)
    p_t = tl.where(ok, tl.exp2(s_t * qk_scale - lse2[None, :]), 0.0)
    dv = tl.dot(p_t.to(g.dtype), g, dv, input_precision=DOT_PRECISION)
    dp_t = tl.dot(v, tl.trans(g), input_precision=DOT_PRECISION)
    ds_t = p_t * (dp_t - delta[None, :])
    dk = tl.dot(ds_t.to(q.dtype), q, dk, input_precision=DOT_PRECISION)
    return dk, dv


@triton.jit
def _dkdv_listed(dk, dv, k, v, q_ptr, dout_ptr, lse_ptr, delta_ptr, table, every, some, b, hq,
                 offs_m, offs_n, n_ok, cols, col_ok, S, H, GROUP_L, G, WIDE_GROUPS: tl.constexpr,
                 stride_qb, stride_qs, stride_qh, stride_gb, stride_gs, stride_gh, qk_scale,
                 BLOCK_M: tl.constexpr, MASK_COLS: tl.constexpr, DOT_PRECISION: tl.constexpr):
    """dK/dV over the Q blocks of query head ``hq`` that this K block's row of the block map
    lists (``every``, ``some``: ``listed_blocks``): fully allowed ones unmasked, then partly
    allowed ones masked pair by pair; the rest are never visited."""
    stats = (b.to(tl.int64) * H + hq) * S
    for i in range(tl.load(every)):
        rows = tl.load(every + 1 + i) * BLOCK_M + offs_m
        q_ptrs = rows_at(q_ptr, b, hq, rows, cols, stride_qb, stride_qs, stride_qh, False)
        g_ptrs = rows_at(dout_ptr, b, hq, rows, cols, stride_gb, stride_gs, stride_gh, False)
        dk, dv = _dkdv_block(dk, dv, k, v, q_ptrs, g_ptrs, lse_ptr + stats + rows,
                             delta_ptr + stats + rows, rows, S, col_ok, qk_scale, False,
                             MASK_COLS, DOT_PRECISION)
    for i in range(tl.load(some)):
        rows = tl.load(some + 1 + i) * BLOCK_M + offs_m
        q_ptrs = rows_at(q_ptr, b, hq, rows, cols, stride_qb, stride_qs, stride_qh, False)
        g_ptrs = rows_at(dout_ptr, b, hq, rows, cols, stride_gb, stride_gs, stride_gh, False)
        dk, dv = _dkdv_block_masked(dk, dv, k, v, q_ptrs, g_ptrs, lse_ptr + stats + rows,
                                    delta_ptr + stats + rows, rows, offs_n, n_ok, S, col_ok,
                                    qk_scale, table, GROUP_L, G, WIDE_GROUPS, MASK_COLS,
                                    DOT_PRECISION)
    return dk, dv


@triton.jit
def _dkdv_grouped(dk, dv, k, v, q_ptr, dout_ptr, lse_ptr, delta_ptr, table, blocks, row, b, h,
                  offs_m, offs_n, n_ok, cols, col_ok, S, H, GROUP_L, G, WIDE_GROUPS: tl.constexpr,
                  stride_qb, stride_qs, stride_qh, stride_gb, stride_gs, stride_gh, qk_scale,
                  BLOCK_M: tl.constexpr, HAS_MASK: tl.constexpr, KV_GROUP: tl.constexpr,
                  MASK_COLS: tl.constexpr, DOT_PRECISION: tl.constexpr):
    """dK/dV of kv head ``h`` over its ``KV_GROUP`` query heads: the Q blocks that row ``row``
    (this K block) of the batch's block map ``blocks`` lists with a mask, all without."""
    every, some = listed_blocks(blocks, row, S, BLOCK_M)
    for j in range(KV_GROUP):
        hq = h * KV_GROUP + j
        if HAS_MASK:
            dk, dv = _dkdv_listed(dk, dv, k, v, q_ptr, dout_ptr, lse_ptr, delta_ptr, table, every,
                                  some, b, hq, offs_m, offs_n, n_ok, cols, col_ok, S, H, GROUP_L,
                                  G, WIDE_GROUPS, stride_qb, stride_qs, stride_qh, stride_gb,
                                  stride_gs, stride_gh, qk_scale, BLOCK_M, MASK_COLS,
                                  DOT_PRECISION)
        else:
            stats = (b.to(tl.int64) * H + hq) * S
            for start_m in range(0, S, BLOCK_M):
                rows = start_m + offs_m
                q_ptrs = rows_at(q_ptr, b, hq, rows, cols, stride_qb, stride_qs, stride_qh,
                                 False)
                g_ptrs = rows_at(dout_ptr, b, hq, rows, cols, stride_gb, stride_gs, stride_gh,
                                 False)
                dk, dv = _dkdv_block(dk, dv, k, v, q_ptrs, g_ptrs, lse_ptr + stats + rows,
                                     delta_ptr + stats + rows, rows, S, col_ok, qk_scale, True,
                                     MASK_COLS, DOT_PRECISION)
    return dk, dv


@triton.jit
def attention_dkdv_kernel(
    # pointers (q and k rotated)
    q_ptr, k_ptr, v_ptr, dout_ptr, lse_ptr, delta_ptr, dk_ptr, dv_ptr,
    rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr,
    mask_ptr, block_map_ptr,           # HAS_MASK: int8 group table (B or 1, G, G), block map
    # sizes (L: tokens per view; GROUP_L: tokens per mask group, G: groups)
    S, L, GROUP_L, G,
    # strides
    stride_qb, stride_qs, stride_qh,
    stride_kb, stride_ks, stride_kh,
    stride_vb, stride_vs, stride_vh,
    stride_gb, stride_gs, stride_gh,
    stride_db, stride_ds, stride_dh,   # dk and dv (allocated alike)
    stride_rb, stride_rs, stride_rc,
    stride_pb, stride_pv, stride_pc,
    stride_rf, stride_pf, stride_mb, stride_bb,  # mb, bb: table, block map batch (0: shared)
    # scalars
    qk_scale,       # softmax_scale * log2(e) (signed)
    softmax_scale,  # c, applied to dk in the epilogue
    # meta-parameters
    HEAD_DIM: tl.constexpr, D_PAD: tl.constexpr,  # D and the tile width
    BLOCK_M: tl.constexpr,        # queries per inner-loop step
    BLOCK_N: tl.constexpr,        # keys per program (rows of dk/dv accumulated here)
    HAS_ROPE: tl.constexpr,       # rotate dk back by -theta in the epilogue
    INTERLEAVED: tl.constexpr,    # Geo-RoPE pair layout
    DOT_PRECISION: tl.constexpr,  # "ieee" for float32 tokens, else "tf32"
    HAS_MASK: tl.constexpr,       # a group mask: the Q blocks its block map lists
    KV_GROUP: tl.constexpr,       # query heads per kv head (GQA; 1: multi-head)
    WIDE_GROUPS: tl.constexpr,    # HAS_MASK: GROUP_L >= BLOCK_N, a K tile spans <= 2 groups
):
    pid_n = tl.program_id(0)
    h = tl.program_id(1).to(tl.int64)  # the kv head
    b = tl.program_id(2)
    H = tl.num_programs(1) * KV_GROUP  # query heads
    MASK_COLS: tl.constexpr = HEAD_DIM != D_PAD
    cols, col_ok = columns(HEAD_DIM, D_PAD, INTERLEAVED)
    offs_n = pid_n * BLOCK_N + tl.arange(0, BLOCK_N)
    n_ok = offs_n < S
    k = load_tile(rows_at(k_ptr, b, h, offs_n, cols, stride_kb, stride_ks, stride_kh, False),
                  n_ok, col_ok, True, MASK_COLS)
    v = load_tile(rows_at(v_ptr, b, h, offs_n, cols, stride_vb, stride_vs, stride_vh, False),
                  n_ok, col_ok, True, MASK_COLS)
    dk = tl.zeros([BLOCK_N, D_PAD], dtype=tl.float32)
    dv = tl.zeros([BLOCK_N, D_PAD], dtype=tl.float32)
    offs_m = tl.arange(0, BLOCK_M)
    if HAS_MASK or KV_GROUP > 1:
        dk, dv = _dkdv_grouped(dk, dv, k, v, q_ptr, dout_ptr, lse_ptr, delta_ptr,
                               mask_ptr + b.to(tl.int64) * stride_mb,
                               block_map_ptr + b.to(tl.int64) * stride_bb, pid_n, b, h, offs_m,
                               offs_n, n_ok, cols, col_ok, S, H, GROUP_L, G, WIDE_GROUPS,
                               stride_qb, stride_qs, stride_qh, stride_gb, stride_gs, stride_gh,
                               qk_scale, BLOCK_M, HAS_MASK, KV_GROUP, MASK_COLS, DOT_PRECISION)
    else:
        q_ptrs = rows_at(q_ptr, b, h, offs_m, cols, stride_qb, stride_qs, stride_qh, False)
        g_ptrs = rows_at(dout_ptr, b, h, offs_m, cols, stride_gb, stride_gs, stride_gh, False)
        stats = (b.to(tl.int64) * H + h) * S
        m_full = S - S % BLOCK_M
        for start_m in range(0, m_full, BLOCK_M):
            dk, dv = _dkdv_block(dk, dv, k, v, q_ptrs, g_ptrs,
                                 lse_ptr + stats + start_m + offs_m,
                                 delta_ptr + stats + start_m + offs_m, start_m + offs_m, S,
                                 col_ok, qk_scale, False, MASK_COLS, DOT_PRECISION)
            q_ptrs += BLOCK_M * stride_qs
            g_ptrs += BLOCK_M * stride_gs
        if m_full < S:
            dk, dv = _dkdv_block(dk, dv, k, v, q_ptrs, g_ptrs,
                                 lse_ptr + stats + m_full + offs_m,
                                 delta_ptr + stats + m_full + offs_m, m_full + offs_m, S,
                                 col_ok, qk_scale, True, MASK_COLS, DOT_PRECISION)

    # dv first, so its registers are free for the rotation of dk.
    store_tile(rows_at(dv_ptr, b, h, offs_n, cols, stride_db, stride_ds, stride_dh, False),
               dv.to(dv_ptr.dtype.element_ty), n_ok, col_ok, MASK_COLS)
    # dk = c R(theta)^T (ds^T q_r).
    dk = grad_epilogue(dk, softmax_scale, rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, b,
                       offs_n, n_ok, S, L, stride_rb, stride_rs, stride_rc, stride_pb,
                       stride_pv, stride_pc, stride_rf, stride_pf, BLOCK_N, HEAD_DIM, D_PAD,
                       HAS_ROPE, INTERLEAVED)
    store_tile(rows_at(dk_ptr, b, h, offs_n, cols, stride_db, stride_ds, stride_dh, False),
               dk.to(dk_ptr.dtype.element_ty), n_ok, col_ok, MASK_COLS)


@triton.jit
def _dq_block(dq, q, g, lse2, delta, k_ptrs, v_ptrs, offs_n, S, col_ok, qk_scale,
              MASK_N: tl.constexpr, MASK_COLS: tl.constexpr, DOT_PRECISION: tl.constexpr):
    # p = 2^(t - lse2), ds = p (g v^T - delta), dq += ds k. Padding keys load as k = v = 0, so
    # their (nonzero) p meets a zero row of k and adds exactly 0.
    n_ok = offs_n < S
    k = load_tile(k_ptrs, n_ok, col_ok, MASK_N, MASK_COLS)
    v = load_tile(v_ptrs, n_ok, col_ok, MASK_N, MASK_COLS)
    s = tl.dot(q, tl.trans(k), input_precision=DOT_PRECISION)
    p = tl.exp2(s * qk_scale - lse2[:, None])
    dp = tl.dot(g, tl.trans(v), input_precision=DOT_PRECISION)
    ds = p * (dp - delta[:, None])
    dq = tl.dot(ds.to(k.dtype), k, dq, input_precision=DOT_PRECISION)
    return dq


@triton.jit
def _dq_block_masked(dq, q, g, lse2, delta, k_ptrs, v_ptrs, offs_m, m_ok, offs_n, S, col_ok,
                     qk_scale, table, GROUP_L, G, WIDE_GROUPS: tl.constexpr,
                     MASK_COLS: tl.constexpr, DOT_PRECISION: tl.constexpr):
    # _dq_block with p = 0 on the pairs the group table forbids (and padding keys); a query
    # with no key (lse = -inf) has none allowed, so its inf never leaves the where.
    n_ok = offs_n < S
    k = load_tile(k_ptrs, n_ok, col_ok, True, MASK_COLS)
    v = load_tile(v_ptrs, n_ok, col_ok, True, MASK_COLS)
    ok = pair_allowed(table, offs_m, m_ok, offs_n, n_ok, GROUP_L, G, WIDE_GROUPS)
    s = tl.dot(q, tl.trans(k), input_precision=DOT_PRECISION)
    p = tl.where(ok, tl.exp2(s * qk_scale - lse2[:, None]), 0.0)
    dp = tl.dot(g, tl.trans(v), input_precision=DOT_PRECISION)
    ds = p * (dp - delta[:, None])
    dq = tl.dot(ds.to(k.dtype), k, dq, input_precision=DOT_PRECISION)
    return dq


@triton.jit
def _dq_listed(dq, q, g, lse2, delta, k_ptr, v_ptr, table, blocks, row, b, h_kv, offs_m, m_ok,
               offs_n, cols, col_ok, S, GROUP_L, G, WIDE_GROUPS: tl.constexpr, stride_kb,
               stride_ks, stride_kh, stride_vb, stride_vs, stride_vh, qk_scale,
               BLOCK_N: tl.constexpr, MASK_COLS: tl.constexpr, DOT_PRECISION: tl.constexpr):
    """dQ over the K blocks that row ``row`` (this Q block) of the batch's block map ``blocks``
    lists (see ``..blocks``): fully allowed ones unmasked, then partly allowed ones masked pair
    by pair; the rest are never visited."""
    every, some = listed_blocks(blocks, row, S, BLOCK_N)
    for i in range(tl.load(every)):
        keys = tl.load(every + 1 + i) * BLOCK_N + offs_n
        k_ptrs = rows_at(k_ptr, b, h_kv, keys, cols, stride_kb, stride_ks, stride_kh, False)
        v_ptrs = rows_at(v_ptr, b, h_kv, keys, cols, stride_vb, stride_vs, stride_vh, False)
        dq = _dq_block(dq, q, g, lse2, delta, k_ptrs, v_ptrs, keys, S, col_ok, qk_scale, False,
                       MASK_COLS, DOT_PRECISION)
    for i in range(tl.load(some)):
        keys = tl.load(some + 1 + i) * BLOCK_N + offs_n
        k_ptrs = rows_at(k_ptr, b, h_kv, keys, cols, stride_kb, stride_ks, stride_kh, False)
        v_ptrs = rows_at(v_ptr, b, h_kv, keys, cols, stride_vb, stride_vs, stride_vh, False)
        dq = _dq_block_masked(dq, q, g, lse2, delta, k_ptrs, v_ptrs, offs_m, m_ok, keys, S, col_ok,
                              qk_scale, table, GROUP_L, G, WIDE_GROUPS, MASK_COLS, DOT_PRECISION)
    return dq


@triton.jit
def attention_dq_kernel(
    # pointers (q and k rotated)
    q_ptr, k_ptr, v_ptr, dout_ptr, lse_ptr, delta_ptr, dq_ptr,
    rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr,
    mask_ptr, block_map_ptr,           # HAS_MASK: int8 group table (B or 1, G, G), block map
    # sizes (L: tokens per view; GROUP_L: tokens per mask group, G: groups)
    S, L, GROUP_L, G,
    # strides
    stride_qb, stride_qs, stride_qh,
    stride_kb, stride_ks, stride_kh,
    stride_vb, stride_vs, stride_vh,
    stride_gb, stride_gs, stride_gh,
    stride_db, stride_ds, stride_dh,   # dq
    stride_rb, stride_rs, stride_rc,
    stride_pb, stride_pv, stride_pc,
    stride_rf, stride_pf, stride_mb, stride_bb,  # mb, bb: table, block map batch (0: shared)
    # scalars
    qk_scale,       # softmax_scale * log2(e) (signed)
    softmax_scale,  # c, applied to dq in the epilogue
    # meta-parameters
    HEAD_DIM: tl.constexpr,       # D
    D_PAD: tl.constexpr,          # tile width
    BLOCK_M: tl.constexpr,        # queries per program (rows of dq accumulated here)
    BLOCK_N: tl.constexpr,        # keys per inner-loop step
    HAS_ROPE: tl.constexpr,       # rotate dq back by -theta in the epilogue
    INTERLEAVED: tl.constexpr,    # Geo-RoPE pair layout
    DOT_PRECISION: tl.constexpr,  # "ieee" for float32 tokens, else "tf32"
    HAS_MASK: tl.constexpr,       # a group mask: the K blocks its block map lists
    KV_GROUP: tl.constexpr,       # query heads per kv head (GQA; 1: multi-head)
    WIDE_GROUPS: tl.constexpr,    # HAS_MASK: GROUP_L >= BLOCK_N, a K tile spans <= 2 groups
):
    pid_m = tl.program_id(0)
    h = tl.program_id(1).to(tl.int64)
    b = tl.program_id(2)
    H = tl.num_programs(1)
    MASK_COLS: tl.constexpr = HEAD_DIM != D_PAD
    cols, col_ok = columns(HEAD_DIM, D_PAD, INTERLEAVED)
    offs_m = pid_m * BLOCK_M + tl.arange(0, BLOCK_M)
    m_ok = offs_m < S
    q = load_tile(rows_at(q_ptr, b, h, offs_m, cols, stride_qb, stride_qs, stride_qh, False),
                  m_ok, col_ok, True, MASK_COLS)
    g = load_tile(rows_at(dout_ptr, b, h, offs_m, cols, stride_gb, stride_gs, stride_gh,
                          False), m_ok, col_ok, True, MASK_COLS)
    stats = (b.to(tl.int64) * H + h) * S + offs_m
    lse2 = tl.load(lse_ptr + stats, mask=m_ok, other=0.0) * 1.4426950408889634
    delta = tl.load(delta_ptr + stats, mask=m_ok, other=0.0)
    dq = tl.zeros([BLOCK_M, D_PAD], dtype=tl.float32)

    offs_n = tl.arange(0, BLOCK_N)
    h_kv = h // KV_GROUP
    if HAS_MASK:
        dq = _dq_listed(dq, q, g, lse2, delta, k_ptr, v_ptr, mask_ptr + b.to(tl.int64) * stride_mb,
                        block_map_ptr + b.to(tl.int64) * stride_bb, pid_m, b, h_kv, offs_m, m_ok,
                        offs_n, cols, col_ok, S, GROUP_L, G, WIDE_GROUPS, stride_kb, stride_ks,
                        stride_kh, stride_vb, stride_vs, stride_vh, qk_scale, BLOCK_N, MASK_COLS,
                        DOT_PRECISION)
    else:
        k_ptrs = rows_at(k_ptr, b, h_kv, offs_n, cols, stride_kb, stride_ks, stride_kh, False)
        v_ptrs = rows_at(v_ptr, b, h_kv, offs_n, cols, stride_vb, stride_vs, stride_vh, False)
        n_full = S - S % BLOCK_N
        for start_n in range(0, n_full, BLOCK_N):
            dq = _dq_block(dq, q, g, lse2, delta, k_ptrs, v_ptrs, start_n + offs_n, S, col_ok,
                           qk_scale, False, MASK_COLS, DOT_PRECISION)
            k_ptrs += BLOCK_N * stride_ks
            v_ptrs += BLOCK_N * stride_vs
        if n_full < S:
            dq = _dq_block(dq, q, g, lse2, delta, k_ptrs, v_ptrs, n_full + offs_n, S, col_ok,
                           qk_scale, True, MASK_COLS, DOT_PRECISION)

    # dq = c R(theta)^T (ds k_r).
    dq = grad_epilogue(dq, softmax_scale, rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, b,
                       offs_m, m_ok, S, L, stride_rb, stride_rs, stride_rc, stride_pb,
                       stride_pv, stride_pc, stride_rf, stride_pf, BLOCK_M, HEAD_DIM, D_PAD,
                       HAS_ROPE, INTERLEAVED)
    store_tile(rows_at(dq_ptr, b, h, offs_m, cols, stride_db, stride_ds, stride_dh, False),
               dq.to(dq_ptr.dtype.element_ty), m_ok, col_ok, MASK_COLS)

