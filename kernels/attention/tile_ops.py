"""``@triton.jit`` helpers of the attention kernels: the column map of a tile, tile loads and
stores (pointer tiles or TMA boxes of a tensor descriptor), Geo-RoPE of a tile, and the group
mask of a pair of tiles (its block map's lists, its allowed pairs).

Tiles are ``D_PAD = next_pow2(max(D, 16))`` columns wide. Rotate-half heads with ``D < D_PAD``
load channels through a column map that keeps each quarter at a fixed quarter of the tile, so
the pair split is a reshape either way (the map is the identity when ``D`` is a power of two).
"""
import triton
import triton.language as tl

from ..geo_rope.rotation import (
    geo_rope_pair_angles,
    geo_rope_token_rows,
    rotate_interleaved,
    rotate_pairs,
)

__all__ = [
    "columns",
    "load_tile",
    "store_tile",
    "rows_at",
    "load_rows",
    "store_rows",
    "rotate_tile",
    "tile_cos_sin",
    "grad_epilogue",
    "listed_blocks",
    "pair_allowed",
]


@triton.jit
def columns(HEAD_DIM: tl.constexpr, D_PAD: tl.constexpr, INTERLEAVED: tl.constexpr):
    """Channel of each of the ``D_PAD`` tile columns and whether it is a real channel.

    Interleaved (and any power-of-two D): column c is channel c. Rotate-half with D < D_PAD:
    tile quarter i (width D_PAD/4) holds channel quarter i (width D/4), zero-padded, so the
    tile splits into pairs exactly as a power-of-two head would.
    """
    c = tl.arange(0, D_PAD)
    if INTERLEAVED or HEAD_DIM == D_PAD:
        ch = c
        ok = c < HEAD_DIM
    else:
        QP: tl.constexpr = D_PAD // 4
        N: tl.constexpr = HEAD_DIM // 4
        j = c % QP
        ch = (c // QP) * N + j
        ok = j < N
    return ch, ok


@triton.jit
def load_tile(ptrs, row_ok, col_ok, MASK_ROWS: tl.constexpr, MASK_COLS: tl.constexpr):
    """Load a [rows, D_PAD] tile; masked rows/columns read as 0 (no access outside the group)."""
    if MASK_ROWS:
        if MASK_COLS:
            x = tl.load(ptrs, mask=row_ok[:, None] & col_ok[None, :], other=0.0)
        else:
            x = tl.load(ptrs, mask=row_ok[:, None], other=0.0)
    else:
        if MASK_COLS:
            x = tl.load(ptrs, mask=col_ok[None, :], other=0.0)
        else:
            x = tl.load(ptrs)
    return x


@triton.jit
def store_tile(ptrs, x, row_ok, col_ok, MASK_COLS: tl.constexpr):
    if MASK_COLS:
        tl.store(ptrs, x, mask=row_ok[:, None] & col_ok[None, :])
    else:
        tl.store(ptrs, x, mask=row_ok[:, None])


@triton.jit
def rows_at(src, b, h, offs, cols, stride_b, stride_s, stride_h, USE_TMA: tl.constexpr):
    """Where ``load_rows``/``store_rows`` find rows ``offs`` of batch b, head h of a
    (B, S, H, D) tensor: the tensor descriptor itself, or the tile's pointers (int64 offsets)."""
    if USE_TMA:
        at = src
    else:
        at = (src + b.to(tl.int64) * stride_b + h.to(tl.int64) * stride_h
              + offs.to(tl.int64)[:, None] * stride_s + cols[None, :])
    return at


@triton.jit
def load_rows(at, b, h, start, row_ok, col_ok, ROWS: tl.constexpr, D_PAD: tl.constexpr,
              MASK_ROWS: tl.constexpr, MASK_COLS: tl.constexpr, USE_TMA: tl.constexpr):
    """Rows ``start .. start + ROWS`` of batch b, head h as a [ROWS, D_PAD] tile. TMA: one
    [1, ROWS, 1, D_PAD] box of the 4-D descriptor; rows past S (of this batch: S is its own
    dimension) arrive as zeros. Pointers: as ``load_tile``."""
    if USE_TMA:
        x = tl.reshape(at.load([b, start, h, 0]), (ROWS, D_PAD))
    else:
        x = load_tile(at, row_ok, col_ok, MASK_ROWS, MASK_COLS)
    return x


@triton.jit
def store_rows(at, x, b, h, start, row_ok, col_ok, ROWS: tl.constexpr, D_PAD: tl.constexpr,
               MASK_COLS: tl.constexpr, USE_TMA: tl.constexpr):
    """Store a [ROWS, D_PAD] tile where ``load_rows`` reads it; rows past S are dropped."""
    if USE_TMA:
        at.store([b, start, h, 0], tl.reshape(x, (1, ROWS, 1, D_PAD)))
    else:
        store_tile(at, x, row_ok, col_ok, MASK_COLS)


@triton.jit
def tile_cos_sin(rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, b, offs_s, s_ok, S, L,
                 stride_rb, stride_rs, stride_rc, stride_pb, stride_pv, stride_pc, stride_rf,
                 stride_pf, HEAD_DIM: tl.constexpr, D_PAD: tl.constexpr, INTERLEAVED: tl.constexpr):
    """cos/sin of every pair of the tile's tokens: two [T, D_PAD // 2] float32 tensors, pairs in
    the order ``rotate_tile`` splits them (padding pairs get some finite angle: their
    channels are zero, so they stay zero)."""
    pp = tl.arange(0, D_PAD // 2)
    if INTERLEAVED or HEAD_DIM == D_PAD:
        p = pp
    else:
        QP: tl.constexpr = D_PAD // 4
        p = (pp // QP) * (HEAD_DIM // 4) + pp % QP
    flat = b.to(tl.int64) * S + offs_s.to(tl.int64)
    ray_rows, pose_rows = geo_rope_token_rows(flat, S, L, stride_rb, stride_rs, stride_pb,
                                              stride_pv)
    theta = geo_rope_pair_angles(rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, ray_rows,
                                 pose_rows, p, s_ok, HEAD_DIM // 4, stride_rc, stride_pc,
                                 stride_rf, stride_pf)
    return tl.cos(theta), tl.sin(theta)


@triton.jit
def rotate_tile(x, cos, sin, ROWS: tl.constexpr, D_PAD: tl.constexpr,
                INTERLEAVED: tl.constexpr):
    """Rotate the pairs of a float32 [ROWS, D_PAD] tile by (cos, sin) [ROWS, D_PAD // 2]; pass
    ``-sin`` for the transposed rotation. Rotate-half: columns are quarters
    [x1_ray | x2_ray | x1_pose | x2_pose]; viewed as [2 * ROWS, 2, D_PAD // 4] the pairs are
    the two entries of the middle axis."""
    if INTERLEAVED:
        y = rotate_interleaved(x, cos, sin)
    else:
        QP: tl.constexpr = D_PAD // 4
        x1, x2 = tl.split(tl.permute(tl.reshape(x, (2 * ROWS, 2, QP)), (0, 2, 1)))
        y1, y2 = rotate_pairs(x1, x2, tl.reshape(cos, (2 * ROWS, QP)),
                              tl.reshape(sin, (2 * ROWS, QP)))
        y = tl.reshape(tl.permute(tl.join(y1, y2), (0, 2, 1)), (ROWS, D_PAD))
    return y


@triton.jit
def grad_epilogue(acc, softmax_scale, rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, b,
                  offs, ok, S, L, stride_rb, stride_rs, stride_rc, stride_pb, stride_pv,
                  stride_pc, stride_rf, stride_pf, ROWS: tl.constexpr, HEAD_DIM: tl.constexpr,
                  D_PAD: tl.constexpr, HAS_ROPE: tl.constexpr, INTERLEAVED: tl.constexpr):
    """``c R(theta)^T acc``: dq or dk from its float32 accumulator over rotated partners
    (scaled, then rotated back by -theta in registers: no extra pass over dq/dk)."""
    acc = acc * softmax_scale
    if HAS_ROPE:
        cos, sin = tile_cos_sin(rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, b, offs, ok,
                                S, L, stride_rb, stride_rs, stride_rc, stride_pb, stride_pv,
                                stride_pc, stride_rf, stride_pf, HEAD_DIM, D_PAD, INTERLEAVED)
        acc = rotate_tile(acc, cos, -sin, ROWS, D_PAD, INTERLEAVED)
    return acc


@triton.jit
def listed_blocks(block_map, row, S, BLOCK: tl.constexpr):
    """``(every, some)``: where row ``row`` of a batch's block map (``..blocks``) keeps its two
    lists, for a loop over blocks of ``BLOCK`` tokens. A row is ``2 * (1 + cdiv(S, BLOCK))``
    int32: each list its length, then its block indices; ``tl.load(lst)`` is the length and
    ``tl.load(lst + 1 + i)`` the i-th block."""
    width = 1 + tl.cdiv(S, BLOCK)
    every = block_map + row * 2 * width
    return every, every + width


@triton.jit
def pair_allowed(table, offs_q, q_ok, offs_k, k_ok, GROUP_L, G, WIDE_GROUPS: tl.constexpr):
    """``[Q, K]`` bool: query token ``offs_q[i]`` may attend to key token ``offs_k[j]`` (its
    group pair is allowed in ``table`` and both are tokens of the sequence).

    ``WIDE_GROUPS`` (groups at least as wide as the K tile, which then spans one or two key
    groups): two ``[Q]`` columns of the table, selected per key, with no loop that would stop
    the caller's loop from pipelining. Otherwise a ``[Q, K]`` gather of the table.
    """
    g_q = offs_q // GROUP_L
    g_k = offs_k // GROUP_L
    if WIDE_GROUPS:
        first = tl.min(g_k, 0)
        a0 = tl.load(table + g_q * G + first, mask=q_ok, other=0)
        a1 = tl.load(table + g_q * G + first + 1, mask=q_ok & (first + 1 < G), other=0)
        a = tl.where((g_k == first)[None, :], a0[:, None], a1[:, None])
        ok = (a != 0) & k_ok[None, :]
    else:
        ok = q_ok[:, None] & k_ok[None, :]
        a = tl.load(table + g_q[:, None] * G + g_k[None, :], mask=ok, other=0)
        ok = ok & (a != 0)
    return ok
