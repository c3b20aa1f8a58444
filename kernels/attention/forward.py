"""The attention forward kernel: online softmax over all keys of the group, Geo-RoPE of the
Q tile in its prologue.

Math per batch-frame ``b`` and head ``h`` (kv head ``h // KV_GROUP``: GQA), over all
``S = V * L`` tokens:

    q_r = R(theta) q,  k_r = R(theta) k          (Geo-RoPE, ``..geo_rope``)
    s   = c * q_r k_r^T  (-inf where masked)     (c = softmax_scale)
    lse = logsumexp(s, -1),  p = exp(s - lse),  out = p v

With ``HAS_MASK`` a ``(G, G)`` int8 table says which group of ``GROUP_L`` tokens attends to
which, and its block map (``..blocks``) lists the K blocks of each Q block: fully allowed ones
run unmasked, partly allowed ones mask pair by pair, the rest are never visited; a query with
no allowed key gets ``out = 0`` and ``lse = -inf``.

One program per (Q block, head, batch). The Q tile is loaded once, rotated in registers and
kept; k arrives rotated (by the Geo-RoPE kernel, in the launcher), so the inner loop is plain
online-softmax attention in base 2 (``log2(e)`` folded into the scale) with float32
accumulators. The loop runs over full K blocks without masks; the last partial block (any S)
is a separate masked step. With ``SAVE_Q_ROT`` the rotated Q tile is also stored, so the
backward never rotates anything but its own results.

Token I/O has two paths of one kernel (``USE_TMA``): 4-D ``(B, S, H, D)`` tensor descriptors
(each tile one TMA box ``[1, rows, 1, D]``, rows past S zero-filled on load and dropped on
store by the hardware per batch, so a tail block never touches another batch's tokens, and no
``[rows, D]`` pointer tensors hold registers), or pointer tiles (any D, float32, any
alignment). Warp specialization (``tl.range(warp_specialize=True)``) is not used: on sm_90,
Triton 3.6 applies it only to 4-warp loops, and for this kernel its pass either aborts the
compiler (4-D descriptor loads reshaped in the partitioned region; a descriptor store after
the loop) or leaves the loop as it was.
"""
import triton
import triton.language as tl

from .tile_ops import (columns, listed_blocks, load_rows, pair_allowed, rotate_tile, rows_at,
                       store_rows, tile_cos_sin)

__all__ = ["attention_fwd_kernel"]


@triton.jit
def _fwd_block(acc, l_i, m_i, q, k_at, v_at, b, h, start_n, offs_n, S, col_ok, qk_scale,
               BLOCK_N: tl.constexpr, D_PAD: tl.constexpr, MASK_N: tl.constexpr,
               MASK_COLS: tl.constexpr, DOT_PRECISION: tl.constexpr, USE_TMA: tl.constexpr):
    # Online softmax in base 2, with t = qk_scale * s = log2(e) * c * q k^T:
    #   m' = max(m, rowmax t), p = 2^(t - m'), l' = 2^(m - m') l + rowsum p,
    #   acc' = 2^(m - m') acc + p v.   (qk_scale >= 0: the sign of c is folded into q.)
    n_ok = start_n + offs_n < S
    k = load_rows(k_at, b, h, start_n, n_ok, col_ok, BLOCK_N, D_PAD, MASK_N, MASK_COLS, USE_TMA)
    s = tl.dot(q, tl.trans(k), input_precision=DOT_PRECISION)
    if MASK_N:
        s = tl.where(n_ok[None, :], s, float("-inf"))
    m_new = tl.maximum(m_i, tl.max(s, 1) * qk_scale)
    p = tl.exp2(s * qk_scale - m_new[:, None])
    if MASK_N:
        p = tl.where(n_ok[None, :], p, 0.0)  # also right when qk_scale == 0 (-inf * 0 = nan)
    alpha = tl.exp2(m_i - m_new)
    l_i = l_i * alpha + tl.sum(p, 1)
    v = load_rows(v_at, b, h, start_n, n_ok, col_ok, BLOCK_N, D_PAD, MASK_N, MASK_COLS, USE_TMA)
    acc = acc * alpha[:, None]
    acc = tl.dot(p.to(v.dtype), v, acc, input_precision=DOT_PRECISION)
    return acc, l_i, m_new


@triton.jit
def _fwd_block_masked(acc, l_i, m_i, q, k_at, v_at, b, h, start_n, offs_m, m_ok, offs_n, S, col_ok,
                      qk_scale, table, GROUP_L, G, WIDE_GROUPS: tl.constexpr, BLOCK_N: tl.constexpr,
                      D_PAD: tl.constexpr, MASK_COLS: tl.constexpr, DOT_PRECISION: tl.constexpr,
                      USE_TMA: tl.constexpr):
    # As _fwd_block on t = qk_scale * s set to -inf where the group table forbids a pair
    # (after the scale, so qk_scale = 0 stays exact); a row with no allowed key yet keeps
    # m = -inf, and its update uses 0 in place of m so that nothing turns into -inf - -inf.
    n_ok = start_n + offs_n < S
    k = load_rows(k_at, b, h, start_n, n_ok, col_ok, BLOCK_N, D_PAD, True, MASK_COLS, USE_TMA)
    t = tl.dot(q, tl.trans(k), input_precision=DOT_PRECISION) * qk_scale
    ok = pair_allowed(table, offs_m, m_ok, start_n + offs_n, n_ok, GROUP_L, G, WIDE_GROUPS)
    t = tl.where(ok, t, float("-inf"))
    m_new = tl.maximum(m_i, tl.max(t, 1))
    m_use = tl.where(m_new == float("-inf"), 0.0, m_new)
    p = tl.where(ok, tl.exp2(t - m_use[:, None]), 0.0)
    alpha = tl.exp2(m_i - m_use)
    l_i = l_i * alpha + tl.sum(p, 1)
    v = load_rows(v_at, b, h, start_n, n_ok, col_ok, BLOCK_N, D_PAD, True, MASK_COLS, USE_TMA)
    acc = acc * alpha[:, None]
    acc = tl.dot(p.to(v.dtype), v, acc, input_precision=DOT_PRECISION)
    return acc, l_i, m_new


@triton.jit
def _row_stats(m_i, l_i, HAS_MASK: tl.constexpr):
    """``(lse, l)``: lse = ln(sum exp(c s)) = ln2 * (m + log2 l), and the divisor of out =
    acc / l; a row with no allowed key (l = 0, masks only) gets lse = -inf and out = 0."""
    if HAS_MASK:
        empty = l_i == 0.0
        l_i = tl.where(empty, 1.0, l_i)
        lse = tl.where(empty, float("-inf"), (m_i + tl.log2(l_i)) * 0.6931471805599453)
    else:
        lse = (m_i + tl.log2(l_i)) * 0.6931471805599453
    return lse, l_i


@triton.jit
def _listed_keys(acc, l_i, m_i, q, k_src, v_src, table, blocks, row, b, h_kv, offs_m, m_ok, offs_n,
                 cols, col_ok, S, GROUP_L, G, WIDE_GROUPS: tl.constexpr, stride_kb, stride_ks,
                 stride_kh, stride_vb, stride_vs, stride_vh, qk_scale, BLOCK_N: tl.constexpr,
                 D_PAD: tl.constexpr, MASK_COLS: tl.constexpr, DOT_PRECISION: tl.constexpr,
                 USE_TMA: tl.constexpr):
    """The online softmax over the K blocks that this Q block's row of the block map lists
    (``blocks``: the batch's map, see ``..blocks``; ``row``: the Q block): those with every
    pair allowed as the unmasked loop's blocks, then those with some masked pair by pair; the
    rest are never visited."""
    every, some = listed_blocks(blocks, row, S, BLOCK_N)
    for i in range(tl.load(every)):
        start_n = tl.load(every + 1 + i) * BLOCK_N
        k_at = rows_at(k_src, b, h_kv, start_n + offs_n, cols, stride_kb, stride_ks, stride_kh,
                       USE_TMA)
        v_at = rows_at(v_src, b, h_kv, start_n + offs_n, cols, stride_vb, stride_vs, stride_vh,
                       USE_TMA)
        acc, l_i, m_i = _fwd_block(acc, l_i, m_i, q, k_at, v_at, b, h_kv, start_n, offs_n, S,
                                   col_ok, qk_scale, BLOCK_N, D_PAD, False, MASK_COLS,
                                   DOT_PRECISION, USE_TMA)
    for i in range(tl.load(some)):
        start_n = tl.load(some + 1 + i) * BLOCK_N
        k_at = rows_at(k_src, b, h_kv, start_n + offs_n, cols, stride_kb, stride_ks, stride_kh,
                       USE_TMA)
        v_at = rows_at(v_src, b, h_kv, start_n + offs_n, cols, stride_vb, stride_vs, stride_vh,
                       USE_TMA)
        acc, l_i, m_i = _fwd_block_masked(acc, l_i, m_i, q, k_at, v_at, b, h_kv, start_n, offs_m,
                                          m_ok, offs_n, S, col_ok, qk_scale, table, GROUP_L, G,
                                          WIDE_GROUPS, BLOCK_N, D_PAD, MASK_COLS, DOT_PRECISION,
                                          USE_TMA)
    return acc, l_i, m_i


@triton.jit
def _q_tile(q_src, q_rot_dst, rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, b, h, start_m,
            offs_m, m_ok, cols, col_ok, S, L, stride_qb, stride_qs, stride_qh, stride_ob,
            stride_os, stride_oh, stride_rb, stride_rs, stride_rc, stride_pb, stride_pv,
            stride_pc, stride_rf, stride_pf, q_sign, HEAD_DIM: tl.constexpr,
            D_PAD: tl.constexpr, BLOCK_M: tl.constexpr, HAS_ROPE: tl.constexpr,
            INTERLEAVED: tl.constexpr, SAVE_Q_ROT: tl.constexpr, USE_TMA: tl.constexpr):
    """The program's Q tile as the inner loop multiplies it: loaded once, rotated by Geo-RoPE
    in float32 (angles built from the geometry) and stored as q_rot when ``SAVE_Q_ROT``, then
    times the sign of the softmax scale, in the tokens' dtype."""
    MASK_COLS: tl.constexpr = HEAD_DIM != D_PAD
    q_at = rows_at(q_src, b, h, offs_m, cols, stride_qb, stride_qs, stride_qh, USE_TMA)
    q = load_rows(q_at, b, h, start_m, m_ok, col_ok, BLOCK_M, D_PAD, True, MASK_COLS, USE_TMA)
    dtype = q.dtype
    if HAS_ROPE:
        cos, sin = tile_cos_sin(rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, b, offs_m, m_ok,
                                S, L, stride_rb, stride_rs, stride_rc, stride_pb, stride_pv,
                                stride_pc, stride_rf, stride_pf, HEAD_DIM, D_PAD, INTERLEAVED)
        q_rot = rotate_tile(q.to(tl.float32), cos, sin, BLOCK_M, D_PAD, INTERLEAVED)
        if SAVE_Q_ROT:
            r_at = rows_at(q_rot_dst, b, h, offs_m, cols, stride_ob, stride_os, stride_oh,
                           USE_TMA)
            store_rows(r_at, q_rot.to(dtype), b, h, start_m, m_ok, col_ok, BLOCK_M, D_PAD,
                       MASK_COLS, USE_TMA)
        q = (q_rot * q_sign).to(dtype)
    else:
        q = (q.to(tl.float32) * q_sign).to(dtype)

    return q


@triton.jit
def attention_fwd_kernel(
    # token tensors (B, S, H, D): pointers, or tensor descriptors when USE_TMA
    q_src, k_src, v_src, out_dst, q_rot_dst,
    # pointers
    lse_ptr, rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr,
    mask_ptr, block_map_ptr,           # HAS_MASK: int8 group table (B or 1, G, G), block map
    # sizes (L: tokens per view; GROUP_L: tokens per mask group, G: groups)
    S, L, GROUP_L, G,
    # strides (elements; the last dim of q, k, v, out, q_rot is contiguous; unused with USE_TMA)
    stride_qb, stride_qs, stride_qh,
    stride_kb, stride_ks, stride_kh,
    stride_vb, stride_vs, stride_vh,
    stride_ob, stride_os, stride_oh,   # out and q_rot (allocated alike)
    stride_rb, stride_rs, stride_rc,
    stride_pb, stride_pv, stride_pc,
    stride_rf, stride_pf, stride_mb, stride_bb,  # mb, bb: table, block map batch (0: shared)
    # scalars
    qk_scale,  # |softmax_scale| * log2(e)
    q_sign,    # sign of softmax_scale, folded into q so the running max stays a row max
    # meta-parameters
    HEAD_DIM: tl.constexpr,         # D: channel count (masks and the rotate-half column map)
    D_PAD: tl.constexpr,            # next power of two >= max(D, 16): tile width for tl.dot
    BLOCK_M: tl.constexpr,          # queries per program
    BLOCK_N: tl.constexpr,          # keys per inner-loop step
    HAS_ROPE: tl.constexpr,         # rotate the Q tile by Geo-RoPE (k arrives rotated)
    INTERLEAVED: tl.constexpr,      # Geo-RoPE pair layout
    SAVE_Q_ROT: tl.constexpr,       # also store the rotated Q tile (for the backward)
    DOT_PRECISION: tl.constexpr,    # "ieee" for float32 tokens (exact fp32 dots), else "tf32"
    USE_TMA: tl.constexpr,          # token tensors are descriptors: TMA copies, no pointer tiles
    HAS_MASK: tl.constexpr,         # a group mask: the K blocks its block map lists
    KV_GROUP: tl.constexpr,         # query heads per kv head (GQA; 1: multi-head)
    WIDE_GROUPS: tl.constexpr,      # HAS_MASK: GROUP_L >= BLOCK_N, a K tile spans <= 2 groups
):
    pid_m = tl.program_id(0)
    h = tl.program_id(1)
    b = tl.program_id(2)
    H = tl.num_programs(1)
    MASK_COLS: tl.constexpr = HEAD_DIM != D_PAD
    cols, col_ok = columns(HEAD_DIM, D_PAD, INTERLEAVED)
    start_m = pid_m * BLOCK_M
    offs_m = start_m + tl.arange(0, BLOCK_M)
    m_ok = offs_m < S
    q = _q_tile(q_src, q_rot_dst, rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, b, h,
                start_m, offs_m, m_ok, cols, col_ok, S, L, stride_qb, stride_qs, stride_qh,
                stride_ob, stride_os, stride_oh, stride_rb, stride_rs, stride_rc, stride_pb,
                stride_pv, stride_pc, stride_rf, stride_pf, q_sign, HEAD_DIM, D_PAD, BLOCK_M,
                HAS_ROPE, INTERLEAVED, SAVE_Q_ROT, USE_TMA)
    dtype = q.dtype
    m_i = tl.full([BLOCK_M], float("-inf"), tl.float32)
    l_i = tl.zeros([BLOCK_M], dtype=tl.float32)
    acc = tl.zeros([BLOCK_M, D_PAD], dtype=tl.float32)
    offs_n = tl.arange(0, BLOCK_N)
    h_kv = h // KV_GROUP
    if HAS_MASK:
        acc, l_i, m_i = _listed_keys(
            acc, l_i, m_i, q, k_src, v_src, mask_ptr + b.to(tl.int64) * stride_mb,
            block_map_ptr + b.to(tl.int64) * stride_bb, pid_m, b, h_kv, offs_m, m_ok, offs_n, cols,
            col_ok, S, GROUP_L, G, WIDE_GROUPS, stride_kb, stride_ks, stride_kh, stride_vb,
            stride_vs, stride_vh, qk_scale, BLOCK_N, D_PAD, MASK_COLS, DOT_PRECISION, USE_TMA)
    else:
        k_at = rows_at(k_src, b, h_kv, offs_n, cols, stride_kb, stride_ks, stride_kh, USE_TMA)
        v_at = rows_at(v_src, b, h_kv, offs_n, cols, stride_vb, stride_vs, stride_vh, USE_TMA)
        n_full = S - S % BLOCK_N
        for start_n in range(0, n_full, BLOCK_N):
            acc, l_i, m_i = _fwd_block(acc, l_i, m_i, q, k_at, v_at, b, h_kv, start_n, offs_n,
                                       S, col_ok, qk_scale, BLOCK_N, D_PAD, False, MASK_COLS,
                                       DOT_PRECISION, USE_TMA)
            if not USE_TMA:
                k_at += BLOCK_N * stride_ks
                v_at += BLOCK_N * stride_vs
        if n_full < S:
            acc, l_i, m_i = _fwd_block(acc, l_i, m_i, q, k_at, v_at, b, h_kv, n_full, offs_n,
                                       S, col_ok, qk_scale, BLOCK_N, D_PAD, True, MASK_COLS,
                                       DOT_PRECISION, USE_TMA)
    lse, l_i = _row_stats(m_i, l_i, HAS_MASK)
    tl.store(lse_ptr + (b.to(tl.int64) * H + h) * S + offs_m, lse, mask=m_ok)
    out = acc / l_i[:, None]
    o_at = rows_at(out_dst, b, h, offs_m, cols, stride_ob, stride_os, stride_oh, USE_TMA)
    store_rows(o_at, out.to(dtype), b, h, start_m, m_ok, col_ok, BLOCK_M, D_PAD, MASK_COLS,
               USE_TMA)
