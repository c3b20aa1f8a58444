"""Fused anchor-sampled relation loss (Latent 3D-REPA): Triton forward and backward.

Math, per group ``g`` (rows ``i < M``, anchor slots ``a < K``, anchor row ``r_a = anchors[g, a]``)::

    n_i = max(|f_i|, 1e-12),  u_i = f_i / n_i         (model; teacher: m_i, v_i likewise)
    S_f[i, a] = u_i . u_{r_a},   S_t[i, a] = v_i . v_{r_a},   d = S_f - S_t
    loss = sum_{g,i,a} l(d) / (G M K),   l = SmoothL1_beta,   h = l'(d)

Backward, with ``c = dloss / (G M K)`` and ``J_i = ([n_i > eps] ... )`` the normalisation Jacobian::

    dL/du_i        = c sum_a h[i,a] u_{r_a}                     row share
    dL/du_{r_a}   += c sum_i h[i,a] u_i                          anchor share (every slot a)
    dL/df_i        = (dL/du_i - [|f_i| >= eps] (dL/du_i . u_i) u_i) / n_i
    dL/du_i . u_i  = c D_i,  D_i = sum_a h[i,a] S_f[i,a]       (row share)
                   = c E_a,  E_a = sum_i h[i,a] S_f[i,a]       (anchor share of slot a)

Nothing of size ``(G, M, K)`` is ever stored: every kernel tiles rows x anchors, recomputes the
cosine tiles from the raw features (``tl.dot`` on tensor cores, fp32 accumulation) and reduces.

Kernels, in launch order:
  1. ``_row_norms_kernel``: ``|f_i|`` and ``|m_i|`` of every row (one read of both inputs).
  2. ``_relation_fwd_kernel``: per (group, row block), all anchors: loss partial, ``D_i`` and
     per-row-block partials of ``E_a``.  ``_relation_fwd_finish_kernel`` sums the partials in a
     fixed order (no atomics), so the loss is bitwise reproducible.
  3. ``_relation_bwd_kernel``: one launch with two kinds of programs.  *Row programs* own a block
     of rows and an output-channel chunk and loop over all anchors (row share, written to the
     gradient).  *Anchor programs* own a block of anchor slots and a channel chunk and loop over
     the rows of one slab (anchor share); when a few anchor tiles would leave the GPU idle the
     rows are split into slabs whose partial sums are added in slab order through an fp32 buffer
     guarded by a per-tile counter (a fixed order, so still deterministic).
  4. ``_anchor_share_scatter_kernel``: adds each anchor row's share to its gradient row once,
     summing repeated slots (an anchor may repeat; a slot's row is also a row, so it gets both).

Cost: the relation tiles are recomputed once per output-channel chunk of ``BLOCK_O`` channels in
each backward half, so forward+backward does ``2MK(C1+C2)G * (1 + 2 ceil(C1/BLOCK_O)) +
4MKC1G`` FLOPs (``BLOCK_O = 512`` on GPU).  Wider features just take more chunks: ``C1`` or
``C2 = 3072`` (DA3-Giant's concatenated teacher features) loops over 48 channel chunks of 64 in
every relation tile and, for ``C1 = 3072``, 6 output chunks per backward half; registers do not
grow with ``C``.  Extra memory: ``O((G M + G K) * 4)`` bytes of norms and radial terms, the anchor
shares ``(G, K, C1)`` in the gradient's dtype and, only when rows are split into slabs, an fp32
``(G, K, C1)`` buffer (slabs are used only when ``G K`` is small, so that buffer is bounded).
"""
from __future__ import annotations

import functools
import os

import torch
import triton
import triton.language as tl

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
    ss_f = tl.zeros([BLOCK_M], dtype=tl.float32)
    for c0 in range(0, C1, BLOCK_C):
        cc = c0 + offs_c
        x = tl.load(f_rows + cc[None, :] * stride_fc, mask=row_ok[:, None] & (cc < C1)[None, :],
                    other=0.0).to(tl.float32)
        ss_f += tl.sum(x * x, axis=1)
    ss_t = tl.zeros([BLOCK_M], dtype=tl.float32)
    for c0 in range(0, C2, BLOCK_C):
        cc = c0 + offs_c
        x = tl.load(t_rows + cc[None, :] * stride_tc, mask=row_ok[:, None] & (cc < C2)[None, :],
                    other=0.0).to(tl.float32)
        ss_t += tl.sum(x * x, axis=1)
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


@triton.jit
def _grad_tile(
    f_g, t_g, anchor_g, norm_f_g, norm_t_g, out_ptr, run_ptr, run_r_ptr, sem_ptr,
    scale, xb, ob, slab, num_slabs, rows_per_slab,
    M, K, C1, C2, beta, inv_beta,
    stride_fm, stride_fc, stride_tm, stride_tc, stride_ak,
    X_IS_SLOT: tl.constexpr, BLOCK_X: tl.constexpr, BLOCK_Y: tl.constexpr,
    BLOCK_C: tl.constexpr, BLOCK_O: tl.constexpr, NUM_STAGES: tl.constexpr,
    PRECISION_F: tl.constexpr, PRECISION_T: tl.constexpr, SCALE_PARTNER_ROWS: tl.constexpr,
):
    """Gradient of ``BLOCK_X`` owned vectors (rows, or anchor slots when ``X_IS_SLOT``) for
    output channels ``[ob*BLOCK_O, +BLOCK_O)``, looping over their partners ``y`` (all anchor
    slots, or the rows of one slab)::

        out_x = c / n_x * (sum_y h[x,y] u_y - [|f_x| >= eps] (sum_y h[x,y] S_f[x,y]) u_x)

    The radial sum uses the very ``h`` of the tangential one, so the two cancel exactly where
    they should (e.g. the self-pair of an anchor row, whose sign is arbitrary when beta = 0).
    Row tiles store into the gradient; slot tiles store their share (with slabs, the raw sums
    are first added in slab order through the fp32 run buffers)."""
    n_x = K if X_IS_SLOT else M
    xs = xb * BLOCK_X + tl.arange(0, BLOCK_X)
    x_ok = xs < n_x
    if X_IS_SLOT:
        x_rows = tl.load(anchor_g + xs * stride_ak, mask=x_ok, other=0)
        y_lo = slab * rows_per_slab
        y_hi = tl.minimum(y_lo + rows_per_slab, M)
    else:
        x_rows = xs.to(tl.int64)
        y_lo = 0
        y_hi = K
    n_f_x = tl.load(norm_f_g + x_rows, mask=x_ok, other=1.0)
    rn_f_x = 1.0 / _clamp_norm(n_f_x)
    rn_t_x = 1.0 / _clamp_norm(tl.load(norm_t_g + x_rows, mask=x_ok, other=1.0))
    offs_o = ob * BLOCK_O + tl.arange(0, BLOCK_O)
    o_ok = offs_o < C1
    dot_dtype = f_g.dtype.element_ty

    acc_o = tl.zeros([BLOCK_X, BLOCK_O], dtype=tl.float32)   # sum_y h[x,y] u_y, chunk ob
    radial = tl.zeros([BLOCK_X], dtype=tl.float32)            # sum_y h[x,y] S_f[x,y]
    for y0 in tl.range(y_lo, y_hi, BLOCK_Y, num_stages=1):
        ys = y0 + tl.arange(0, BLOCK_Y)
        y_ok = ys < y_hi
        if X_IS_SLOT:
            y_rows = ys.to(tl.int64)
        else:
            y_rows = tl.load(anchor_g + ys * stride_ak, mask=y_ok, other=0)
        rn_f_y = 1.0 / _clamp_norm(tl.load(norm_f_g + y_rows, mask=y_ok, other=1.0))
        rn_t_y = 1.0 / _clamp_norm(tl.load(norm_t_g + y_rows, mask=y_ok, other=1.0))
        s_f = _rows_dot(tl.zeros([BLOCK_X, BLOCK_Y], dtype=tl.float32), f_g, x_rows, x_ok,
                        y_rows, y_ok, C1, stride_fm, stride_fc, BLOCK_C, NUM_STAGES, PRECISION_F)
        s_f = s_f * (rn_f_x[:, None] * rn_f_y[None, :])
        s_t = _rows_dot(tl.zeros([BLOCK_X, BLOCK_Y], dtype=tl.float32), t_g, x_rows, x_ok,
                        y_rows, y_ok, C2, stride_tm, stride_tc, BLOCK_C, NUM_STAGES, PRECISION_T)
        s_t = s_t * (rn_t_x[:, None] * rn_t_y[None, :])
        h = tl.where(x_ok[:, None] & y_ok[None, :], _smooth_l1_grad(s_f - s_t, beta, inv_beta), 0.0)
        radial += tl.sum(h * s_f, axis=1)
        f_y = tl.load(f_g + y_rows[:, None] * stride_fm + offs_o[None, :] * stride_fc,
                      mask=y_ok[:, None] & o_ok[None, :], other=0.0)
        if SCALE_PARTNER_ROWS:
            u_y = (f_y.to(tl.float32) * rn_f_y[:, None]).to(dot_dtype)
            acc_o = tl.dot(h.to(dot_dtype), u_y, acc_o, input_precision=PRECISION_F)
        else:  # sum_y h u_y = sum_y (h / n_y) f_y: scale h's columns, feed f_y as loaded
            acc_o = tl.dot((h * rn_f_y[None, :]).to(dot_dtype), f_y, acc_o,
                           input_precision=PRECISION_F)

    last = True
    if X_IS_SLOT:
        last = slab == num_slabs - 1
        if num_slabs > 1:
            # Slab s adds its partial sums after slab s - 1 (a fixed order: deterministic).  The
            # programs of one tile are consecutive and launched in order, so a waiting program's
            # predecessor is already running.
            tile_sem = sem_ptr + (tl.program_id(0) // num_slabs)
            run = run_ptr + xs.to(tl.int64)[:, None] * C1 + offs_o[None, :]
            run_mask = x_ok[:, None] & o_ok[None, :]
            run_r = run_r_ptr + ob * K + xs
            if slab > 0:
                seen = tl.atomic_add(tile_sem, 0, sem="acquire")
                while seen != slab:
                    seen = tl.atomic_add(tile_sem, 0, sem="acquire")
                acc_o += tl.load(run, mask=run_mask, other=0.0, cache_modifier=".cg")
                radial += tl.load(run_r, mask=x_ok, other=0.0, cache_modifier=".cg")
            if slab < num_slabs - 1:
                tl.store(run, acc_o, mask=run_mask)
                tl.store(run_r, radial, mask=x_ok)
                tl.debug_barrier()
                tl.atomic_xchg(tile_sem, slab + 1, sem="release")
    if last:
        radial = tl.where(n_f_x >= _EPS, radial, 0.0)  # below eps F.normalize is linear
        f_x = tl.load(f_g + x_rows[:, None] * stride_fm + offs_o[None, :] * stride_fc,
                      mask=x_ok[:, None] & o_ok[None, :], other=0.0).to(tl.float32)
        out = (acc_o - (radial * rn_f_x)[:, None] * f_x) * (scale * rn_f_x)[:, None]
        # rows: out_ptr is the group's gradient (M, C1); slots: its shares (K, C1); contiguous.
        tl.store(out_ptr + xs.to(tl.int64)[:, None] * C1 + offs_o[None, :],
                 out.to(out_ptr.dtype.element_ty), mask=x_ok[:, None] & o_ok[None, :])


@triton.jit
def _relation_bwd_kernel(
    # pointers
    grad_loss_ptr,                       # 0-d fp32 upstream gradient
    f_ptr, t_ptr, anchor_ptr,            # features and anchors, as in the forward
    norm_f_ptr, norm_t_ptr,              # unclamped row norms (G, M) fp32
    grad_ptr, share_ptr,                 # out: gradient (G, M, C1), anchor shares (G, K, C1)
    run_ptr, run_r_ptr, sem_ptr,         # slab scratch: fp32 (G, K, C1), (G, NOB, K); int32/tile
    # sizes
    M, K, C1, C2,
    beta, inv_beta,                      # SmoothL1 threshold, 1 / beta (0 when beta = 0)
    count,                               # G * M * K
    num_slot_programs,                   # programs [0, num_slot_programs) are anchor programs
    num_slabs, rows_per_slab,            # anchor programs split the rows into num_slabs slabs
    # strides
    stride_fg, stride_fm, stride_fc, stride_tg, stride_tm, stride_tc, stride_ag, stride_ak,
    # meta-parameters
    BLOCK_X: tl.constexpr,      # owned rows / slots per program
    BLOCK_Y: tl.constexpr,      # partners per relation tile
    BLOCK_C: tl.constexpr,      # channels per tl.dot step of the relation tiles
    BLOCK_O: tl.constexpr,      # output channels per program (relation tiles recomputed per chunk)
    NUM_STAGES: tl.constexpr,   # pipelining depth of the channel loops
    PRECISION_F: tl.constexpr,  # tl.dot input precision per side ("ieee" for fp32 inputs)
    PRECISION_T: tl.constexpr,
    SCALE_PARTNER_ROWS: tl.constexpr,  # fp16: normalise f_y itself (h / n_y can overflow fp16)
):
    """Anchor programs first (the long ones: each loops over a slab of rows), then row programs:
    one launch keeps every SM busy while the few anchor programs run."""
    pid = tl.program_id(0)
    num_ob = tl.cdiv(C1, BLOCK_O)
    scale = tl.load(grad_loss_ptr) / count
    if pid < num_slot_programs:
        slab = pid % num_slabs
        tile = pid // num_slabs
        ob = tile % num_ob
        xb = (tile // num_ob) % tl.cdiv(K, BLOCK_X)
        g = (tile // num_ob // tl.cdiv(K, BLOCK_X)).to(tl.int64)
        _grad_tile(f_ptr + g * stride_fg, t_ptr + g * stride_tg, anchor_ptr + g * stride_ag,
                   norm_f_ptr + g * M, norm_t_ptr + g * M, share_ptr + g * K * C1,
                   run_ptr + g * K * C1, run_r_ptr + g * num_ob * K, sem_ptr,
                   scale, xb, ob, slab, num_slabs, rows_per_slab,
                   M, K, C1, C2, beta, inv_beta,
                   stride_fm, stride_fc, stride_tm, stride_tc, stride_ak,
                   True, BLOCK_X, BLOCK_Y, BLOCK_C, BLOCK_O, NUM_STAGES, PRECISION_F, PRECISION_T,
                   SCALE_PARTNER_ROWS)
    else:
        q = pid - num_slot_programs
        ob = q % num_ob
        xb = (q // num_ob) % tl.cdiv(M, BLOCK_X)
        g = (q // num_ob // tl.cdiv(M, BLOCK_X)).to(tl.int64)
        _grad_tile(f_ptr + g * stride_fg, t_ptr + g * stride_tg, anchor_ptr + g * stride_ag,
                   norm_f_ptr + g * M, norm_t_ptr + g * M, grad_ptr + g * M * C1,
                   run_ptr, run_r_ptr, sem_ptr,
                   scale, xb, ob, 0, 1, 0,
                   M, K, C1, C2, beta, inv_beta,
                   stride_fm, stride_fc, stride_tm, stride_tc, stride_ak,
                   False, BLOCK_X, BLOCK_Y, BLOCK_C, BLOCK_O, NUM_STAGES, PRECISION_F, PRECISION_T,
                   SCALE_PARTNER_ROWS)


@triton.jit
def _anchor_share_scatter_kernel(
    # pointers
    share_ptr, anchor_ptr, grad_ptr,     # shares (G, K, C1); anchors (G, K); gradient (G, M, C1)
    # sizes
    M, K, C1,
    # strides
    stride_ag, stride_ak,
    # meta-parameters
    BLOCK_X: tl.constexpr,  # slots per program
    BLOCK_Y: tl.constexpr,  # slots compared per step when counting repeats
    BLOCK_O: tl.constexpr,  # channels per program
):
    """``grad[r] += count_r * share[first slot of r]`` for every distinct anchor row ``r``.

    Repeated slots have the same share (same relation column), so the first occurrence adds
    ``count`` times its share and the others add nothing: one writer per row, no atomics."""
    g = tl.program_id(0).to(tl.int64)
    xs = tl.program_id(1) * BLOCK_X + tl.arange(0, BLOCK_X)
    x_ok = xs < K
    x_rows = tl.load(anchor_ptr + g * stride_ag + xs * stride_ak, mask=x_ok, other=-1)
    count = tl.zeros([BLOCK_X], dtype=tl.int32)
    earlier = tl.zeros([BLOCK_X], dtype=tl.int32)
    for y0 in range(0, K, BLOCK_Y):
        ys = y0 + tl.arange(0, BLOCK_Y)
        y_rows = tl.load(anchor_ptr + g * stride_ag + ys * stride_ak, mask=ys < K, other=-2)
        same = x_rows[:, None] == y_rows[None, :]
        count += tl.sum(same.to(tl.int32), axis=1)
        earlier += tl.sum((same & (ys[None, :] < xs[:, None])).to(tl.int32), axis=1)
    first = x_ok & (earlier == 0)
    offs_o = tl.program_id(2) * BLOCK_O + tl.arange(0, BLOCK_O)
    mask = first[:, None] & (offs_o < C1)[None, :]
    share = tl.load(share_ptr + (g * K + xs)[:, None] * C1 + offs_o[None, :], mask=mask, other=0.0)
    dst = grad_ptr + (g * M + x_rows)[:, None] * C1 + offs_o[None, :]
    cur = tl.load(dst, mask=mask, other=0.0).to(tl.float32)
    new = cur + count.to(tl.float32)[:, None] * share.to(tl.float32)
    tl.store(dst, new.to(grad_ptr.dtype.element_ty), mask=mask)


# ----------------------------------------------------------------------------------------------
# Launchers
# ----------------------------------------------------------------------------------------------
_FLOAT_DTYPES = (torch.float32, torch.float16, torch.bfloat16)
# Without CUDA there are no SMs to fill: the interpreter stands in 8, which makes the slab
# path of the anchor programs run at test sizes.
_INTERPRETER_SMS = 8


@functools.cache
def _prepare_interpreter() -> None:
    """Let the Triton 3.6 interpreter run ``range`` over runtime bounds with NumPy >= 2.4.

    Its scalars are 1-element arrays and ``int()`` of those raises on NumPy >= 2.4
    (triton-lang/triton#9171, fixed upstream by #9172 after 3.6); this reads the single element
    instead, only when interpreting and only while the bug is present (the same patch as
    ``cross_view_attention``'s, marked the same way so it is applied once).  Compiled kernels are
    unaffected.
    """
    if os.environ.get("TRITON_INTERPRET", "0") != "1":
        return
    import numpy as np
    from triton.runtime import interpreter

    try:
        int(np.zeros(1, dtype=np.int32))
        return
    except TypeError:
        pass
    original = interpreter._patch_lang_tensor
    if getattr(original, "_reads_single_element", False):
        return

    def patched(tensor, scope):
        original(tensor, scope)
        scope.set_attr(tensor, "__index__", lambda self: int(self.handle.data.reshape(-1)[0]))

    patched._reads_single_element = True
    interpreter._patch_lang_tensor = patched


@functools.cache
def _num_sms(device: torch.device) -> int:
    if device.type != "cuda":
        return _INTERPRETER_SMS
    return torch.cuda.get_device_properties(device).multi_processor_count


def _config(device: torch.device, dtype: torch.dtype, C1: int) -> dict:
    """Block sizes: one small config under the interpreter (tests cross every block border at
    small shapes), tensor-core tiles on GPU (fp32 inputs run IEEE FMA dots: narrower tiles)."""
    if device.type != "cuda":
        return dict(norm_m=64, norm_c=64, fwd_m=64, fwd_k=64, c=64, stages=1, fwd_warps=4,
                    bwd_x=64, bwd_y=64, bwd_o=64, bwd_warps=4, scatter_o=64, sum_block=64)
    wide = dtype != torch.float32
    return dict(norm_m=16, norm_c=256, fwd_m=128, fwd_k=128 if wide else 64, c=64 if wide else 32,
                stages=3, fwd_warps=8, bwd_x=64, bwd_y=128 if wide else 64,
                bwd_o=min(256 if wide else 128, max(16, triton.next_power_of_2(C1))),
                bwd_warps=8, scatter_o=128, sum_block=1024)


def _precision(dtype: torch.dtype) -> str:
    # fp32 inputs: exact IEEE products (TF32 would drop 13 mantissa bits); 16-bit: tensor cores.
    return "ieee" if dtype == torch.float32 else "tf32"


def _forward(f_model, f_teacher, anchors, beta):
    G, M, C1 = f_model.shape
    C2 = f_teacher.shape[2]
    K = anchors.shape[1]
    device = f_model.device
    _prepare_interpreter()
    cfg = _config(device, f_model.dtype, C1)
    f32 = dict(dtype=torch.float32, device=device)
    norm_f = torch.empty(G, M, **f32)
    norm_t = torch.empty(G, M, **f32)
    loss = torch.empty((), **f32)
    if G == 0:
        return loss.fill_(float("nan")), norm_f, norm_t
    fs, ts = f_model.stride(), f_teacher.stride()
    _row_norms_kernel[(G, triton.cdiv(M, cfg["norm_m"]))](
        f_model, f_teacher, norm_f, norm_t, M, C1, C2, *fs, *ts,
        BLOCK_M=cfg["norm_m"], BLOCK_C=cfg["norm_c"], num_warps=4)
    nmb = triton.cdiv(M, cfg["fwd_m"])
    loss_parts = torch.empty(G * nmb, **f32)
    _relation_fwd_kernel[(G, nmb)](
        f_model, f_teacher, anchors, norm_f, norm_t, loss_parts,
        M, K, C1, C2, beta, 0.5 / beta if beta > 0 else 0.0, *fs, *ts, *anchors.stride(),
        BLOCK_M=cfg["fwd_m"], BLOCK_K=cfg["fwd_k"], BLOCK_C=cfg["c"], NUM_STAGES=cfg["stages"],
        PRECISION_F=_precision(f_model.dtype), PRECISION_T=_precision(f_teacher.dtype),
        num_warps=cfg["fwd_warps"])
    _sum_kernel[(1,)](loss_parts, loss, G * nmb, float(G * M * K), BLOCK=cfg["sum_block"],
                      num_warps=4)
    return loss, norm_f, norm_t


def _num_slabs(num_tiles: int, num_row_blocks: int, device: torch.device) -> int:
    """Anchor programs should cover about half the SMs (row programs fill the rest): split the
    rows into slabs only when there are fewer anchor tiles than that.  Slabs need the fp32 run
    buffer (G, K, C1), so they are used only when G * K is small."""
    return max(1, min(num_row_blocks, round(_num_sms(device) / (2 * num_tiles))))


def _backward(grad_loss, f_model, f_teacher, anchors, norm_f, norm_t, beta):
    G, M, C1 = f_model.shape
    C2 = f_teacher.shape[2]
    K = anchors.shape[1]
    device = f_model.device
    _prepare_interpreter()
    cfg = _config(device, f_model.dtype, C1)
    grad = torch.empty(G, M, C1, dtype=f_model.dtype, device=device)
    if grad.numel() == 0:
        return grad
    bx, by, bo = cfg["bwd_x"], cfg["bwd_y"], cfg["bwd_o"]
    num_ob = triton.cdiv(C1, bo)
    slot_tiles = G * triton.cdiv(K, bx) * num_ob
    row_blocks = triton.cdiv(M, by)
    num_slabs = _num_slabs(slot_tiles, row_blocks, device)
    rows_per_slab = triton.cdiv(row_blocks, num_slabs) * by
    num_slabs = triton.cdiv(M, rows_per_slab)
    share = torch.empty(G, K, C1, dtype=f_model.dtype, device=device)
    f32 = dict(dtype=torch.float32, device=device)
    if num_slabs > 1:
        run = torch.empty(G, K, C1, **f32)
        run_r = torch.empty(G, num_ob, K, **f32)
        sem = torch.zeros(slot_tiles, dtype=torch.int32, device=device)
    else:  # never touched: the slab branch is skipped
        run = run_r = torch.empty(0, **f32)
        sem = torch.empty(0, dtype=torch.int32, device=device)
    num_slot_programs = slot_tiles * num_slabs
    num_row_programs = G * triton.cdiv(M, bx) * num_ob
    _relation_bwd_kernel[(num_slot_programs + num_row_programs,)](
        grad_loss.to(torch.float32), f_model, f_teacher, anchors, norm_f, norm_t,
        grad, share, run, run_r, sem,
        M, K, C1, C2, beta, 1.0 / beta if beta > 0 else 0.0, float(G * M * K),
        num_slot_programs, num_slabs, rows_per_slab,
        *f_model.stride(), *f_teacher.stride(), *anchors.stride(),
        BLOCK_X=bx, BLOCK_Y=by, BLOCK_C=cfg["c"], BLOCK_O=bo, NUM_STAGES=cfg["stages"],
        PRECISION_F=_precision(f_model.dtype), PRECISION_T=_precision(f_teacher.dtype),
        SCALE_PARTNER_ROWS=f_model.dtype == torch.float16, num_warps=cfg["bwd_warps"])
    so = cfg["scatter_o"]
    _anchor_share_scatter_kernel[(G, triton.cdiv(K, 64), triton.cdiv(C1, so))](
        share, anchors, grad, M, K, C1, *anchors.stride(),
        BLOCK_X=64, BLOCK_Y=64, BLOCK_O=so, num_warps=4)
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
        ``S(f)[g,i,a] = cos(f[g,i], f[g,anchors[g,a]])`` (norms clamped at 1e-12, so zero rows
        give zero cosines; a NaN feature gives a NaN loss).  Bitwise reproducible: every
        reduction runs in a fixed order.  Math in fp32; the gradient has ``f_model``'s dtype
        (anchor rows round twice: their row share and their anchor share).

    Raises:
        TypeError: float64 features (the Triton path computes in fp32; use the reference).
    """
    for name, t in (("f_model", f_model), ("f_teacher", f_teacher)):
        if t.dtype not in _FLOAT_DTYPES:
            raise TypeError(f"{name}: the triton relation_loss supports float32, float16 and "
                            f"bfloat16, got {t.dtype} (use backend='reference' for float64)")
    return _relation_loss_fwd(f_model, f_teacher, anchors, float(beta))[0]
