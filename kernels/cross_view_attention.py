"""Flash-style cross-view attention in Triton, with Geo-RoPE folded in: forward and backward.

Math (``SPEC.md``, "cross_view_attention"), per batch-frame ``b`` and head ``h``, over all
``S = V * L`` tokens of the group (no mask):

    q_r = R(theta) q,  k_r = R(theta) k          (Geo-RoPE, ``kernels/geo_rope.py``)
    s   = c * q_r k_r^T                           (c = softmax_scale)
    lse = logsumexp(s, -1),  p = exp(s - lse),  out = p v

Backward (``g = dL/d out``, ``dlse = dL/d lse`` when lse is used):

    delta = rowsum(g * out) - dlse
    dv = p^T g,  dp = g v^T,  ds = p * (dp - delta)
    dq = c * R(theta)^T (ds k_r),  dk = c * R(theta)^T (ds^T q_r)

Design:
- Forward: one program per (Q block, head, batch). The Q tile is loaded once, rotated in
  registers (angles built in float32 from rays/pose in the prologue) and kept; K is rotated once
  beforehand by the Geo-RoPE kernel, so the inner loop is plain online-softmax attention in
  base 2 (``log2(e)`` folded into the scale), float32 accumulators. The loop runs over full K
  blocks without masks; the last partial block (any S) is a separate masked step. When
  gradients are needed the rotated Q tile is also written out (one extra store per tile), so
  the backward never rotates anything but its own results. Heads wider than 128 channels
  (``_ROPE_IN_KERNEL_MAX_D_PAD``) are the exception: there the prologue's rotation spills
  registers, so the Geo-RoPE kernel rotates q together with k and the forward runs as plain
  attention on them (its tensor-descriptor path included).
- Forward token I/O, two paths of the same kernel (``USE_TMA``): on Hopper and newer, with
  16-bit tokens, a power-of-two head dim and 16-byte aligned q/k/v, q, k, v, out (and q_rot)
  are 4-D ``(B, S, H, D)`` tensor descriptors built on the host: each tile is one TMA box
  ``[1, rows, 1, D]`` (reshaped to ``[rows, D]`` in shared memory, straight into the MMA), rows
  past S are zero-filled (stored: dropped) by the hardware per batch, so a tail block never
  touches another batch's tokens, and no ``[rows, D]`` pointer tensors hold registers, which is
  what makes 128 x 128 tiles on 8 warps fit. Otherwise pointer tiles (any D, float32, any
  alignment). The Triton 3.6 interpreter runs descriptor arguments (zero fill included), so
  the CPU tests run both paths. Warp specialization (``tl.range(warp_specialize=True)``) is
  not offered: on Hopper, Triton 3.6 applies it only to 4-warp loops, and for this kernel its
  pass either aborts the compiler (4-D descriptor loads reshaped in the partitioned region;
  a descriptor store after the loop) or leaves the loop as it was.
- Backward: ``delta`` preprocess; a dK/dV kernel (one program per K block, looping over Q
  blocks) and a dQ kernel (one program per Q block, looping over K blocks), so no atomics. Both
  read the rotated q and k saved by the forward; the transposed rotation R(-theta) of dk and dq
  happens in their epilogues, on the float32 accumulators, so no extra pass over dq/dk exists.
  Padding rows/keys are loaded as zeros and contribute exactly zero to the gradients, so only
  loads are masked in the backward loops.
- Head dims: tiles are ``D_PAD = next_pow2(D)`` wide. Rotate-half with ``D < D_PAD`` loads
  channels through a column map that keeps each quarter at a fixed quarter of the tile, so the
  pair split is a reshape either way (the map is the identity when ``D`` is a power of two).
- Block shapes are autotuned per kernel (configs built at the first launch, pruned to the
  candidates measured for the head dim and dtype, keyed on S, D, Geo-RoPE on/off and dtype);
  the Triton interpreter runs one fixed small config.

Layout of this file: ``@triton.jit`` helpers, the four kernels, configs, launchers
(``attention_forward``, ``attention_backward``), the ``torch.library`` custom ops with their
autograd, then the public ``cross_view_attention`` and ``auto_backend``.
"""
from __future__ import annotations

import functools
import math
from typing import Optional

import torch
import triton
import triton.language as tl
from triton.tools.tensor_descriptor import TensorDescriptor

from ._interpreter import interpreting, patch_interpreter_loops
from ._launch import device_guard

from .geo_rope import (
    geo_rope_forward,
    geo_rope_pair_angles,
    geo_rope_token_rows,
    rotate_interleaved,
    rotate_pairs,
)

__all__ = ["cross_view_attention", "auto_backend", "attention_forward", "attention_backward"]

_LOG2E = 1.4426950408889634
_TRITON_TOKEN_DTYPES = (torch.float16, torch.bfloat16, torch.float32)
# backend="auto" takes the fused kernels for 16-bit heads up to this width (``auto_backend``).
_FUSED_MAX_HEAD_DIM = 32
# The forward rotates Q tiles in its prologue for tiles up to this width; wider heads get q
# rotated with k by the Geo-RoPE kernel first (``attention_forward``).  At D 256 the rotation's
# registers spill in every pointer-path candidate compiled for sm_90 (32-1568 B, ptxas_report)
# and the fused forward took 4.282 ms against 1.774 without Geo-RoPE (H200, 2026-12-20, B 4,
# H 16, S 3600, bf16); rotated first, q costs one more read, and the kernel can take its
# tensor-descriptor path.
_ROPE_IN_KERNEL_MAX_D_PAD = 128


# ----------------------------------------------------------------------------------------------
# Triton helpers
# ----------------------------------------------------------------------------------------------
@triton.jit
def _columns(HEAD_DIM: tl.constexpr, D_PAD: tl.constexpr, INTERLEAVED: tl.constexpr):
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
def _load_tile(ptrs, row_ok, col_ok, MASK_ROWS: tl.constexpr, MASK_COLS: tl.constexpr):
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
def _store_tile(ptrs, x, row_ok, col_ok, MASK_COLS: tl.constexpr):
    if MASK_COLS:
        tl.store(ptrs, x, mask=row_ok[:, None] & col_ok[None, :])
    else:
        tl.store(ptrs, x, mask=row_ok[:, None])


@triton.jit
def _rows_at(src, b, h, offs, cols, stride_b, stride_s, stride_h, USE_TMA: tl.constexpr):
    """Where ``_load_rows``/``_store_rows`` find rows ``offs`` of batch b, head h of a
    (B, S, H, D) tensor: the tensor descriptor itself, or the tile's pointers (int64 offsets)."""
    if USE_TMA:
        at = src
    else:
        at = (src + b.to(tl.int64) * stride_b + h.to(tl.int64) * stride_h
              + offs.to(tl.int64)[:, None] * stride_s + cols[None, :])
    return at


@triton.jit
def _load_rows(at, b, h, start, row_ok, col_ok, ROWS: tl.constexpr, D_PAD: tl.constexpr,
               MASK_ROWS: tl.constexpr, MASK_COLS: tl.constexpr, USE_TMA: tl.constexpr):
    """Rows ``start .. start + ROWS`` of batch b, head h as a [ROWS, D_PAD] tile. TMA: one
    [1, ROWS, 1, D_PAD] box of the 4-D descriptor; rows past S (of this batch: S is its own
    dimension) arrive as zeros. Pointers: as ``_load_tile``."""
    if USE_TMA:
        x = tl.reshape(at.load([b, start, h, 0]), (ROWS, D_PAD))
    else:
        x = _load_tile(at, row_ok, col_ok, MASK_ROWS, MASK_COLS)
    return x


@triton.jit
def _store_rows(at, x, b, h, start, row_ok, col_ok, ROWS: tl.constexpr, D_PAD: tl.constexpr,
                MASK_COLS: tl.constexpr, USE_TMA: tl.constexpr):
    """Store a [ROWS, D_PAD] tile where ``_load_rows`` reads it; rows past S are dropped."""
    if USE_TMA:
        at.store([b, start, h, 0], tl.reshape(x, (1, ROWS, 1, D_PAD)))
    else:
        _store_tile(at, x, row_ok, col_ok, MASK_COLS)


@triton.jit
def _cos_sin(rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, b, offs_s, s_ok, S, L,
             stride_rb, stride_rs, stride_rc, stride_pb, stride_pv, stride_pc, stride_rf,
             stride_pf, HEAD_DIM: tl.constexpr, D_PAD: tl.constexpr, INTERLEAVED: tl.constexpr):
    """cos/sin of every pair of the tile's tokens: two [T, D_PAD // 2] float32 tensors, pairs in
    the order ``_rotate_tile`` splits them (padding pairs get some finite angle: their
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
def _rotate_tile(x, cos, sin, ROWS: tl.constexpr, D_PAD: tl.constexpr,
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
def _grad_epilogue(acc, softmax_scale, rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, b,
                   offs, ok, S, L, stride_rb, stride_rs, stride_rc, stride_pb, stride_pv,
                   stride_pc, stride_rf, stride_pf, ROWS: tl.constexpr, HEAD_DIM: tl.constexpr,
                   D_PAD: tl.constexpr, HAS_ROPE: tl.constexpr, INTERLEAVED: tl.constexpr):
    """``c R(theta)^T acc``: dq or dk from its float32 accumulator over rotated partners
    (scaled, then rotated back by -theta in registers: no extra pass over dq/dk)."""
    acc = acc * softmax_scale
    if HAS_ROPE:
        cos, sin = _cos_sin(rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, b, offs, ok, S, L,
                            stride_rb, stride_rs, stride_rc, stride_pb, stride_pv, stride_pc,
                            stride_rf, stride_pf, HEAD_DIM, D_PAD, INTERLEAVED)
        acc = _rotate_tile(acc, cos, -sin, ROWS, D_PAD, INTERLEAVED)
    return acc


# ----------------------------------------------------------------------------------------------
# Kernels
# ----------------------------------------------------------------------------------------------
@triton.jit
def _fwd_block(acc, l_i, m_i, q, k_at, v_at, b, h, start_n, offs_n, S, col_ok, qk_scale,
               BLOCK_N: tl.constexpr, D_PAD: tl.constexpr, MASK_N: tl.constexpr,
               MASK_COLS: tl.constexpr, DOT_PRECISION: tl.constexpr, USE_TMA: tl.constexpr):
    # Online softmax in base 2, with t = qk_scale * s = log2(e) * c * q k^T:
    #   m' = max(m, rowmax t), p = 2^(t - m'), l' = 2^(m - m') l + rowsum p,
    #   acc' = 2^(m - m') acc + p v.   (qk_scale >= 0: the sign of c is folded into q.)
    n_ok = start_n + offs_n < S
    k = _load_rows(k_at, b, h, start_n, n_ok, col_ok, BLOCK_N, D_PAD, MASK_N, MASK_COLS, USE_TMA)
    s = tl.dot(q, tl.trans(k), input_precision=DOT_PRECISION)
    if MASK_N:
        s = tl.where(n_ok[None, :], s, float("-inf"))
    m_new = tl.maximum(m_i, tl.max(s, 1) * qk_scale)
    p = tl.exp2(s * qk_scale - m_new[:, None])
    if MASK_N:
        p = tl.where(n_ok[None, :], p, 0.0)  # also right when qk_scale == 0 (-inf * 0 = nan)
    alpha = tl.exp2(m_i - m_new)
    l_i = l_i * alpha + tl.sum(p, 1)
    v = _load_rows(v_at, b, h, start_n, n_ok, col_ok, BLOCK_N, D_PAD, MASK_N, MASK_COLS, USE_TMA)
    acc = acc * alpha[:, None]
    acc = tl.dot(p.to(v.dtype), v, acc, input_precision=DOT_PRECISION)
    return acc, l_i, m_new


@triton.jit
def _attn_fwd_kernel(
    # token tensors (B, S, H, D): pointers, or tensor descriptors when USE_TMA
    q_src, k_src, v_src, out_dst, q_rot_dst,
    # pointers
    lse_ptr, rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr,
    # sizes
    S, L,
    # strides (elements; the last dim of q, k, v, out, q_rot is contiguous; unused with USE_TMA)
    stride_qb, stride_qs, stride_qh,
    stride_kb, stride_ks, stride_kh,
    stride_vb, stride_vs, stride_vh,
    stride_ob, stride_os, stride_oh,   # out and q_rot (allocated alike)
    stride_rb, stride_rs, stride_rc,
    stride_pb, stride_pv, stride_pc,
    stride_rf, stride_pf,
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
):
    pid_m = tl.program_id(0)
    h = tl.program_id(1)
    b = tl.program_id(2)
    H = tl.num_programs(1)
    MASK_COLS: tl.constexpr = HEAD_DIM != D_PAD
    cols, col_ok = _columns(HEAD_DIM, D_PAD, INTERLEAVED)
    start_m = pid_m * BLOCK_M
    offs_m = start_m + tl.arange(0, BLOCK_M)
    m_ok = offs_m < S

    q_at = _rows_at(q_src, b, h, offs_m, cols, stride_qb, stride_qs, stride_qh, USE_TMA)
    q = _load_rows(q_at, b, h, start_m, m_ok, col_ok, BLOCK_M, D_PAD, True, MASK_COLS, USE_TMA)
    dtype = q.dtype
    if HAS_ROPE:
        cos, sin = _cos_sin(rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, b, offs_m, m_ok,
                            S, L, stride_rb, stride_rs, stride_rc, stride_pb, stride_pv,
                            stride_pc, stride_rf, stride_pf, HEAD_DIM, D_PAD, INTERLEAVED)
        q_rot = _rotate_tile(q.to(tl.float32), cos, sin, BLOCK_M, D_PAD, INTERLEAVED)
        if SAVE_Q_ROT:
            r_at = _rows_at(q_rot_dst, b, h, offs_m, cols, stride_ob, stride_os, stride_oh,
                            USE_TMA)
            _store_rows(r_at, q_rot.to(dtype), b, h, start_m, m_ok, col_ok, BLOCK_M, D_PAD,
                        MASK_COLS, USE_TMA)
        q = (q_rot * q_sign).to(dtype)
    else:
        q = (q.to(tl.float32) * q_sign).to(dtype)

    m_i = tl.full([BLOCK_M], float("-inf"), tl.float32)
    l_i = tl.zeros([BLOCK_M], dtype=tl.float32)
    acc = tl.zeros([BLOCK_M, D_PAD], dtype=tl.float32)
    offs_n = tl.arange(0, BLOCK_N)
    k_at = _rows_at(k_src, b, h, offs_n, cols, stride_kb, stride_ks, stride_kh, USE_TMA)
    v_at = _rows_at(v_src, b, h, offs_n, cols, stride_vb, stride_vs, stride_vh, USE_TMA)
    n_full = S - S % BLOCK_N
    for start_n in range(0, n_full, BLOCK_N):
        acc, l_i, m_i = _fwd_block(acc, l_i, m_i, q, k_at, v_at, b, h, start_n, offs_n, S,
                                   col_ok, qk_scale, BLOCK_N, D_PAD, False, MASK_COLS,
                                   DOT_PRECISION, USE_TMA)
        if not USE_TMA:
            k_at += BLOCK_N * stride_ks
            v_at += BLOCK_N * stride_vs
    if n_full < S:
        acc, l_i, m_i = _fwd_block(acc, l_i, m_i, q, k_at, v_at, b, h, n_full, offs_n, S,
                                   col_ok, qk_scale, BLOCK_N, D_PAD, True, MASK_COLS,
                                   DOT_PRECISION, USE_TMA)

    # lse = ln(sum exp(c s)) = ln2 * (m + log2 l); out = acc / l.
    lse = (m_i + tl.log2(l_i)) * 0.6931471805599453
    tl.store(lse_ptr + (b.to(tl.int64) * H + h) * S + offs_m, lse, mask=m_ok)
    out = acc / l_i[:, None]
    o_at = _rows_at(out_dst, b, h, offs_m, cols, stride_ob, stride_os, stride_oh, USE_TMA)
    _store_rows(o_at, out.to(dtype), b, h, start_m, m_ok, col_ok, BLOCK_M, D_PAD, MASK_COLS,
                USE_TMA)


@triton.jit
def _bwd_preprocess_kernel(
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
    q = _load_tile(q_ptrs, m_ok, col_ok, MASK_M, MASK_COLS)
    g = _load_tile(g_ptrs, m_ok, col_ok, MASK_M, MASK_COLS)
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
def _attn_bwd_dkdv_kernel(
    # pointers (q and k rotated)
    q_ptr, k_ptr, v_ptr, dout_ptr, lse_ptr, delta_ptr, dk_ptr, dv_ptr,
    rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr,
    # sizes
    S, L,
    # strides
    stride_qb, stride_qs, stride_qh,
    stride_kb, stride_ks, stride_kh,
    stride_vb, stride_vs, stride_vh,
    stride_gb, stride_gs, stride_gh,
    stride_db, stride_ds, stride_dh,   # dk and dv (allocated alike)
    stride_rb, stride_rs, stride_rc,
    stride_pb, stride_pv, stride_pc,
    stride_rf, stride_pf,
    # scalars
    qk_scale,       # softmax_scale * log2(e) (signed)
    softmax_scale,  # c, applied to dk in the epilogue
    # meta-parameters
    HEAD_DIM: tl.constexpr,       # D
    D_PAD: tl.constexpr,          # tile width
    BLOCK_M: tl.constexpr,        # queries per inner-loop step
    BLOCK_N: tl.constexpr,        # keys per program (rows of dk/dv accumulated here)
    HAS_ROPE: tl.constexpr,       # rotate dk back by -theta in the epilogue
    INTERLEAVED: tl.constexpr,    # Geo-RoPE pair layout
    DOT_PRECISION: tl.constexpr,  # "ieee" for float32 tokens, else "tf32"
):
    pid_n = tl.program_id(0)
    h = tl.program_id(1).to(tl.int64)
    b = tl.program_id(2)
    H = tl.num_programs(1)
    MASK_COLS: tl.constexpr = HEAD_DIM != D_PAD
    cols, col_ok = _columns(HEAD_DIM, D_PAD, INTERLEAVED)
    offs_n = pid_n * BLOCK_N + tl.arange(0, BLOCK_N)
    n_ok = offs_n < S
    k = _load_tile(_rows_at(k_ptr, b, h, offs_n, cols, stride_kb, stride_ks, stride_kh, False),
                   n_ok, col_ok, True, MASK_COLS)
    v = _load_tile(_rows_at(v_ptr, b, h, offs_n, cols, stride_vb, stride_vs, stride_vh, False),
                   n_ok, col_ok, True, MASK_COLS)
    dk = tl.zeros([BLOCK_N, D_PAD], dtype=tl.float32)
    dv = tl.zeros([BLOCK_N, D_PAD], dtype=tl.float32)

    offs_m = tl.arange(0, BLOCK_M)
    q_ptrs = _rows_at(q_ptr, b, h, offs_m, cols, stride_qb, stride_qs, stride_qh, False)
    g_ptrs = _rows_at(dout_ptr, b, h, offs_m, cols, stride_gb, stride_gs, stride_gh, False)
    stats = (b.to(tl.int64) * H + h) * S
    m_full = S - S % BLOCK_M
    for start_m in range(0, m_full, BLOCK_M):
        dk, dv = _dkdv_block(dk, dv, k, v, q_ptrs, g_ptrs, lse_ptr + stats + start_m + offs_m,
                             delta_ptr + stats + start_m + offs_m, start_m + offs_m, S, col_ok,
                             qk_scale, False, MASK_COLS, DOT_PRECISION)
        q_ptrs += BLOCK_M * stride_qs
        g_ptrs += BLOCK_M * stride_gs
    if m_full < S:
        dk, dv = _dkdv_block(dk, dv, k, v, q_ptrs, g_ptrs, lse_ptr + stats + m_full + offs_m,
                             delta_ptr + stats + m_full + offs_m, m_full + offs_m, S, col_ok,
                             qk_scale, True, MASK_COLS, DOT_PRECISION)

    # dv first, so its registers are free for the rotation of dk.
    _store_tile(_rows_at(dv_ptr, b, h, offs_n, cols, stride_db, stride_ds, stride_dh, False),
                dv.to(dv_ptr.dtype.element_ty), n_ok, col_ok, MASK_COLS)
    # dk = c R(theta)^T (ds^T q_r).
    dk = _grad_epilogue(dk, softmax_scale, rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, b,
                        offs_n, n_ok, S, L, stride_rb, stride_rs, stride_rc, stride_pb,
                        stride_pv, stride_pc, stride_rf, stride_pf, BLOCK_N, HEAD_DIM, D_PAD,
                        HAS_ROPE, INTERLEAVED)
    _store_tile(_rows_at(dk_ptr, b, h, offs_n, cols, stride_db, stride_ds, stride_dh, False),
                dk.to(dk_ptr.dtype.element_ty), n_ok, col_ok, MASK_COLS)


@triton.jit
def _dq_block(dq, q, g, lse2, delta, k_ptrs, v_ptrs, offs_n, S, col_ok, qk_scale,
              MASK_N: tl.constexpr, MASK_COLS: tl.constexpr, DOT_PRECISION: tl.constexpr):
    # p = 2^(t - lse2), ds = p (g v^T - delta), dq += ds k. Padding keys load as k = v = 0, so
    # their (nonzero) p meets a zero row of k and adds exactly 0.
    n_ok = offs_n < S
    k = _load_tile(k_ptrs, n_ok, col_ok, MASK_N, MASK_COLS)
    v = _load_tile(v_ptrs, n_ok, col_ok, MASK_N, MASK_COLS)
    s = tl.dot(q, tl.trans(k), input_precision=DOT_PRECISION)
    p = tl.exp2(s * qk_scale - lse2[:, None])
    dp = tl.dot(g, tl.trans(v), input_precision=DOT_PRECISION)
    ds = p * (dp - delta[:, None])
    dq = tl.dot(ds.to(k.dtype), k, dq, input_precision=DOT_PRECISION)
    return dq


@triton.jit
def _attn_bwd_dq_kernel(
    # pointers (q and k rotated)
    q_ptr, k_ptr, v_ptr, dout_ptr, lse_ptr, delta_ptr, dq_ptr,
    rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr,
    # sizes
    S, L,
    # strides
    stride_qb, stride_qs, stride_qh,
    stride_kb, stride_ks, stride_kh,
    stride_vb, stride_vs, stride_vh,
    stride_gb, stride_gs, stride_gh,
    stride_db, stride_ds, stride_dh,   # dq
    stride_rb, stride_rs, stride_rc,
    stride_pb, stride_pv, stride_pc,
    stride_rf, stride_pf,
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
):
    pid_m = tl.program_id(0)
    h = tl.program_id(1).to(tl.int64)
    b = tl.program_id(2)
    H = tl.num_programs(1)
    MASK_COLS: tl.constexpr = HEAD_DIM != D_PAD
    cols, col_ok = _columns(HEAD_DIM, D_PAD, INTERLEAVED)
    offs_m = pid_m * BLOCK_M + tl.arange(0, BLOCK_M)
    m_ok = offs_m < S
    q = _load_tile(_rows_at(q_ptr, b, h, offs_m, cols, stride_qb, stride_qs, stride_qh, False),
                   m_ok, col_ok, True, MASK_COLS)
    g = _load_tile(_rows_at(dout_ptr, b, h, offs_m, cols, stride_gb, stride_gs, stride_gh,
                            False), m_ok, col_ok, True, MASK_COLS)
    stats = (b.to(tl.int64) * H + h) * S + offs_m
    lse2 = tl.load(lse_ptr + stats, mask=m_ok, other=0.0) * 1.4426950408889634
    delta = tl.load(delta_ptr + stats, mask=m_ok, other=0.0)
    dq = tl.zeros([BLOCK_M, D_PAD], dtype=tl.float32)

    offs_n = tl.arange(0, BLOCK_N)
    k_ptrs = _rows_at(k_ptr, b, h, offs_n, cols, stride_kb, stride_ks, stride_kh, False)
    v_ptrs = _rows_at(v_ptr, b, h, offs_n, cols, stride_vb, stride_vs, stride_vh, False)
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
    dq = _grad_epilogue(dq, softmax_scale, rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, b,
                        offs_m, m_ok, S, L, stride_rb, stride_rs, stride_rc, stride_pb,
                        stride_pv, stride_pc, stride_rf, stride_pf, BLOCK_M, HEAD_DIM, D_PAD,
                        HAS_ROPE, INTERLEAVED)
    _store_tile(_rows_at(dq_ptr, b, h, offs_m, cols, stride_db, stride_ds, stride_dh, False),
                dq.to(dq_ptr.dtype.element_ty), m_ok, col_ok, MASK_COLS)


# ----------------------------------------------------------------------------------------------
# Configs (built at the first launch, never at import)
# ----------------------------------------------------------------------------------------------
# Candidates (BLOCK_M, BLOCK_N, num_warps, num_stages) per kernel and tile width; the autotuner
# times those of the launch's width at its first launch per (S, D, Geo-RoPE or not, dtype).
# "fwd" is the forward's pointer path, "fwd_tma" its tensor-descriptor path (``_use_tma``).
# D <= 128: the three fastest of the sweep in benchmarks/tune_cross_view_attention.py on the
# H100 (bf16; P1 = B 8, H 40, S 3600, D 128; P2 = B 16, H 16, S 3072, D 64), in ms:
#   fwd  P1 (128, 64, 8, 4) 4.96, (64, 64, 4, 3) 4.97, (128, 64, 8, 3) 4.98 [128x128 tiles 7.4+]
#        P2 (128, 128, 8, 3) 1.65, (64, 64, 4, 3) 1.67, (64, 128, 4, 3) 1.71
#   bwd (preprocess + dK/dV + dQ) with the other kernel at its best:
#   dkdv P1 (64, 128, 8, 3) 14.58, (32, 128, 8, 3) 15.03, (32, 64, 4, 3) 15.08
#        P2 (32, 128, 4, 3) 4.05, (32, 128, 8, 3) 4.35, (64, 64, 4, 3) 4.38
#   dq   P1 (128, 32, 4, 3) 14.16, (128, 64, 8, 3) 14.46, (64, 64, 4, 3) 16.28
#        P2 (64, 64, 4, 3) 4.23, (128, 64, 8, 3) 4.26, (64, 32, 4, 4) 4.37
# fwd_tma (``--phase fwd_tma``, H100, cuDNN 3.956 / 1.384 ms in the same run): without pointer
# tiles the 128 x 128 tiles of 8 warps (one warpgroup per 64 rows) fit the registers.
#        P1 (128, 128, 8, 3) 4.515, (128, 64, 8, 4) 4.769, (128, 64, 8, 3) 4.820 [pointer 4.767]
#        P2 (128, 64, 4, 3) 1.458, (128, 64, 4, 4) 1.463, (64, 64, 4, 3) 1.515 [pointer 1.645]
#   With Geo-RoPE the descriptor path lost (P1 5.661 vs pointer 5.424 ms; P2 2.107 vs 1.842):
#   the rotated Q tile is computed, not copied, so only the K/V copies gain, and the launcher
#   takes the pointer path there.
# D = 256 (not timed yet): the tiles that compile for sm_90 with no or the fewest spills
# (``python -m benchmarks.ptxas_report attention --head-dims 256``, bf16; spill bytes without /
# with Geo-RoPE): fwd (64, 32, 8, 2) 0/56, (64, 64, 8, 2) 68/160, (128, 64, 8, 2) 368/1568 (the
# 4-warp tiles spill 240-1968); fwd_tma: none of its three spills; dkdv (32, 64, 8, 2) 0/0,
# (64, 64, 8, 2) 228/180, (32, 32, 8, 2) 624/640; dq (64, 64, 8, 2), (64, 32, 8, 2) 0/0,
# (64, 32, 4, 2) 0/1632. float32 tokens use exact (FMA) dots and small tiles.
_CANDIDATES = {
    "fwd": {64: [(128, 128, 8, 3), (64, 64, 4, 3), (64, 128, 4, 3)],
            128: [(128, 64, 8, 4), (64, 64, 4, 3), (128, 64, 8, 3)],
            256: [(64, 32, 8, 2), (64, 64, 8, 2), (128, 64, 8, 2)],
            "fp32": [(64, 32, 4, 2), (32, 32, 4, 1)]},
    "fwd_tma": {64: [(128, 64, 4, 3), (128, 64, 4, 4), (64, 64, 4, 3)],
                128: [(128, 128, 8, 3), (128, 64, 8, 4), (128, 64, 8, 3)],
                256: [(64, 64, 4, 2), (128, 64, 8, 2), (64, 32, 4, 3)]},
    "dkdv": {64: [(32, 128, 4, 3), (64, 64, 4, 3), (32, 128, 8, 3)],
             128: [(64, 128, 8, 3), (32, 128, 8, 3), (32, 64, 4, 3)],
             256: [(32, 64, 8, 2), (64, 64, 8, 2), (32, 32, 8, 2)],
             "fp32": [(32, 32, 4, 1), (16, 32, 4, 1)]},
    "dq": {64: [(64, 64, 4, 3), (128, 64, 8, 3), (64, 32, 4, 4)],
           128: [(128, 32, 4, 3), (128, 64, 8, 3), (64, 64, 4, 3)],
           256: [(64, 64, 8, 2), (64, 32, 8, 2), (64, 32, 4, 2)],
           "fp32": [(32, 32, 4, 1), (32, 16, 4, 1)]},
}
# The interpreter runs one small config: BLOCK_M != BLOCK_N so both tails are exercised.
_INTERPRETER_META = {"fwd": (32, 64), "fwd_tma": (32, 64), "dkdv": (32, 64), "dq": (64, 32)}
_KERNELS = {"fwd": _attn_fwd_kernel, "fwd_tma": _attn_fwd_kernel, "dkdv": _attn_bwd_dkdv_kernel,
            "dq": _attn_bwd_dq_kernel}
# The forward's token arguments and the rows of their TMA boxes.
_FWD_TMA_ROWS = {"q_src": "BLOCK_M", "k_src": "BLOCK_N", "v_src": "BLOCK_N",
                 "out_dst": "BLOCK_M", "q_rot_dst": "BLOCK_M"}


def _width_class(d_pad: int, dtype: torch.dtype):
    if dtype == torch.float32:
        return "fp32"
    return 64 if d_pad <= 64 else d_pad


def _fwd_tma_pre_hook(nargs) -> None:
    """Give the forward's descriptors the boxes of a config: ``[1, rows, 1, D_PAD]``."""
    for name, rows in _FWD_TMA_ROWS.items():
        nargs[name].block_shape = [1, nargs[rows], 1, nargs["D_PAD"]]


def _prune(kind: str):
    def prune(configs, named_args, **kwargs):
        tokens = named_args["q_src" if _KERNELS[kind] is _attn_fwd_kernel else "q_ptr"]
        dtype = getattr(tokens, "base", tokens).dtype  # a descriptor's tensor is its base
        want = set(_CANDIDATES[kind][_width_class(kwargs["D_PAD"], dtype)])
        return [c for c in configs
                if (c.kwargs["BLOCK_M"], c.kwargs["BLOCK_N"], c.num_warps, c.num_stages) in want]

    return prune


def _bench(fn, quantiles):
    return triton.testing.do_bench(fn, warmup=10, rep=40, quantiles=quantiles)


@functools.cache
def _kernel(kind: str):
    """``(launchable kernel, fixed meta-parameters)``: autotuned on GPU, fixed when interpreting.

    ``kind``: "fwd" (pointer path), "fwd_tma" (descriptor path), "dkdv" or "dq". With fixed
    meta-parameters the launcher sets the TMA boxes itself (``_fwd_tma_pre_hook``).
    """
    fn = _KERNELS[kind]
    if interpreting():
        patch_interpreter_loops()
        bm, bn = _INTERPRETER_META[kind]
        return fn, {"BLOCK_M": bm, "BLOCK_N": bn}
    hook = _fwd_tma_pre_hook if kind == "fwd_tma" else None
    cands = sorted({c for per_width in _CANDIDATES[kind].values() for c in per_width})
    configs = [triton.Config({"BLOCK_M": bm, "BLOCK_N": bn}, num_warps=w, num_stages=s,
                             pre_hook=hook) for bm, bn, w, s in cands]
    # HAS_ROPE is in the key: the rotation's prologue/epilogue registers can change the winner.
    # The autotuner adds the dtypes of tensor arguments; descriptors have none, so float16 and
    # bfloat16 launches of the TMA path share one pick (same candidates, same speed).
    tuned = triton.autotune(configs, key=["S", "HEAD_DIM", "HAS_ROPE"],
                            prune_configs_by={"early_config_prune": _prune(kind)},
                            do_bench=_bench)(fn)
    return tuned, {}


# ----------------------------------------------------------------------------------------------
# Launchers
# ----------------------------------------------------------------------------------------------
def _unit_last(x: torch.Tensor) -> torch.Tensor:
    return x if x.stride(-1) == 1 else x.contiguous()


def _d_pad(D: int) -> int:
    return max(16, triton.next_power_of_2(D))


def _geometry_args(rays, pose, ray_freqs, pose_freqs, like: torch.Tensor):
    """Pointer and stride arguments of the geometry (dummies, never read, when it is None)."""
    if rays is None:
        return (like, like, like, like), (0,) * 8
    return ((rays, pose, ray_freqs, pose_freqs),
            (*rays.stride(), *pose.stride(), ray_freqs.stride(0), pose_freqs.stride(0)))


def _tma_addressable(x: torch.Tensor) -> bool:
    """The TMA unit can copy boxes of x: 16-byte aligned base and (nonzero) strides, last 1."""
    size = x.element_size()
    return (x.data_ptr() % 16 == 0 and x.stride(-1) == 1
            and all(st > 0 and st * size % 16 == 0 for st in x.stride()[:-1]))


def _use_tma(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, has_rope: bool) -> bool:
    """Whether the forward takes its tensor-descriptor (TMA) path: no Geo-RoPE (with it the
    pointer path measured faster, see ``_CANDIDATES``), 16-bit tokens, a power-of-two head dim
    (no column map), TMA-addressable q/k/v, and an NVIDIA GPU of compute capability 9+ or the
    interpreter (which emulates descriptor copies, zero fill included)."""
    D = q.shape[-1]
    if has_rope or q.dtype not in (torch.float16, torch.bfloat16) or D != _d_pad(D):
        return False
    if not interpreting() and (q.device.type != "cuda" or torch.version.hip is not None
                               or torch.cuda.get_device_capability(q.device)[0] < 9):
        return False
    return all(_tma_addressable(x) for x in (q, k, v))


def _descriptor(x: torch.Tensor) -> TensorDescriptor:
    """Descriptor of a (B, S, H, D) tensor; ``_fwd_tma_pre_hook`` sets its box per config."""
    return TensorDescriptor(x, list(x.shape), list(x.stride()), [1, 1, 1, x.shape[-1]])


def attention_forward(q, k, v, rays, pose, ray_freqs, pose_freqs, num_views: int,
                      interleaved: bool, softmax_scale: float, save_rotated: bool):
    """Forward launch: no autograd, inputs already validated (``paiworld.ops``).

    Geo-RoPE: k is rotated by the Geo-RoPE kernel, q in the forward's prologue; for heads
    wider than ``_ROPE_IN_KERNEL_MAX_D_PAD`` both by the Geo-RoPE kernel (one launch), after
    which the forward is plain attention.

    Two paths, same math: without Geo-RoPE in the kernel, on compute capability 9+ with 16-bit
    tokens, a power-of-two head dim and 16-byte aligned q/k/v (base and strides), the kernel
    reads and writes tokens through 4-D tensor descriptors (TMA copies; rows past S of a batch
    arrive as zeros, never another batch's tokens); otherwise through pointer tiles (any D,
    float32, any alignment). The Triton interpreter takes the descriptor path under the same
    conditions (bar the GPU).

    Args:
        q, k, v: ``(B, S, H, D)`` float16/bfloat16/float32, one dtype, any strides.
        rays ``(B, S, 3)``, pose ``(B, V, 12)``, ray_freqs/pose_freqs ``(D/4,)`` (float32/64),
            or all None for plain attention.
        num_views: ``V``. interleaved: Geo-RoPE pair layout. softmax_scale: ``c`` (any finite).
        save_rotated: also return the rotated q and k (what the backward reads).

    Returns:
        ``(out, lse, q_rot, k_rot)``: out ``(B, S, H, D)`` contiguous in q's dtype, lse
        ``(B, H, S)`` float32 (natural log), q_rot/k_rot ``(B, S, H, D)`` contiguous when
        ``save_rotated`` and geometry is given, else empty ``(0,)`` tensors.
    """
    B, S, H, D = q.shape
    q, k, v = _unit_last(q), _unit_last(k), _unit_last(v)
    out = torch.empty((B, S, H, D), dtype=q.dtype, device=q.device)
    lse = torch.empty((B, H, S), dtype=torch.float32, device=q.device)
    d_pad = _d_pad(D)
    has_rope = rays is not None
    keep = has_rope and save_rotated
    if B * S * H == 0:
        q_rot = torch.empty((B, S, H, D) if keep else (0,), dtype=q.dtype, device=q.device)
        return out, lse, q_rot, torch.empty_like(q_rot)
    # Wide heads: q arrives rotated like k, and the kernel runs as plain attention.
    in_kernel_rope = has_rope and d_pad <= _ROPE_IN_KERNEL_MAX_D_PAD
    store_q_rot = keep and in_kernel_rope
    q_rot = torch.empty((B, S, H, D) if store_q_rot else (0,), dtype=q.dtype, device=q.device)
    with device_guard(q):
        q_in, k_in = q, k
        if in_kernel_rope:
            k_in = geo_rope_forward(k, None, rays, pose, ray_freqs, pose_freqs, num_views,
                                    interleaved, False)[0]
        elif has_rope:
            q_in, k_in = geo_rope_forward(q, k, rays, pose, ray_freqs, pose_freqs, num_views,
                                          interleaved, False)
            if keep:
                q_rot = q_in
        tma = _use_tma(q_in, k_in, v, in_kernel_rope)
        kernel, meta = _kernel("fwd_tma" if tma else "fwd")
        if tma:
            # One descriptor per argument (q, k, v may be one tensor, with boxes of their own);
            # out stands in for q_rot when that is not stored.
            o_desc = _descriptor(out)
            tokens = (_descriptor(q_in), _descriptor(k_in), _descriptor(v), o_desc,
                      _descriptor(q_rot) if store_q_rot else o_desc)
            if meta:  # a fixed config: no autotuner runs the pre-hook
                _fwd_tma_pre_hook({**dict(zip(_FWD_TMA_ROWS, tokens, strict=True)), **meta,
                                   "D_PAD": d_pad})
        else:
            tokens = (q_in, k_in, v, out, q_rot if store_q_rot else out)
        geo = (rays, pose, ray_freqs, pose_freqs) if in_kernel_rope else (None,) * 4
        geo_ptrs, geo_strides = _geometry_args(*geo, q)
        grid = lambda m: (triton.cdiv(S, m["BLOCK_M"]), H, B)  # noqa: E731
        kernel[grid](
            *tokens, lse, *geo_ptrs,
            S, S // num_views,
            q_in.stride(0), q_in.stride(1), q_in.stride(2),
            k_in.stride(0), k_in.stride(1), k_in.stride(2),
            v.stride(0), v.stride(1), v.stride(2),
            out.stride(0), out.stride(1), out.stride(2),
            *geo_strides,
            abs(softmax_scale) * _LOG2E, -1.0 if softmax_scale < 0 else 1.0,
            HEAD_DIM=D, D_PAD=d_pad, HAS_ROPE=in_kernel_rope, INTERLEAVED=interleaved,
            SAVE_Q_ROT=store_q_rot, DOT_PRECISION="ieee" if q.dtype == torch.float32 else "tf32",
            USE_TMA=tma, **meta,
        )
    k_rot = k_in if keep else torch.empty((0,), dtype=q.dtype, device=q.device)
    return out, lse, q_rot, k_rot


def attention_backward(dout, dlse, q_rot, k_rot, v, out, lse, rays, pose, ray_freqs,
                       pose_freqs, num_views: int, interleaved: bool, softmax_scale: float):
    """Backward launches (preprocess, dK/dV, dQ): no autograd.

    Args:
        dout: ``(B, S, H, D)`` gradient of out. dlse: ``(B, H, S)`` gradient of lse, or None.
        q_rot, k_rot: the rotated q and k (``attention_forward(save_rotated=True)``; q and k
            themselves for plain attention). v, out: as in the forward. lse: ``(B, H, S)``.
        rays, pose, ray_freqs, pose_freqs, num_views, interleaved, softmax_scale: as forward.

    Returns:
        ``(dq, dk, dv)``, contiguous ``(B, S, H, D)`` in the tokens' dtype (gradients with
        respect to the unrotated q and k).
    """
    B, S, H, D = q_rot.shape
    dq = torch.empty((B, S, H, D), dtype=q_rot.dtype, device=q_rot.device)
    dk = torch.empty_like(dq)
    dv = torch.empty_like(dq)
    if B * S * H == 0:
        return dq, dk, dv
    dout, q_rot, k_rot, v = _unit_last(dout), _unit_last(q_rot), _unit_last(k_rot), _unit_last(v)
    d_pad = _d_pad(D)
    has_rope = rays is not None
    delta = torch.empty((B, H, S), dtype=torch.float32, device=q_rot.device)
    if dlse is not None:
        dlse = dlse.to(torch.float32).contiguous()
    geo_ptrs, geo_strides = _geometry_args(rays, pose, ray_freqs, pose_freqs, q_rot)
    common = dict(HEAD_DIM=D, D_PAD=d_pad, HAS_ROPE=has_rope, INTERLEAVED=interleaved,
                  DOT_PRECISION="ieee" if q_rot.dtype == torch.float32 else "tf32")
    strides = (q_rot.stride(0), q_rot.stride(1), q_rot.stride(2),
               k_rot.stride(0), k_rot.stride(1), k_rot.stride(2),
               v.stride(0), v.stride(1), v.stride(2),
               dout.stride(0), dout.stride(1), dout.stride(2),
               dq.stride(0), dq.stride(1), dq.stride(2))
    scales = (softmax_scale * _LOG2E, softmax_scale)
    with device_guard(q_rot):
        pre_block = 32 if d_pad > 128 else 64
        _bwd_preprocess_kernel[(triton.cdiv(S, pre_block), H, B)](
            out, dout, dlse if dlse is not None else delta, delta, S,
            out.stride(0), out.stride(1), out.stride(2),
            dout.stride(0), dout.stride(1), dout.stride(2),
            HEAD_DIM=D, D_PAD=d_pad, BLOCK_M=pre_block, HAS_DLSE=dlse is not None,
            num_warps=4,
        )
        kernel, meta = _kernel("dkdv")
        kernel[lambda m: (triton.cdiv(S, m["BLOCK_N"]), H, B)](
            q_rot, k_rot, v, dout, lse, delta, dk, dv, *geo_ptrs, S, S // num_views,
            *strides, *geo_strides, *scales, **common, **meta,
        )
        kernel, meta = _kernel("dq")
        kernel[lambda m: (triton.cdiv(S, m["BLOCK_M"]), H, B)](
            q_rot, k_rot, v, dout, lse, delta, dq, *geo_ptrs, S, S // num_views,
            *strides, *geo_strides, *scales, **common, **meta,
        )
    return dq, dk, dv


# ----------------------------------------------------------------------------------------------
# Custom ops (opaque to torch.compile) and autograd
# ----------------------------------------------------------------------------------------------
@torch.library.custom_op("paiworld::cross_view_attention_triton", mutates_args=())
def _attention_op(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                  rays: Optional[torch.Tensor], pose: Optional[torch.Tensor],
                  ray_freqs: Optional[torch.Tensor], pose_freqs: Optional[torch.Tensor],
                  num_views: int, interleaved: bool, softmax_scale: float,
                  save_rotated: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor,
                                               torch.Tensor]:
    """``(out, lse, q_rot, k_rot)``; see ``attention_forward``."""
    return attention_forward(q, k, v, rays, pose, ray_freqs, pose_freqs, num_views, interleaved,
                             softmax_scale, save_rotated)


@_attention_op.register_fake
def _attention_fake(q, k, v, rays, pose, ray_freqs, pose_freqs, num_views, interleaved,
                    softmax_scale, save_rotated):
    B, S, H, D = q.shape
    rot_shape = (B, S, H, D) if (save_rotated and rays is not None) else (0,)
    return (q.new_empty((B, S, H, D)), q.new_empty((B, H, S), dtype=torch.float32),
            q.new_empty(rot_shape), q.new_empty(rot_shape))


@torch.library.custom_op("paiworld::cross_view_attention_triton_backward", mutates_args=())
def _attention_backward_op(dout: torch.Tensor, dlse: Optional[torch.Tensor],
                           q_rot: torch.Tensor, k_rot: torch.Tensor, v: torch.Tensor,
                           out: torch.Tensor, lse: torch.Tensor, rays: Optional[torch.Tensor],
                           pose: Optional[torch.Tensor], ray_freqs: Optional[torch.Tensor],
                           pose_freqs: Optional[torch.Tensor], num_views: int,
                           interleaved: bool, softmax_scale: float
                           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(dq, dk, dv)``; see ``attention_backward``."""
    return attention_backward(dout, dlse, q_rot, k_rot, v, out, lse, rays, pose, ray_freqs,
                              pose_freqs, num_views, interleaved, softmax_scale)


@_attention_backward_op.register_fake
def _attention_backward_fake(dout, dlse, q_rot, k_rot, v, out, lse, rays, pose, ray_freqs,
                             pose_freqs, num_views, interleaved, softmax_scale):
    shape = tuple(q_rot.shape)
    return q_rot.new_empty(shape), q_rot.new_empty(shape), q_rot.new_empty(shape)


def _setup_context(ctx, inputs, output):
    q, k, v, rays, pose, ray_freqs, pose_freqs, num_views, interleaved, softmax_scale, \
        save_rotated = inputs
    out, lse, q_rot, k_rot = output
    # Unused outputs (lse, q_rot, k_rot) get grad None rather than materialised zeros.
    ctx.set_materialize_grads(False)
    ctx.has_rotated = rays is None or save_rotated
    if rays is None:
        q_rot, k_rot = q, k
    ctx.save_for_backward(q_rot, k_rot, v, out, lse, rays, pose, ray_freqs, pose_freqs)
    ctx.num_views, ctx.interleaved, ctx.softmax_scale = num_views, interleaved, softmax_scale


def _backward(ctx, dout, dlse, _dq_rot, _dk_rot):
    if not ctx.has_rotated:
        raise RuntimeError("paiworld::cross_view_attention_triton ran with save_rotated=False, "
                           "so it kept no rotated q/k to differentiate through; call it with "
                           "save_rotated=True (cross_view_attention does when grads are needed)")
    q_rot, k_rot, v, out, lse, rays, pose, ray_freqs, pose_freqs = ctx.saved_tensors
    if dout is None:
        dout = torch.zeros_like(out)
    dq, dk, dv = _attention_backward_op(dout, dlse, q_rot, k_rot, v, out, lse, rays, pose,
                                        ray_freqs, pose_freqs, ctx.num_views, ctx.interleaved,
                                        ctx.softmax_scale)
    return dq, dk, dv, None, None, None, None, None, None, None, None


_attention_op.register_autograd(_backward, setup_context=_setup_context)


# ----------------------------------------------------------------------------------------------
# Public API (signature of paiworld.reference.cross_view_attention)
# ----------------------------------------------------------------------------------------------
def cross_view_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    *,
    num_views: int,
    rays: torch.Tensor | None = None,
    pose: torch.Tensor | None = None,
    ray_freqs: torch.Tensor | None = None,
    pose_freqs: torch.Tensor | None = None,
    interleaved: bool = True,
    softmax_scale: float | None = None,
    return_lse: bool = False,
):
    """Joint attention of all views of a frame with Geo-RoPE folded in (fused Triton kernels).

    Args:
        q, k, v: ``(B, S, H, D)`` float16/bfloat16/float32 (float64 raises TypeError), one
            dtype, any strides (e.g. slices of a packed qkv), ``S = num_views * L`` (any S),
            ``D % 4 == 0``, ``D <= 256``.
        num_views: ``V``.
        rays ``(B, S, 3)``, pose ``(B, V, 12)``, ray_freqs/pose_freqs ``(D/4,)`` (float32/64),
            or all None for plain attention.
        interleaved: Geo-RoPE pair layout (``(2p, 2p+1)`` if True, else rotate-half).
        softmax_scale: defaults to ``1/sqrt(D)``.
        return_lse: also return the log-sum-exp.

    Returns:
        ``out (B, S, H, D)`` in q's dtype; with ``return_lse`` also ``lse (B, H, S)`` float32,
        natural log (differentiable too). Gradients flow to q, k and v; the geometry gets none.
    """
    if q.dtype not in _TRITON_TOKEN_DTYPES:
        raise TypeError(f"q: the triton backend of cross_view_attention takes float16, bfloat16 "
                        f"or float32 tokens, got {q.dtype}; use backend='reference' for float64")
    scale = 1.0 / math.sqrt(q.shape[-1]) if softmax_scale is None else float(softmax_scale)
    save = (rays is not None and torch.is_grad_enabled()
            and (q.requires_grad or k.requires_grad or v.requires_grad))
    out, lse, _, _ = _attention_op(q, k, v, rays, pose, ray_freqs, pose_freqs, num_views,
                                   interleaved, scale, save)
    return (out, lse) if return_lse else out


def auto_backend(shape, dtype: torch.dtype, *, has_geometry: bool, return_lse: bool) -> str:
    """The faster CUDA backend of cross_view_attention for a problem: "triton" or "sdpa".

    Rule: ``"triton"`` (the fused kernels) when ``return_lse`` (SDPA offers no lse) or for
    16-bit heads of at most 32 channels, else ``"sdpa"`` (Triton Geo-RoPE of q and k, then
    ``scaled_dot_product_attention``, which picks cuDNN with torch 2.11). Measured in
    ``benchmarks/bench_cross_view_attention.py``, bf16, S 3600 (three views of 1200 tokens)
    unless noted, fused Geo-RoPE kernel vs ``backend="sdpa"`` with Geo-RoPE, ms fwd / fwd+bwd:

        H200, 2026-12-20:  B 8,  H 40, D 32    2.12 /  7.36   vs  2.70 /  9.12
                           B 4,  H 16, D 256   1.83 / 14.33   vs  1.62 /  8.39
                           (q rotated first, ``_ROPE_IN_KERNEL_MAX_D_PAD``; 4.28 / 16.90
                           with the rotation in the prologue)
        H200, 2026-12-19:  B 8,  H 40, D 128   5.54 / 20.06   vs  4.25 / 15.39
                           B 16, H 16, D 64, S 3072   1.74 / 6.36   vs  1.44 / 5.27

    Without geometry the same holds against SDPA cuDNN alone (D 32: 1.94 / 6.52 vs 2.61 /
    8.94 ms; D 128: 4.66 / 18.79 vs 4.03 / 14.95). Heads under 32 channels take the fused
    kernel too (not timed: the narrower the head, the more memory-bound attention is, which
    the fused kernel's single pass favours). float32 tokens go to SDPA (the fused kernel's
    float32 path uses exact FMA dots and is not tuned). On the H100 (2026-12-14, an older
    kernel) the SDPA route won at D 64, 128 and 256 too, all but the fwd+bwd of B 32, S 113,
    D 64 (1.94 vs 2.11 ms); D 32 was not timed there.

    Args:
        shape: ``(B, S, H, D)`` of q. dtype: the token dtype.
        has_geometry: Geo-RoPE is applied. return_lse: the caller wants the log-sum-exp.

    Returns:
        ``"triton"`` or ``"sdpa"``; ``"reference"`` for float64 tokens with ``return_lse``
        (neither fast backend offers that).
    """
    if return_lse:
        return "reference" if dtype == torch.float64 else "triton"
    if dtype in (torch.float16, torch.bfloat16) and shape[-1] <= _FUSED_MAX_HEAD_DIM:
        return "triton"
    return "sdpa"
