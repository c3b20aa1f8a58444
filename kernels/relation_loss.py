"""Fused anchor-sampled relation loss (Latent 3D-REPA): Triton forward and backward.

Math, per group ``g`` (rows ``i < M``, anchor slots ``a < K``, anchor row ``r_a = anchors[g, a]``)::

    n_i = max(|f_i|, 1e-12),  u_i = f_i / n_i             (model; teacher m_i, v_i likewise)
    S_f[i, a] = u_i . u_{r_a},   S_t[i, a] = v_i . v_{r_a},   d = S_f - S_t
    loss = sum_{g,i,a} l(d) / (G M K),   l = SmoothL1_beta,   h = l'(d)

Backward, with ``c = dloss / (G M K)``::

    dL/du_i        = c sum_a h[i,a] u_{r_a}                     row share (every row)
    dL/du_{r_a}   += c sum_i h[i,a] u_i                          anchor share (every slot a)
    dL/df_i        = (dL/du_i - [|f_i| >= eps] (dL/du_i . u_i) u_i) / n_i
    dL/du_i . u_i  = c D_i,  D_i = sum_a h[i,a] S_f[i,a]         (row share)
                   = c E_a,  E_a = sum_i h[i,a] S_f[i,a]         (anchor share of slot a)

Cosine tiles are matrix products of the raw features (``tl.dot``: tensor cores for 16-bit inputs,
IEEE fp32 for fp32; fp32 accumulation) scaled by the row norms afterwards.  Neither the
``(G, M, K)`` relation matrices nor their difference or gradient are ever held in memory:

* forward: a program owns a block of rows and loops over all anchors, summing SmoothL1 of its
  tiles (the teacher tile is folded into the model one, so a single fp32 tile is live); one
  more program adds the per-program sums in a fixed order.
* backward: the rows are cut into chunks whose ``h`` fits a small fixed workspace
  (``_H_WORKSPACE``, 2.5 MiB on GPU: an ``R x K`` slab with ``R << M``).  Per chunk, one kernel
  recomputes the cosine tiles and writes ``h`` (in ``f_model``'s dtype, the precision the
  tensor-core products read it in) with the tiles' partial ``D`` / ``E`` sums; a second kernel
  runs two kinds of programs: *row programs* write the chunk rows' row share into the gradient,
  *anchor programs* add ``sum_i h[i,a] u_i`` over the chunk into an fp32 ``(K, C1)``
  accumulator of the group (chunks follow each other in stream order).  After a group's last
  chunk a third kernel adds each distinct anchor row's share to its gradient row once,
  counting repeated slots.  Storing a bounded slab of ``h`` instead of recomputing the tiles:
  the output accumulators are ``(rows, C1)`` or ``(anchors, C1)`` wide, and on sm_90 Triton
  spills registers beyond ~256 output channels per 64-row program (ptxas), so recomputing would
  redo every cosine tile ``C1 / 256`` times in each half of the backward (~3x the FLOPs at
  C1 = 1024, in L2-bound tiles).  The radial sums ``D``, ``E`` come from the very ``h`` of the
  tangential ones, so the two cancel exactly where they must (an anchor's self-pair, whose sign
  is arbitrary for beta = 0).

Every reduction runs in a fixed order with no float atomics: loss and gradient are bitwise
reproducible.  FLOPs: forward ``2MK(C1+C2)G``; backward the same again plus ``4MKC1G``.  Extra
memory besides the gradient: row norms ``2GM`` fp32, the ``h`` slab, the fp32 ``(K, C1)``
accumulator of the groups in a chunk and ``O((R + K) K / 64)`` partials.  Channel widths only
change loop trip counts: ``C2 = 3072`` (DA3-Giant's concatenated teacher features) takes 48
steps of 64 channels per cosine tile instead of 16, any ``C1`` is covered in output blocks, so
registers do not grow with ``C``; ``K`` is looped over in blocks (a larger ``K`` only shortens
the backward's chunks).
"""
from __future__ import annotations

import contextlib
import functools

import torch
import triton
import triton.language as tl

from ._interpreter import patch_interpreter_loops

from paiworld.reference.relation_loss import NORM_EPS

__all__ = ["relation_loss"]

_EPS = tl.constexpr(NORM_EPS)


# ----------------------------------------------------------------------------------------------
# Triton kernels
# ----------------------------------------------------------------------------------------------
@triton.jit
def _clamp_norm(n):
    # max(n, eps), written so that a NaN norm stays NaN (tl.maximum may drop it).
    return tl.where(n < _EPS, _EPS, n)


@triton.jit
def _smooth_l1(d, beta, half_inv_beta):
    # l(d) = 0.5 d^2 / beta if |d| < beta else |d| - 0.5 beta  (beta = 0: |d|, never the quadratic)
    ad = tl.abs(d)
    return tl.where(ad < beta, half_inv_beta * d * d, ad - 0.5 * beta)


@triton.jit
def _smooth_l1_grad(d, beta, inv_beta):
    # l'(d) = sign(d) outside [-beta, beta], d / beta inside (inv_beta = 0 for beta = 0, so
    # l'(0) = 0 as for L1); NaN stays NaN through the last branch.
    return tl.where(d > beta, 1.0, tl.where(d < -beta, -1.0, d * inv_beta))


@triton.jit
def _rows_dot(acc, base_ptr, x_rows, x_ok, y_rows, y_ok, C, stride_m, stride_c,
              BLOCK_C: tl.constexpr, NUM_STAGES: tl.constexpr, PRECISION: tl.constexpr):
    """``acc[x, y] += <row x_rows[x], row y_rows[y]>`` of one group's ``(M, C)`` features, in
    chunks of ``BLOCK_C`` channels (registers bounded for any C); fp32 accumulation."""
    offs_c = tl.arange(0, BLOCK_C)
    x_base = base_ptr + x_rows[:, None] * stride_m
    y_base = base_ptr + y_rows[None, :] * stride_m
    for c0 in tl.range(0, C, BLOCK_C, num_stages=NUM_STAGES):
        cc = c0 + offs_c
        c_ok = cc < C
        a = tl.load(x_base + cc[None, :] * stride_c, mask=x_ok[:, None] & c_ok[None, :], other=0.0)
        b = tl.load(y_base + cc[:, None] * stride_c, mask=c_ok[:, None] & y_ok[None, :], other=0.0)
        acc = tl.dot(a, b, acc, input_precision=PRECISION)
    return acc


@triton.jit
def _row_sum_squares(row_ptrs, row_ok, offs_c, C, stride_c, BLOCK_M: tl.constexpr,
                     BLOCK_C: tl.constexpr):
    """``sum_c x[m, c]^2`` in float32 over ``C`` channels read ``BLOCK_C`` at a time, ``[BLOCK_M]``.
    ``row_ptrs`` are ``[BLOCK_M, 1]`` row starts; masked rows and channels read as 0."""
    ss = tl.zeros([BLOCK_M], dtype=tl.float32)
    for c0 in range(0, C, BLOCK_C):
        cc = c0 + offs_c
        x = tl.load(row_ptrs + cc[None, :] * stride_c, mask=row_ok[:, None] & (cc < C)[None, :],
                    other=0.0).to(tl.float32)
        ss += tl.sum(x * x, axis=1)
    return ss


@triton.jit
def _row_norms_kernel(
    # pointers
    f_ptr, t_ptr, norm_f_ptr, norm_t_ptr,
    # sizes
    M, C1, C2,
    # strides
    stride_fg, stride_fm, stride_fc, stride_tg, stride_tm, stride_tc,
    # meta-parameters
    BLOCK_M: tl.constexpr,  # rows per program
    BLOCK_C: tl.constexpr,  # channels per load, bounds registers for any C
):
    """Unclamped L2 norms of every row of both feature tensors, ``(G, M)`` fp32 each."""
    g = tl.program_id(0).to(tl.int64)
    rows = tl.program_id(1) * BLOCK_M + tl.arange(0, BLOCK_M)
    row_ok = rows < M
    offs_c = tl.arange(0, BLOCK_C)
    f_rows = f_ptr + g * stride_fg + rows.to(tl.int64)[:, None] * stride_fm
    t_rows = t_ptr + g * stride_tg + rows.to(tl.int64)[:, None] * stride_tm
    ss_f = _row_sum_squares(f_rows, row_ok, offs_c, C1, stride_fc, BLOCK_M, BLOCK_C)
    ss_t = _row_sum_squares(t_rows, row_ok, offs_c, C2, stride_tc, BLOCK_M, BLOCK_C)
    tl.store(norm_f_ptr + g * M + rows, tl.sqrt(ss_f), mask=row_ok)
    tl.store(norm_t_ptr + g * M + rows, tl.sqrt(ss_t), mask=row_ok)


@triton.jit
def _relation_fwd_kernel(
    # pointers
    f_ptr, t_ptr, anchor_ptr,            # features (G, M, C1), (G, M, C2); anchors (G, K) int64
    norm_f_ptr, norm_t_ptr,              # unclamped row norms (G, M) fp32
    loss_part_ptr,                       # out: SmoothL1 sum per program (G * NMB,) fp32
    # sizes
    M, K, C1, C2,
    beta, half_inv_beta,                 # SmoothL1 threshold, 0.5 / beta (0 when beta = 0)
    # strides
    stride_fg, stride_fm, stride_fc, stride_tg, stride_tm, stride_tc, stride_ag, stride_ak,
    # meta-parameters
    BLOCK_M: tl.constexpr,      # rows per program
    BLOCK_K: tl.constexpr,      # anchors per relation tile
    BLOCK_C: tl.constexpr,      # channels per tl.dot step
    NUM_STAGES: tl.constexpr,   # software-pipelining depth of the channel loops
    PRECISION_F: tl.constexpr,  # tl.dot input precision per side ("ieee" keeps fp32 exact)
    PRECISION_T: tl.constexpr,
):
    """One (group, row block) against all K anchors: the sum of l(S_f - S_t) over the tile."""
    g = tl.program_id(0).to(tl.int64)
    mb = tl.program_id(1)
    rows = mb * BLOCK_M + tl.arange(0, BLOCK_M)
    row_ok = rows < M
    rows = rows.to(tl.int64)
    f_g = f_ptr + g * stride_fg
    t_g = t_ptr + g * stride_tg
    nc_f_x = _clamp_norm(tl.load(norm_f_ptr + g * M + rows, mask=row_ok, other=1.0))
    rn_t_x = 1.0 / _clamp_norm(tl.load(norm_t_ptr + g * M + rows, mask=row_ok, other=1.0))
    rn_f_x = 1.0 / nc_f_x
    loss_rows = tl.zeros([BLOCK_M], dtype=tl.float32)
    for k0 in range(0, K, BLOCK_K):
        slots = k0 + tl.arange(0, BLOCK_K)
        slot_ok = slots < K
        a_rows = tl.load(anchor_ptr + g * stride_ag + slots * stride_ak, mask=slot_ok, other=0)
        nc_f_y = _clamp_norm(tl.load(norm_f_ptr + g * M + a_rows, mask=slot_ok, other=1.0))
        rn_t_y = 1.0 / _clamp_norm(tl.load(norm_t_ptr + g * M + a_rows, mask=slot_ok, other=1.0))
        # acc <- -S_t n^f_x n^f_y, then += <f_x, f_y>, so acc / (n^f_x n^f_y) = S_f - S_t:
        # the teacher tile folds into the model one and a single fp32 tile stays live.
        acc = _rows_dot(tl.zeros([BLOCK_M, BLOCK_K], dtype=tl.float32), t_g, rows, row_ok,
                        a_rows, slot_ok, C2, stride_tm, stride_tc, BLOCK_C, NUM_STAGES, PRECISION_T)
        acc = -acc * ((nc_f_x * rn_t_x)[:, None] * (nc_f_y * rn_t_y)[None, :])
        acc = _rows_dot(acc, f_g, rows, row_ok, a_rows, slot_ok, C1, stride_fm, stride_fc,
                        BLOCK_C, NUM_STAGES, PRECISION_F)
        d = acc * (rn_f_x[:, None] * (1.0 / nc_f_y)[None, :])
        ok = row_ok[:, None] & slot_ok[None, :]
        loss_rows += tl.sum(tl.where(ok, _smooth_l1(d, beta, half_inv_beta), 0.0), axis=1)
    tl.store(loss_part_ptr + g * tl.num_programs(1) + mb, tl.sum(loss_rows, axis=0))


@triton.jit
def _sum_kernel(
    # pointers
    part_ptr, out_ptr,
    # sizes
    n, count,               # number of partials; the mean's denominator G * M * K
    # meta-parameters
    BLOCK: tl.constexpr,    # partials added per step (fixed order: bitwise reproducible)
):
    """``out = sum(part[:n]) / count`` in one program, in a fixed order."""
    total = tl.zeros([BLOCK], dtype=tl.float32)
    for p0 in range(0, n, BLOCK):
        offs = p0 + tl.arange(0, BLOCK)
        total += tl.load(part_ptr + offs, mask=offs < n, other=0.0)
    tl.store(out_ptr, tl.sum(total, axis=0) / count)


# Chunk coordinates change from launch to launch: keep them out of the specialisation key.
@triton.jit(do_not_specialize=["g0", "r0", "r1"])
def _grad_terms_kernel(
    # pointers
    f_ptr, t_ptr, anchor_ptr,            # features (G, M, C1), (G, M, C2); anchors (G, K) int64
    norm_f_ptr, norm_t_ptr,              # unclamped row norms (G, M) fp32
    h_ptr,                               # out: h (G_c, R_pad, K) of the chunk, f_model's dtype
    radial_row_ptr, radial_slot_ptr,     # out: D partials (G_c, NKB, R_pad), E (G_c, NMB, K)
    # sizes
    M, K, C1, C2,
    g0, r0, r1, R_pad,                   # chunk: groups g0 + [0, G_c), rows [r0, r1) of each
    beta, inv_beta,                      # SmoothL1 threshold, 1 / beta (0 when beta = 0)
    # strides
    stride_fg, stride_fm, stride_fc, stride_tg, stride_tm, stride_tc, stride_ag, stride_ak,
    # meta-parameters
    BLOCK_M: tl.constexpr,      # rows per tile
    BLOCK_K: tl.constexpr,      # anchors per tile
    BLOCK_C: tl.constexpr,      # channels per tl.dot step
    NUM_STAGES: tl.constexpr,   # software-pipelining depth of the channel loops
    PRECISION_F: tl.constexpr,  # tl.dot input precision per side ("ieee" keeps fp32 exact)
    PRECISION_T: tl.constexpr,
):
    """One (group, row block, anchor block) tile of a chunk: ``h = l'(S_f - S_t)`` (zero outside
    the chunk), and the tile's row sums and column sums of ``h * S_f`` (partials of D and E, so
    the radial terms use exactly the ``h`` of the tangential ones)."""
    gc = tl.program_id(0)
    mb = tl.program_id(1)
    kb = tl.program_id(2)
    g = (g0 + gc).to(tl.int64)
    local = mb * BLOCK_M + tl.arange(0, BLOCK_M)
    rows = (r0 + local).to(tl.int64)
    row_ok = rows < r1
    slots = kb * BLOCK_K + tl.arange(0, BLOCK_K)
    slot_ok = slots < K
    a_rows = tl.load(anchor_ptr + g * stride_ag + slots * stride_ak, mask=slot_ok, other=0)
    f_g = f_ptr + g * stride_fg
    t_g = t_ptr + g * stride_tg
    rn_f_x = 1.0 / _clamp_norm(tl.load(norm_f_ptr + g * M + rows, mask=row_ok, other=1.0))
    rn_t_x = 1.0 / _clamp_norm(tl.load(norm_t_ptr + g * M + rows, mask=row_ok, other=1.0))
    rn_f_y = 1.0 / _clamp_norm(tl.load(norm_f_ptr + g * M + a_rows, mask=slot_ok, other=1.0))
    rn_t_y = 1.0 / _clamp_norm(tl.load(norm_t_ptr + g * M + a_rows, mask=slot_ok, other=1.0))
    s_f = _rows_dot(tl.zeros([BLOCK_M, BLOCK_K], dtype=tl.float32), f_g, rows, row_ok,
                    a_rows, slot_ok, C1, stride_fm, stride_fc, BLOCK_C, NUM_STAGES, PRECISION_F)
    s_f = s_f * (rn_f_x[:, None] * rn_f_y[None, :])
    s_t = _rows_dot(tl.zeros([BLOCK_M, BLOCK_K], dtype=tl.float32), t_g, rows, row_ok,
                    a_rows, slot_ok, C2, stride_tm, stride_tc, BLOCK_C, NUM_STAGES, PRECISION_T)
    s_t = s_t * (rn_t_x[:, None] * rn_t_y[None, :])
    ok = row_ok[:, None] & slot_ok[None, :]
    h = tl.where(ok, _smooth_l1_grad(s_f - s_t, beta, inv_beta), 0.0)
    h_rows = h_ptr + (gc * R_pad + local).to(tl.int64)[:, None] * K
    tl.store(h_rows + slots[None, :], h.to(h_ptr.dtype.element_ty), mask=slot_ok[None, :])
    hs = h * s_f
    tl.store(radial_row_ptr + (gc * tl.num_programs(2) + kb) * R_pad + local, tl.sum(hs, axis=1))
    tl.store(radial_slot_ptr + (gc * tl.num_programs(1) + mb) * K + slots, tl.sum(hs, axis=0),
             mask=slot_ok)


@triton.jit
def _chunk_product(acc, h_tile, f_ptr_rows, col_offs, o_ok, part_ok, rn_part,
                   SCALE_PART_ROWS: tl.constexpr, PRECISION: tl.constexpr):
    """``acc += h_tile @ (f_part / n_part)`` for one step of partners (anchors or rows):
    ``h_tile`` is (owned, partners), ``f_ptr_rows`` points at the partners' rows (one per row,
    ``[:, None]``) and ``col_offs`` are the output channels' element offsets."""
    f_part = tl.load(f_ptr_rows + col_offs[None, :], mask=part_ok[:, None] & o_ok[None, :],
                     other=0.0)
    if SCALE_PART_ROWS:
        # fp16: normalise the rows themselves (h / n can overflow fp16's 5-bit exponent).
        u = (f_part.to(tl.float32) * rn_part[:, None]).to(f_part.dtype)
        return tl.dot(h_tile, u, acc, input_precision=PRECISION)
    # sum_p h u_p = sum_p (h / n_p) f_p: scale h's columns and feed the rows as loaded.
    scaled = (h_tile.to(tl.float32) * rn_part[None, :]).to(f_part.dtype)
    return tl.dot(scaled, f_part, acc, input_precision=PRECISION)


@triton.jit
def _anchor_program(
    f_g, norm_f_g, h_g, radial_slot_g, acc_g, radial_acc_g,
    K, C1, r0, r1, num_row_tiles, accumulate, xb, ob, stride_fm, stride_fc,
    BLOCK_A: tl.constexpr, BLOCK_O: tl.constexpr, BLOCK_P: tl.constexpr,
    NUM_STAGES: tl.constexpr, PRECISION: tl.constexpr, SCALE_PART_ROWS: tl.constexpr,
):
    """``A[a] (+)= sum_i h[i,a] u_i`` over the chunk's rows for ``BLOCK_A`` slots and
    ``BLOCK_O`` channels; channel block 0 also adds the chunk's ``E`` partials."""
    slots = xb * BLOCK_A + tl.arange(0, BLOCK_A)
    slot_ok = slots < K
    offs_o = ob * BLOCK_O + tl.arange(0, BLOCK_O)
    o_ok = offs_o < C1
    acc_ptrs = acc_g + slots.to(tl.int64)[:, None] * C1 + offs_o[None, :]
    acc_mask = slot_ok[:, None] & o_ok[None, :]
    acc = tl.load(acc_ptrs, mask=acc_mask & (accumulate != 0), other=0.0)
    for p0 in tl.range(0, r1 - r0, BLOCK_P, num_stages=NUM_STAGES):
        local = p0 + tl.arange(0, BLOCK_P)
        rows = (r0 + local).to(tl.int64)
        row_ok = rows < r1
        h_t = tl.load(h_g + local.to(tl.int64)[None, :] * K + slots[:, None],
                      mask=slot_ok[:, None] & row_ok[None, :], other=0.0)
        rn = 1.0 / _clamp_norm(tl.load(norm_f_g + rows, mask=row_ok, other=1.0))
        acc = _chunk_product(acc, h_t, f_g + rows[:, None] * stride_fm, offs_o * stride_fc, o_ok,
                             row_ok, rn, SCALE_PART_ROWS, PRECISION)
    tl.store(acc_ptrs, acc, mask=acc_mask)
    if ob == 0:
        e = tl.load(radial_acc_g + slots, mask=slot_ok & (accumulate != 0), other=0.0)
        for mb in range(0, num_row_tiles):
            e += tl.load(radial_slot_g + mb * K + slots, mask=slot_ok, other=0.0)
        tl.store(radial_acc_g + slots, e, mask=slot_ok)


@triton.jit
def _row_program(
    grad_loss_ptr, f_g, anchor_g, norm_f_g, h_g, radial_row_g, grad_g,
    K, C1, r0, r1, R_pad, num_anchor_tiles, count, xb, ob, stride_fm, stride_fc, stride_ak,
    BLOCK_R: tl.constexpr, BLOCK_O: tl.constexpr, BLOCK_P: tl.constexpr,
    NUM_STAGES: tl.constexpr, PRECISION: tl.constexpr, SCALE_PART_ROWS: tl.constexpr,
):
    """``grad_i = c / n_i (sum_a h[i,a] u_{r_a} - [|f_i| >= eps] D_i u_i)`` for ``BLOCK_R``
    rows of the chunk and ``BLOCK_O`` channels (the row share; anchor shares come later)."""
    local = xb * BLOCK_R + tl.arange(0, BLOCK_R)
    rows = (r0 + local).to(tl.int64)
    row_ok = rows < r1
    offs_o = ob * BLOCK_O + tl.arange(0, BLOCK_O)
    o_ok = offs_o < C1
    h_rows = h_g + local.to(tl.int64)[:, None] * K
    acc = tl.zeros([BLOCK_R, BLOCK_O], dtype=tl.float32)
    for p0 in tl.range(0, K, BLOCK_P, num_stages=NUM_STAGES):
        slots = p0 + tl.arange(0, BLOCK_P)
        slot_ok = slots < K
        a_rows = tl.load(anchor_g + slots * stride_ak, mask=slot_ok, other=0)
        h_t = tl.load(h_rows + slots[None, :], mask=row_ok[:, None] & slot_ok[None, :], other=0.0)
        rn = 1.0 / _clamp_norm(tl.load(norm_f_g + a_rows, mask=slot_ok, other=1.0))
        acc = _chunk_product(acc, h_t, f_g + a_rows[:, None] * stride_fm, offs_o * stride_fc,
                             o_ok, slot_ok, rn, SCALE_PART_ROWS, PRECISION)
    radial = tl.zeros([BLOCK_R], dtype=tl.float32)
    for kb in range(0, num_anchor_tiles):
        radial += tl.load(radial_row_g + kb * R_pad + local, mask=local < R_pad, other=0.0)
    n_x = tl.load(norm_f_g + rows, mask=row_ok, other=1.0)
    rn_x = 1.0 / _clamp_norm(n_x)
    radial = tl.where(n_x >= _EPS, radial, 0.0)  # below eps F.normalize is just f / eps
    f_x = tl.load(f_g + rows[:, None] * stride_fm + offs_o[None, :] * stride_fc,
                  mask=row_ok[:, None] & o_ok[None, :], other=0.0).to(tl.float32)
    scale = tl.load(grad_loss_ptr) / count
    out = (acc - (radial * rn_x)[:, None] * f_x) * (scale * rn_x)[:, None]
    tl.store(grad_g + rows[:, None] * C1 + offs_o[None, :], out.to(grad_g.dtype.element_ty),
             mask=row_ok[:, None] & o_ok[None, :])


@triton.jit(do_not_specialize=["g0", "r0", "r1", "accumulate", "num_anchor_programs"])
def _grad_gemm_kernel(
    # pointers
    grad_loss_ptr,                       # 0-d fp32 upstream gradient
    f_ptr, anchor_ptr, norm_f_ptr,       # model features, anchors, model row norms
    h_ptr, radial_row_ptr, radial_slot_ptr,  # the chunk's h and D / E partials
    grad_ptr,                            # out: gradient (G, M, C1) contiguous
    anchor_acc_ptr, radial_acc_ptr,      # per-group sum_i h u_i (G_c, K, C1) and E (G_c, K), fp32
    # sizes
    M, K, C1,
    g0, r0, r1, R_pad,                   # the chunk, as in _grad_terms_kernel
    num_row_tiles, num_anchor_tiles,     # its tile counts there (D and E partials to add)
    accumulate,                          # 1: add to the accumulators (not the group's 1st chunk)
    count,                               # G * M * K
    num_anchor_programs,                 # programs [0, num_anchor_programs) are anchor programs
    # strides
    stride_fg, stride_fm, stride_fc, stride_ag, stride_ak,
    # meta-parameters
    BLOCK_R: tl.constexpr,      # rows per row program
    BLOCK_A: tl.constexpr,      # anchor slots per anchor program
    BLOCK_O: tl.constexpr,      # output channels per program
    BLOCK_P: tl.constexpr,      # partners (anchors / rows) per tl.dot step
    NUM_STAGES: tl.constexpr,   # pipelining depth of the partner loops
    PRECISION: tl.constexpr,    # tl.dot input precision ("ieee" for fp32 inputs)
    SCALE_PART_ROWS: tl.constexpr,  # fp16: normalise partner rows instead of scaling h
):
    """Anchor programs ``(group, slot block, channel block)`` first, then row programs
    ``(group, row block, channel block)``; one launch keeps both kinds of work on the GPU."""
    pid = tl.program_id(0)
    num_ob = tl.cdiv(C1, BLOCK_O)
    if pid < num_anchor_programs:
        ob = pid % num_ob
        xb = (pid // num_ob) % tl.cdiv(K, BLOCK_A)
        gc = pid // num_ob // tl.cdiv(K, BLOCK_A)
        g = (g0 + gc).to(tl.int64)
        _anchor_program(f_ptr + g * stride_fg, norm_f_ptr + g * M,
                        h_ptr + gc.to(tl.int64) * R_pad * K,
                        radial_slot_ptr + gc.to(tl.int64) * num_row_tiles * K,
                        anchor_acc_ptr + gc.to(tl.int64) * K * C1, radial_acc_ptr + gc * K,
                        K, C1, r0, r1, num_row_tiles, accumulate, xb, ob, stride_fm, stride_fc,
                        BLOCK_A, BLOCK_O, BLOCK_P, NUM_STAGES, PRECISION, SCALE_PART_ROWS)
    else:
        q = pid - num_anchor_programs
        ob = q % num_ob
        xb = (q // num_ob) % tl.cdiv(R_pad, BLOCK_R)
        gc = q // num_ob // tl.cdiv(R_pad, BLOCK_R)
        g = (g0 + gc).to(tl.int64)
        _row_program(grad_loss_ptr, f_ptr + g * stride_fg, anchor_ptr + g * stride_ag,
                     norm_f_ptr + g * M, h_ptr + gc.to(tl.int64) * R_pad * K,
                     radial_row_ptr + gc.to(tl.int64) * num_anchor_tiles * R_pad,
                     grad_ptr + g * M * C1,
                     K, C1, r0, r1, R_pad, num_anchor_tiles, count, xb, ob,
                     stride_fm, stride_fc, stride_ak,
                     BLOCK_R, BLOCK_O, BLOCK_P, NUM_STAGES, PRECISION, SCALE_PART_ROWS)


@triton.jit(do_not_specialize=["g0"])
def _anchor_share_kernel(
    # pointers
    grad_loss_ptr, f_ptr, anchor_ptr, norm_f_ptr,
    anchor_acc_ptr, radial_acc_ptr,      # sum_i h u_i (G_c, K, C1) and E (G_c, K), fp32
    grad_ptr,                            # in/out: gradient (G, M, C1), row shares already in
    # sizes
    M, K, C1, g0,
    count,                               # G * M * K
    # strides
    stride_fg, stride_fm, stride_fc, stride_ag, stride_ak,
    # meta-parameters
    BLOCK_A: tl.constexpr,  # slots per program
    BLOCK_Y: tl.constexpr,  # slots compared per step when counting repeats
    BLOCK_O: tl.constexpr,  # channels per program
):
    """``grad[r] += count_r * c / n_r (A[a] - [|f_r| >= eps] E[a] u_r)`` for the first slot ``a``
    of every distinct anchor row ``r``: repeated slots have identical columns, so the first adds
    ``count`` times its share and the others nothing (one writer per row, no atomics)."""
    gc = tl.program_id(0)
    g = (g0 + gc).to(tl.int64)
    slots = tl.program_id(1) * BLOCK_A + tl.arange(0, BLOCK_A)
    slot_ok = slots < K
    x_rows = tl.load(anchor_ptr + g * stride_ag + slots * stride_ak, mask=slot_ok, other=-1)
    repeats = tl.zeros([BLOCK_A], dtype=tl.int32)
    earlier = tl.zeros([BLOCK_A], dtype=tl.int32)
    for y0 in range(0, K, BLOCK_Y):
        ys = y0 + tl.arange(0, BLOCK_Y)
        y_rows = tl.load(anchor_ptr + g * stride_ag + ys * stride_ak, mask=ys < K, other=-2)
        same = x_rows[:, None] == y_rows[None, :]
        repeats += tl.sum(same.to(tl.int32), axis=1)
        earlier += tl.sum((same & (ys[None, :] < slots[:, None])).to(tl.int32), axis=1)
    first = slot_ok & (earlier == 0)
    offs_o = tl.program_id(2) * BLOCK_O + tl.arange(0, BLOCK_O)
    mask = first[:, None] & (offs_o < C1)[None, :]
    acc = tl.load(anchor_acc_ptr + (gc * K + slots).to(tl.int64)[:, None] * C1 + offs_o[None, :],
                  mask=mask, other=0.0)
    n_r = tl.load(norm_f_ptr + g * M + x_rows, mask=first, other=1.0)
    rn_r = 1.0 / _clamp_norm(n_r)
    radial = tl.where(n_r >= _EPS, tl.load(radial_acc_ptr + gc * K + slots, mask=first, other=0.0),
                      0.0)
    f_r = tl.load(f_ptr + g * stride_fg + x_rows[:, None] * stride_fm + offs_o[None, :] * stride_fc,
                  mask=mask, other=0.0).to(tl.float32)
    scale = tl.load(grad_loss_ptr) / count
    weight = scale * repeats.to(tl.float32) * rn_r
    share = (acc - (radial * rn_r)[:, None] * f_r) * weight[:, None]
    dst = grad_ptr + (g * M + x_rows)[:, None] * C1 + offs_o[None, :]
    cur = tl.load(dst, mask=mask, other=0.0).to(tl.float32)
    tl.store(dst, (cur + share).to(grad_ptr.dtype.element_ty), mask=mask)


# ----------------------------------------------------------------------------------------------
# Launchers
# ----------------------------------------------------------------------------------------------
_FLOAT_DTYPES = (torch.float32, torch.float16, torch.bfloat16)


# Bytes of ``h`` one backward chunk may hold.  On GPU 2.5 MiB: at K = 512 that is 2560 rows,
# 160 relation tiles (1.2 waves on an H100), and with the fp32 (K, C1) accumulator the whole
# backward workspace stays under 10% of a (28800, 1024) bf16 f_model.  The interpreter uses a
# tiny one so the tests cover chunks inside a group as well as several groups per chunk.
_H_WORKSPACE = {"cuda": 5 << 19, "cpu": 8 << 10}


def _config(f_model: torch.Tensor, f_teacher: torch.Tensor) -> dict:
    """Tile sizes: one small config under the interpreter (tests cross every block border at
    small shapes); tensor-core tiles on GPU, chosen so ptxas reports no spills on sm_90 (fp32
    inputs run IEEE FMA dots and get narrower tiles)."""
    if f_model.device.type != "cuda":
        return dict(norm_m=32, norm_c=32, fwd_m=32, fwd_k=32, c=32, stages=1, fwd_warps=4,
                    terms_m=32, terms_k=32, terms_warps=4, gemm_r=32, gemm_a=32, gemm_o=32,
                    gemm_p=32, gemm_warps=4, share_a=32, share_o=32, sum_block=64)
    if torch.float32 in (f_model.dtype, f_teacher.dtype):
        return dict(norm_m=16, norm_c=256, fwd_m=64, fwd_k=64, c=32, stages=2, fwd_warps=4,
                    terms_m=64, terms_k=64, terms_warps=4, gemm_r=64, gemm_a=32, gemm_o=64,
                    gemm_p=32, gemm_warps=4, share_a=64, share_o=64, sum_block=1024)
    return dict(norm_m=16, norm_c=256, fwd_m=128, fwd_k=128, c=64, stages=3, fwd_warps=8,
                terms_m=128, terms_k=64, terms_warps=8, gemm_r=128, gemm_a=64, gemm_o=128,
                gemm_p=64, gemm_warps=8, share_a=64, share_o=128, sum_block=1024)


def _device_guard(t: torch.Tensor):
    """Launch on ``t``'s GPU even when another one is current."""
    return torch.cuda.device(t.device) if t.device.type == "cuda" else contextlib.nullcontext()


def _precision(dtype: torch.dtype) -> str:
    # fp32 inputs: exact IEEE products (TF32 would drop 13 mantissa bits); 16-bit: tensor cores.
    return "ieee" if dtype == torch.float32 else "tf32"


def _forward(f_model, f_teacher, anchors, beta):
    G, M, C1 = f_model.shape
    C2 = f_teacher.shape[2]
    K = anchors.shape[1]
    device = f_model.device
    patch_interpreter_loops()
    cfg = _config(f_model, f_teacher)
    f32 = dict(dtype=torch.float32, device=device)
    norm_f = torch.empty(G, M, **f32)
    norm_t = torch.empty(G, M, **f32)
    loss = torch.empty((), **f32)
    if G == 0:
        return loss.fill_(float("nan")), norm_f, norm_t
    fs, ts = f_model.stride(), f_teacher.stride()
    nmb = triton.cdiv(M, cfg["fwd_m"])
    loss_parts = torch.empty(G * nmb, **f32)
    with _device_guard(f_model):
        _row_norms_kernel[(G, triton.cdiv(M, cfg["norm_m"]))](
            f_model, f_teacher, norm_f, norm_t, M, C1, C2, *fs, *ts,
            BLOCK_M=cfg["norm_m"], BLOCK_C=cfg["norm_c"], num_warps=4)
        _relation_fwd_kernel[(G, nmb)](
            f_model, f_teacher, anchors, norm_f, norm_t, loss_parts,
            M, K, C1, C2, beta, 0.5 / beta if beta > 0 else 0.0, *fs, *ts, *anchors.stride(),
            BLOCK_M=cfg["fwd_m"], BLOCK_K=cfg["fwd_k"], BLOCK_C=cfg["c"],
            NUM_STAGES=cfg["stages"], PRECISION_F=_precision(f_model.dtype),
            PRECISION_T=_precision(f_teacher.dtype), num_warps=cfg["fwd_warps"])
        _sum_kernel[(1,)](loss_parts, loss, G * nmb, float(G * M * K), BLOCK=cfg["sum_block"],
                          num_warps=4)
    return loss, norm_f, norm_t


def _chunks(G: int, M: int, K: int, row_tile: int, elt: int, budget: int):
    """``(g0, g1, r0, r1)`` chunks of the backward and the padded rows per group of the ``h``
    buffer: whole groups while several fit the workspace, else row ranges of one group."""
    m_pad = triton.cdiv(M, row_tile) * row_tile
    rows_fit = budget // max(1, K * elt)
    if rows_fit >= m_pad:
        per = min(G, rows_fit // m_pad)
        return [(g0, min(G, g0 + per), 0, M) for g0 in range(0, G, per)], m_pad
    R = max(row_tile, rows_fit // row_tile * row_tile)
    return [(g, g + 1, r0, min(M, r0 + R)) for g in range(G) for r0 in range(0, M, R)], R


def _backward(grad_loss, f_model, f_teacher, anchors, norm_f, norm_t, beta):
    G, M, C1 = f_model.shape
    C2 = f_teacher.shape[2]
    K = anchors.shape[1]
    device = f_model.device
    patch_interpreter_loops()
    cfg = _config(f_model, f_teacher)
    grad = torch.empty(G, M, C1, dtype=f_model.dtype, device=device)
    if grad.numel() == 0:
        return grad
    grad_loss = grad_loss.to(torch.float32)
    chunks, r_pad = _chunks(G, M, K, cfg["terms_m"], f_model.element_size(),
                            _H_WORKSPACE[device.type])
    g_c = max(g1 - g0 for g0, g1, _, _ in chunks)
    n_mt, n_kt = r_pad // cfg["terms_m"], triton.cdiv(K, cfg["terms_k"])
    f32 = dict(dtype=torch.float32, device=device)
    h = torch.empty(g_c, r_pad, K, dtype=f_model.dtype, device=device)
    radial_rows = torch.empty(g_c, n_kt, r_pad, **f32)
    radial_slots = torch.empty(g_c, n_mt, K, **f32)
    anchor_acc = torch.empty(g_c, K, C1, **f32)
    radial_acc = torch.empty(g_c, K, **f32)
    fs, ts, as_ = f_model.stride(), f_teacher.stride(), anchors.stride()
    inv_beta = 1.0 / beta if beta > 0 else 0.0
    count = float(G * M * K)
    prec_f, prec_t = _precision(f_model.dtype), _precision(f_teacher.dtype)
    num_ob = triton.cdiv(C1, cfg["gemm_o"])
    with _device_guard(f_model):
        for g0, g1, r0, r1 in chunks:
            n = g1 - g0
            _grad_terms_kernel[(n, n_mt, n_kt)](
                f_model, f_teacher, anchors, norm_f, norm_t, h, radial_rows, radial_slots,
                M, K, C1, C2, g0, r0, r1, r_pad, beta, inv_beta, *fs, *ts, *as_,
                BLOCK_M=cfg["terms_m"], BLOCK_K=cfg["terms_k"], BLOCK_C=cfg["c"],
                NUM_STAGES=cfg["stages"], PRECISION_F=prec_f, PRECISION_T=prec_t,
                num_warps=cfg["terms_warps"])
            num_anchor_programs = n * triton.cdiv(K, cfg["gemm_a"]) * num_ob
            num_row_programs = n * triton.cdiv(r_pad, cfg["gemm_r"]) * num_ob
            _grad_gemm_kernel[(num_anchor_programs + num_row_programs,)](
                grad_loss, f_model, anchors, norm_f, h, radial_rows, radial_slots, grad,
                anchor_acc, radial_acc, M, K, C1, g0, r0, r1, r_pad, n_mt, n_kt, int(r0 > 0),
                count, num_anchor_programs, *fs, *as_,
                BLOCK_R=cfg["gemm_r"], BLOCK_A=cfg["gemm_a"], BLOCK_O=cfg["gemm_o"],
                BLOCK_P=cfg["gemm_p"], NUM_STAGES=cfg["stages"], PRECISION=prec_f,
                SCALE_PART_ROWS=f_model.dtype == torch.float16, num_warps=cfg["gemm_warps"])
            if r1 == M:  # the chunk finishes its groups: add their anchor shares
                _anchor_share_kernel[(n, triton.cdiv(K, cfg["share_a"]),
                                      triton.cdiv(C1, cfg["share_o"]))](
                    grad_loss, f_model, anchors, norm_f, anchor_acc, radial_acc, grad,
                    M, K, C1, g0, count, *fs, *as_,
                    BLOCK_A=cfg["share_a"], BLOCK_Y=cfg["share_a"], BLOCK_O=cfg["share_o"],
                    num_warps=4)
    return grad


# ----------------------------------------------------------------------------------------------
# torch.library registration and autograd
# ----------------------------------------------------------------------------------------------
@torch.library.custom_op("paiworld::relation_loss_fwd", mutates_args=())
def _relation_loss_fwd(f_model: torch.Tensor, f_teacher: torch.Tensor, anchors: torch.Tensor,
                       beta: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(loss (), norm_f (G, M), norm_t (G, M))``, fp32; the norms are unclamped row norms."""
    return _forward(f_model, f_teacher, anchors, beta)


@_relation_loss_fwd.register_fake
def _(f_model, f_teacher, anchors, beta):
    G, M, _ = f_model.shape
    empty = functools.partial(f_model.new_empty, dtype=torch.float32)
    return empty(()), empty(G, M), empty(G, M)


@torch.library.custom_op("paiworld::relation_loss_bwd", mutates_args=())
def _relation_loss_bwd(grad_loss: torch.Tensor, f_model: torch.Tensor, f_teacher: torch.Tensor,
                       anchors: torch.Tensor, norm_f: torch.Tensor, norm_t: torch.Tensor,
                       beta: float) -> torch.Tensor:
    """Gradient w.r.t. ``f_model``: ``(G, M, C1)`` contiguous, ``f_model``'s dtype."""
    return _backward(grad_loss, f_model, f_teacher, anchors, norm_f, norm_t, beta)


@_relation_loss_bwd.register_fake
def _(grad_loss, f_model, f_teacher, anchors, norm_f, norm_t, beta):
    return f_model.new_empty(f_model.shape)


def _setup_context(ctx, inputs, output):
    f_model, f_teacher, anchors, beta = inputs
    _, norm_f, norm_t = output
    ctx.mark_non_differentiable(norm_f, norm_t)
    ctx.save_for_backward(f_model, f_teacher, anchors, norm_f, norm_t)
    ctx.beta = beta


def _backward_rule(ctx, grad_loss, *_unused):
    if not ctx.needs_input_grad[0]:
        return None, None, None, None
    return _relation_loss_bwd(grad_loss, *ctx.saved_tensors, ctx.beta), None, None, None


_relation_loss_fwd.register_autograd(_backward_rule, setup_context=_setup_context)


def relation_loss(
    f_model: torch.Tensor,
    f_teacher: torch.Tensor,
    anchors: torch.Tensor,
    *,
    beta: float = 1.0,
) -> torch.Tensor:
    """Anchor-sampled cosine-relation SmoothL1 loss, fused (Triton).

    Args:
        f_model: ``(G, M, C1)`` float32/float16/bfloat16, any strides; receives the gradient
            (anchor rows included).
        f_teacher: ``(G, M, C2)`` float32/float16/bfloat16 (``C2`` may differ from ``C1``);
            treated as a constant, gets no gradient.
        anchors: ``(G, K)`` int64 in ``[0, M)``, ``K >= 1``, repeats allowed.
        beta: SmoothL1 threshold, ``>= 0``.

    Returns:
        0-d float32 loss: ``mean_{g,i,a} smooth_l1(S(f_model) - S(f_teacher), beta)`` with
        ``S(f)[g,i,a] = cos(f[g,i], f[g,anchors[g,a]])`` (norms clamped at 1e-12 as in
        ``F.normalize``: zero rows give zero cosines, no NaN; a NaN feature gives a NaN loss).
        Bitwise reproducible (fixed-order reductions).  Math in fp32; the gradient, of
        ``f_model``'s dtype and contiguous, rounds anchor rows twice (row share, then anchor
        share added).

    Raises:
        TypeError: float64 features (the Triton path computes in fp32; use the reference).
    """
    for name, t in (("f_model", f_model), ("f_teacher", f_teacher)):
        if t.dtype not in _FLOAT_DTYPES:
            raise TypeError(f"{name}: the triton relation_loss supports float32, float16 and "
                            f"bfloat16, got {t.dtype} (use backend='reference' for float64)")
    return _relation_loss_fwd(f_model, f_teacher, anchors, float(beta))[0]
