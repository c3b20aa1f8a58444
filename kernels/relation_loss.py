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

Four launches, none of which holds a ``(G, M, K)`` relation matrix in memory of its own.  When
``f_model`` needs a gradient all four run in the forward and form the gradient per unit
upstream gradient (it is linear in that scalar); the backward scales it in place (one
elementwise pass).  The gradient's kernels then run on the GPU while the host hands over to
the backward, which at the spatial benchmark shape is longer than they take.

* norms (``_row_norms_kernel``): the fp32 norm of every row of both sides, into the workspace:
  one read of the inputs, which spares the forward's programs a norm loop over their rows and
  one over every anchor block (an anchor's norm is its row's).  Not from the forward's dot
  tiles: on sm_90, Triton 3.6 gave a pipelined tile with a second use nondeterministic values
  (``_rows_dot``).
* loss (``_relation_fwd_kernel``): one program per (group, block of rows) loops over all
  anchors; per anchor block it takes the cosine tiles of both sides as matrix products of the
  raw features (``tl.dot``, fp32 accumulation) and scales them by the norms afterwards.
  SmoothL1 sums, divided by ``G M K``, go to one partial per program; the program that takes
  the last ticket adds them in a fixed order into the loss.  With a gradient the program also
  writes ``h`` (in ``f_model``'s dtype, ``|h| <= 1``) into the first ``K`` columns of the
  gradient's own buffer (which the row kernel overwrites with the gradient: ``K <= C1``), plus
  ``D`` per row and ``E`` per (row block, slot) partials.  Nothing is recomputed.
* anchor shares (``_anchor_share_kernel``): one program per (group, slot block, channel
  block) reads the column of ``h`` of its slots for all rows, forms ``sum_i h u_i``,
  subtracts the radial part and writes the finished share of the first slot of every distinct
  anchor row (times its number of repeats) to a small ``(G, K, C1)`` buffer.  Where those
  tiles are too few to fill the GPU (the temporal shape: 64), ``SPLIT`` programs share a
  tile's rows; their fp32 partials go to the gradient buffer's free columns and the program
  that takes the last ticket of the tile adds them in split order and finishes.
* row shares (``_row_share_kernel``): one program per (group, block of rows) loads its rows
  of ``h`` once (they stay on chip), then, channel block by channel block, forms
  ``h @ u_anchors``, subtracts the radial part, adds the share when the row is an anchor and
  writes the gradient over the ``h`` it has read (in place, its own rows only).

``h`` lives in the gradient buffer when ``K <= C1`` and ``next_pow2(K)`` rows of it fit the row
kernel's shared memory (up to 1024 on GPU for 16-bit features): then the extra memory is the
``(G, K, C1)`` share buffer plus ``O(GM + GMK / BLOCK_M)`` fp32 norms and partials, e.g.
1.8 MiB at the temporal shape (G 1, M 28800, K 512, C 1024, bf16: 3% of ``f_model``) and
4.6 MiB at the spatial one (G 8, M 3600, K 256: 8%).  Beyond that (``K > C1``, or a wider K)
``h`` gets a ``(G, M, K)`` buffer of its own and the row kernel streams it in anchor blocks.
The fp32 state (norms, partials, tickets) is one workspace allocation (``_state``).  Channel
widths only change loop trip counts: ``C2 = 3072`` (DA3-Giant's concatenated teacher
features) takes 48 steps of 64 channels per tile instead of 16, so registers do not grow with
``C``.

Every reduction runs in a fixed order (the only atomics are the ticket counters of the loss
and of the anchor share, which decide who adds the partials, not their order): loss and
gradient are bitwise reproducible.  ``D`` and ``E`` are summed from the rounded ``h`` that the
loss kernel stores; the share kernels' products take raw feature tiles as loaded, against
``h`` scaled by the inverse norms of the other side's rows and rounded to the features' dtype
(the smaller of the two operands to scale).  FLOPs: loss ``2MK(C1+C2)G``, gradient
``4MKC1G``.
The backward scales the forward's gradient in place, so one forward supports one backward
(``retain_graph`` double backward raises).  Eager calls run the launchers from a
``torch.autograd.Function``; under ``torch.compile`` the same launchers run inside the custom
ops ``paiworld::relation_loss_fwd`` / ``_bwd`` (opaque to the compiler, with fake kernels).
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import torch
import triton
import triton.language as tl

from ._interpreter import patch_interpreter_loops
from ._launch import LaunchCache, device_guard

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
def _rows_dot(base_ptr, x_rows, x_ok, y_rows, y_ok, C, stride_m, stride_c,
              BLOCK_C: tl.constexpr, NUM_STAGES: tl.constexpr, PRECISION: tl.constexpr):
    """``<row x_rows[x], row y_rows[y]>`` of one group's ``(M, C)`` features, ``[X, Y]`` fp32, in
    chunks of ``BLOCK_C`` channels (registers bounded for any C).  The loads feed the dot and
    nothing else.  When the anchor tile also gave the anchors' sums of squares, Triton 3.6
    compiled it for sm_90 with two shared-memory buffers against the row tile's three, and
    identical calls gave cosines differing by up to 0.014 in a few tiles (H200, 2026-12-19);
    with the norms from a pass of their own (``_row_norms_kernel``) they are bitwise equal."""
    offs_c = tl.arange(0, BLOCK_C)
    x_base = base_ptr + x_rows[:, None] * stride_m
    y_base = base_ptr + y_rows[None, :] * stride_m
    acc = tl.zeros([x_rows.shape[0], y_rows.shape[0]], dtype=tl.float32)
    for c0 in tl.range(0, C, BLOCK_C, num_stages=NUM_STAGES):
        cc = c0 + offs_c
        c_ok = cc < C
        a = tl.load(x_base + cc[None, :] * stride_c, mask=x_ok[:, None] & c_ok[None, :], other=0.0)
        b = tl.load(y_base + cc[:, None] * stride_c, mask=c_ok[:, None] & y_ok[None, :], other=0.0)
        acc = tl.dot(a, b, acc, input_precision=PRECISION)
    return acc


@triton.jit
def _sum_squares(base_ptr, rows, row_ok, C, stride_m, stride_c, BLOCK_C: tl.constexpr):
    """``sum_c f[row, c]^2`` in fp32 for a block of rows, ``[R]``, in chunks of ``BLOCK_C``
    channels; not software-pipelined (the norm pass runs many small programs instead)."""
    offs_c = tl.arange(0, BLOCK_C)
    row_base = base_ptr + rows[:, None] * stride_m
    ss = tl.zeros([rows.shape[0]], dtype=tl.float32)
    for c0 in tl.range(0, C, BLOCK_C, num_stages=1):
        cc = c0 + offs_c
        x = tl.load(row_base + cc[None, :] * stride_c, mask=row_ok[:, None] & (cc < C)[None, :],
                    other=0.0).to(tl.float32)
        ss += tl.sum(x * x, axis=1)
    return ss


@triton.jit
def _anchor_block_products(f_g, t_g, norm_f_g, norm_t_g, anchor_g, rows, row_ok, k0, K, C1, C2,
                           stride_fm, stride_fc, stride_tm, stride_tc, stride_ak,
                           BLOCK_K: tl.constexpr, BLOCK_C: tl.constexpr,
                           NUM_STAGES: tl.constexpr,
                           PRECISION_F: tl.constexpr, PRECISION_T: tl.constexpr):
    """Raw products of the rows with anchor slots ``k0 .. k0 + BLOCK_K`` on both sides and the
    anchors' norms (gathered from the norm pass's rows)."""
    slots = k0 + tl.arange(0, BLOCK_K)
    slot_ok = slots < K
    a_rows = tl.load(anchor_g + slots * stride_ak, mask=slot_ok, other=0)
    n_f_y = tl.load(norm_f_g + a_rows, mask=slot_ok, other=0.0)
    n_t_y = tl.load(norm_t_g + a_rows, mask=slot_ok, other=0.0)
    s_f = _rows_dot(f_g, rows, row_ok, a_rows, slot_ok, C1, stride_fm, stride_fc, BLOCK_C,
                    NUM_STAGES, PRECISION_F)
    s_t = _rows_dot(t_g, rows, row_ok, a_rows, slot_ok, C2, stride_tm, stride_tc, BLOCK_C,
                    NUM_STAGES, PRECISION_T)
    return s_f, s_t, n_f_y, n_t_y, slots, slot_ok


@triton.jit
def _state(ws_ptr, G, M, K, NMB):
    """The fp32 state's places in the workspace (one allocation, ``_Plan.ws_grad``): after the
    ``G * NMB`` loss partials and their ticket (``_loss_ticket``) come the row norms of
    ``f_model`` and of ``f_teacher`` ``(G, M)`` each (without a gradient the workspace ends
    there), then ``D`` ``(G, M)``, the slot norms ``(G, K)``, the ``E`` partials
    ``(G, NMB, K)`` and the anchor-share tickets (``_tickets``)."""
    norm_ptr = _loss_ticket(ws_ptr, G, NMB) + 1
    teacher_norm_ptr = norm_ptr + G.to(tl.int64) * M
    radial_row_ptr = teacher_norm_ptr + G.to(tl.int64) * M
    anchor_norm_ptr = radial_row_ptr + G.to(tl.int64) * M
    radial_part_ptr = anchor_norm_ptr + G.to(tl.int64) * K
    return norm_ptr, teacher_norm_ptr, radial_row_ptr, anchor_norm_ptr, radial_part_ptr


@triton.jit
def _loss_ticket(ws_ptr, G, NMB):
    """The fp32 counter after the loss partials that picks the forward program which adds them
    (the norm pass zeroes it)."""
    return ws_ptr + G.to(tl.int64) * NMB


@triton.jit
def _tickets(ws_ptr, G, M, K, NMB):
    """The anchor-share tickets, one fp32 counter per (group, slot block, channel block), after
    the ``E`` partials, the last of the rest of the state (``_state``); the forward zeroes
    them."""
    radial_part_ptr = _state(ws_ptr, G, M, K, NMB)[4]
    return radial_part_ptr + G.to(tl.int64) * NMB * K


@triton.jit
def _anchor_block_terms(
    s_f, s_t, rn_f_x, rn_t_x, n_f_y, n_t_y, rows, row_ok, slots, slot_ok, mb, g,
    anchor_norm_ptr, h_ptr, radial_part_ptr, K, stride_hg, stride_hm,
    beta, half_inv_beta, inv_beta, WITH_GRAD: tl.constexpr,
):
    """SmoothL1 row sums of one ``[rows, slots]`` tile of raw products; with ``WITH_GRAD`` also
    its ``h`` (stored), the tile's ``D`` row sums (returned) and ``E`` column sums (stored)."""
    rn_f_y = 1.0 / _clamp_norm(n_f_y)
    rn_t_y = 1.0 / _clamp_norm(n_t_y)
    s_f = s_f * (rn_f_x[:, None] * rn_f_y[None, :])
    d = s_f - s_t * (rn_t_x[:, None] * rn_t_y[None, :])
    ok = row_ok[:, None] & slot_ok[None, :]
    loss_rows = tl.sum(tl.where(ok, _smooth_l1(d, beta, half_inv_beta), 0.0), axis=1)
    radial_rows = tl.zeros_like(loss_rows)
    if WITH_GRAD:
        if mb == 0:  # every program sees all anchors; the first of the group keeps their norms
            tl.store(anchor_norm_ptr + g * K + slots, n_f_y, mask=slot_ok)
        h = tl.where(ok, _smooth_l1_grad(d, beta, inv_beta), 0.0).to(h_ptr.dtype.element_ty)
        tl.store(h_ptr + g * stride_hg + rows[:, None] * stride_hm + slots[None, :], h, mask=ok)
        # D and E from the rounded h that the share kernels read.
        hs = h.to(tl.float32) * s_f
        radial_rows = tl.sum(hs, axis=1)
        tl.store(radial_part_ptr + (g * tl.num_programs(1) + mb) * K + slots,
                 tl.sum(hs, axis=0), mask=slot_ok)
    return loss_rows, radial_rows


@triton.jit
def _row_norms_kernel(
    # pointers
    f_ptr, t_ptr,                        # features (G, M, C1), (G, M, C2)
    ws_ptr,                              # out: the workspace's row norms of both (``_state``)
    # sizes
    M, K, NMB, C1, C2,                   # K and NMB (forward row blocks) place the norms in ws
    # strides
    stride_fg, stride_fm, stride_fc, stride_tg, stride_tm, stride_tc,
    # meta-parameters
    BLOCK_R: tl.constexpr,      # rows per program
    BLOCK_C: tl.constexpr,      # channels per step
):
    """``|f_i|`` and ``|t_i|`` in fp32 (unclamped) of one (group, block of rows): the forward
    reads them for its rows and gathers the anchors' from them, the share kernels read the
    model's.  The first program also zeroes the forward's loss ticket."""
    g = tl.program_id(0).to(tl.int64)
    if (tl.program_id(0) == 0) & (tl.program_id(1) == 0):
        tl.store(_loss_ticket(ws_ptr, tl.num_programs(0), NMB), 0.0)
    rows = tl.program_id(1) * BLOCK_R + tl.arange(0, BLOCK_R)
    row_ok = rows < M
    rows = rows.to(tl.int64)
    norm_ptr, teacher_norm_ptr, _, _, _ = _state(ws_ptr, tl.num_programs(0), M, K, NMB)
    n_f = tl.sqrt(_sum_squares(f_ptr + g * stride_fg, rows, row_ok, C1, stride_fm, stride_fc,
                               BLOCK_C))
    tl.store(norm_ptr + g * M + rows, n_f, mask=row_ok)
    n_t = tl.sqrt(_sum_squares(t_ptr + g * stride_tg, rows, row_ok, C2, stride_tm, stride_tc,
                               BLOCK_C))
    tl.store(teacher_norm_ptr + g * M + rows, n_t, mask=row_ok)


@triton.jit
def _relation_fwd_kernel(
    # pointers
    f_ptr, t_ptr, anchor_ptr,            # features (G, M, C1), (G, M, C2); anchors (G, K) int64
    ws_ptr,                              # out: fp32 workspace (``_state``): the loss partials
                                         # and, WITH_GRAD, norms of rows and slots, D, E parts
    h_ptr,                               # out (WITH_GRAD): h, rows of (G, M, >= K), f_model dtype
    loss_ptr,                            # out: 0-d fp32 loss
    # sizes
    M, K, C1, C2,
    inv_count,                           # 1 / (G M K): the partials are of the mean
    n_tickets,                           # WITH_GRAD: anchor-share tickets per group to zero
    beta, half_inv_beta, inv_beta,       # SmoothL1 threshold, 0.5 / beta, 1 / beta (0 if beta 0)
    # strides
    stride_fg, stride_fm, stride_fc, stride_tg, stride_tm, stride_tc, stride_ag, stride_ak,
    stride_hg, stride_hm,
    # meta-parameters
    BLOCK_M: tl.constexpr,      # rows per program
    BLOCK_K: tl.constexpr,      # anchors per relation tile
    BLOCK_C: tl.constexpr,      # channels per tl.dot step
    NUM_STAGES: tl.constexpr,   # software-pipelining depth of the channel loops
    PRECISION_F: tl.constexpr,  # tl.dot input precision per side ("ieee" keeps fp32 exact)
    PRECISION_T: tl.constexpr,
    WITH_GRAD: tl.constexpr,    # also write what the share kernels read (h, D, E, slot norms)
):
    """One (group, row block) against all K anchors: the sum of l(S_f - S_t) over its tiles,
    divided by ``G M K``, stored as the program's partial.  The program that draws the last
    ticket adds all partials in their fixed order (bitwise reproducible) into the loss."""
    g = tl.program_id(0).to(tl.int64)
    mb = tl.program_id(1)
    norm_ptr, teacher_norm_ptr, radial_row_ptr, anchor_norm_ptr, radial_part_ptr = _state(
        ws_ptr, tl.num_programs(0), M, K, tl.num_programs(1))
    rows = mb * BLOCK_M + tl.arange(0, BLOCK_M)
    row_ok = rows < M
    rows = rows.to(tl.int64)
    f_g = f_ptr + g * stride_fg
    t_g = t_ptr + g * stride_tg
    norm_f_g = norm_ptr + g * M
    norm_t_g = teacher_norm_ptr + g * M
    rn_f_x = 1.0 / _clamp_norm(tl.load(norm_f_g + rows, mask=row_ok, other=0.0))
    rn_t_x = 1.0 / _clamp_norm(tl.load(norm_t_g + rows, mask=row_ok, other=0.0))
    loss_rows = tl.zeros([BLOCK_M], dtype=tl.float32)
    radial_rows = tl.zeros([BLOCK_M], dtype=tl.float32)
    for k0 in range(0, K, BLOCK_K):
        s_f, s_t, n_f_y, n_t_y, slots, slot_ok = _anchor_block_products(
            f_g, t_g, norm_f_g, norm_t_g, anchor_ptr + g * stride_ag, rows, row_ok, k0, K, C1,
            C2, stride_fm, stride_fc, stride_tm, stride_tc, stride_ak, BLOCK_K, BLOCK_C,
            NUM_STAGES, PRECISION_F, PRECISION_T)
        part_loss, part_radial = _anchor_block_terms(
            s_f, s_t, rn_f_x, rn_t_x, n_f_y, n_t_y, rows, row_ok, slots, slot_ok, mb, g,
            anchor_norm_ptr, h_ptr, radial_part_ptr, K, stride_hg, stride_hm,
            beta, half_inv_beta, inv_beta, WITH_GRAD)
        loss_rows += part_loss
        radial_rows += part_radial
    n_parts = tl.num_programs(0) * tl.num_programs(1)
    tl.store(ws_ptr + g * tl.num_programs(1) + mb, tl.sum(loss_rows, axis=0) * inv_count)
    tl.debug_barrier()  # the partial is stored before the ticket is taken
    # fp32 tickets count exactly (up to 2^24 programs); acq_rel: every partial stored before an
    # earlier ticket is visible to the program that draws the last one.
    ticket = tl.atomic_add(_loss_ticket(ws_ptr, tl.num_programs(0), tl.num_programs(1)), 1.0,
                           sem="acq_rel")
    if ticket == n_parts - 1:
        total = tl.zeros([BLOCK_M], dtype=tl.float32)
        for p0 in range(0, n_parts, BLOCK_M):  # L2 reads (.cg): other programs wrote these
            offs_p = p0 + tl.arange(0, BLOCK_M)
            total += tl.load(ws_ptr + offs_p, mask=offs_p < n_parts, other=0.0,
                             cache_modifier=".cg")
        tl.store(loss_ptr, tl.sum(total, axis=0))
    if WITH_GRAD:
        tl.store(radial_row_ptr + g * M + rows, radial_rows, mask=row_ok)
        if mb == 0:
            tickets = _tickets(ws_ptr, tl.num_programs(0), M, K, tl.num_programs(1))
            for t0 in range(0, n_tickets, BLOCK_M):
                offs_t = t0 + tl.arange(0, BLOCK_M)
                tl.store(tickets + g * n_tickets + offs_t, tl.zeros([BLOCK_M], tl.float32),
                         mask=offs_t < n_tickets)


@triton.jit
def _partial_at(part_ptr, tile, split, part_row, part_col, part_chunks, SPLIT: tl.constexpr,
                BLOCK_A: tl.constexpr, BLOCK_O: tl.constexpr):
    """Where the anchor-share partial of (tile, split) lives: ``BLOCK_A`` chunks of ``BLOCK_O``
    fp32, chunk ``q`` at row ``q // part_chunks``, column ``part_col + (q % part_chunks) *
    BLOCK_O`` of the ``part_row``-wide fp32 rows at ``part_ptr``; ``[BLOCK_A, BLOCK_O]``."""
    q = (tile * SPLIT + split) * BLOCK_A + tl.arange(0, BLOCK_A)
    return (part_ptr + (q // part_chunks)[:, None] * part_row + part_col
            + ((q % part_chunks) * BLOCK_O)[:, None] + tl.arange(0, BLOCK_O)[None, :])


@triton.jit
def _share_epilogue(acc, f_g, anchor_g, anchor_norm_ptr, radial_part_ptr, share_ptr, g, slots,
                    slot_ok, offs_o, o_ok, K, C1, NMB, inv_count, stride_fm, stride_fc,
                    stride_ak, BLOCK_A: tl.constexpr):
    """The finished share of each first slot, per unit upstream gradient, from
    ``acc = sum_i h[i, a] u_i`` (all rows)."""
    # E_a from the forward's per-row-block partials, in a fixed order.
    radial = tl.zeros([BLOCK_A], dtype=tl.float32)
    for mb in range(NMB):
        radial += tl.load(radial_part_ptr + (g * NMB + mb) * K + slots, mask=slot_ok, other=0.0)
    # Repeats: how many slots name this slot's row, and whether an earlier one does.
    x_rows = tl.load(anchor_g + slots * stride_ak, mask=slot_ok, other=-1)
    repeats = tl.zeros([BLOCK_A], dtype=tl.int32)
    earlier = tl.zeros([BLOCK_A], dtype=tl.int32)
    for y0 in range(0, K, BLOCK_A):
        ys = y0 + tl.arange(0, BLOCK_A)
        y_rows = tl.load(anchor_g + ys * stride_ak, mask=ys < K, other=-2)
        same = x_rows[:, None] == y_rows[None, :]
        repeats += tl.sum(same.to(tl.int32), axis=1)
        earlier += tl.sum((same & (ys[None, :] < slots[:, None])).to(tl.int32), axis=1)
    first = slot_ok & (earlier == 0)
    n_r = tl.load(anchor_norm_ptr + g * K + slots, mask=slot_ok, other=1.0)
    rn_r = 1.0 / _clamp_norm(n_r)
    radial = tl.where(n_r >= _EPS, radial, 0.0)  # below eps F.normalize is just f / eps
    mask = first[:, None] & o_ok[None, :]
    f_r = tl.load(f_g + x_rows[:, None] * stride_fm + offs_o[None, :] * stride_fc,
                  mask=mask, other=0.0).to(tl.float32)
    weight = inv_count * repeats.to(tl.float32) * rn_r
    share = (acc - (radial * rn_r)[:, None] * f_r) * weight[:, None]
    tl.store(share_ptr + (g * K + slots)[:, None] * C1 + offs_o[None, :],
             share.to(share_ptr.dtype.element_ty), mask=mask)


@triton.jit
def _anchor_share_kernel(
    # pointers
    f_ptr, anchor_ptr,                   # model features (G, M, C1), anchors (G, K)
    ws_ptr,                              # the forward's fp32 workspace (``_state``)
    h_ptr,                               # h rows of (G, M, >= K)
    share_ptr,                           # out: anchor share of first slots (G, K, C1), f dtype
    part_ptr,                            # SPLIT > 1: fp32 rows (G * M, part_row), the free
                                         # columns of h's rows in the gradient's buffer
    # sizes
    M, K, C1, NMB,                       # NMB: the forward's row blocks
    inv_count,                           # 1 / (G M K)
    split_rows,                          # rows per split (a multiple of BLOCK_R)
    part_row, part_col, part_chunks,     # SPLIT > 1: fp32 row stride of part_ptr, first free
                                         # column, BLOCK_O-wide chunks per row
    # strides
    stride_fg, stride_fm, stride_fc, stride_ag, stride_ak, stride_hg, stride_hm,
    # meta-parameters
    BLOCK_A: tl.constexpr,      # slots per program
    BLOCK_O: tl.constexpr,      # output channels per program
    BLOCK_R: tl.constexpr,      # rows per tl.dot step
    SPLIT: tl.constexpr,        # programs per (slot block, channel block), each over a row range
    NUM_STAGES: tl.constexpr,   # software-pipelining depth of the row loop
    PRECISION: tl.constexpr,    # tl.dot input precision ("ieee" for fp32 features)
):
    """``share[a] = count_r / (G M K n_r) (sum_i h[i,a] u_i - [|f_r| >= eps] E_a u_r)`` for the
    first slot ``a`` of every distinct anchor row ``r``: repeated slots have identical columns,
    so the first carries ``count_r`` times its share and the others none.  Per unit upstream
    gradient, like the whole gradient the forward forms.

    With ``SPLIT > 1`` the rows are split over ``SPLIT`` programs (few slot and channel blocks
    leave multiprocessors idle otherwise): each stores its fp32 partial sum, takes a ticket
    from a counter that the forward zeroed, and the program that draws the last ticket adds
    the ``SPLIT`` partials in split order (fixed, so bitwise reproducible) and finishes."""
    g = tl.program_id(0).to(tl.int64)
    norm_ptr, _, _, anchor_norm_ptr, radial_part_ptr = _state(ws_ptr, tl.num_programs(0), M, K,
                                                              NMB)
    slot_block = tl.program_id(1)
    slots = slot_block * BLOCK_A + tl.arange(0, BLOCK_A)
    slot_ok = slots < K
    o_block = tl.program_id(2) // SPLIT
    split = tl.program_id(2) % SPLIT
    offs_o = o_block * BLOCK_O + tl.arange(0, BLOCK_O)
    o_ok = offs_o < C1
    f_g = f_ptr + g * stride_fg
    h_g = h_ptr + g * stride_hg
    # A = sum_i h[i, a] u_i: a (slots x rows) @ (rows x channels) product over this split's rows.
    acc = tl.zeros([BLOCK_A, BLOCK_O], dtype=tl.float32)
    offs_r = tl.arange(0, BLOCK_R)
    r_start = split * split_rows
    r_end = tl.minimum(r_start + split_rows, M)
    for r0 in tl.range(r_start, r_end, BLOCK_R, num_stages=NUM_STAGES):
        rows = (r0 + offs_r).to(tl.int64)
        row_ok = rows < r_end
        h_t = tl.load(h_g + rows[None, :] * stride_hm + slots[:, None],
                      mask=slot_ok[:, None] & row_ok[None, :], other=0.0)
        rn = 1.0 / _clamp_norm(tl.load(norm_ptr + g * M + rows, mask=row_ok, other=1.0))
        f_rows = tl.load(f_g + rows[:, None] * stride_fm + offs_o[None, :] * stride_fc,
                         mask=row_ok[:, None] & o_ok[None, :], other=0.0)
        # h[i, a] / n_i times the raw rows: the (rows x slots) scaling is half the size of the
        # (rows x channels) one, and the feature tile goes to the dot as loaded.
        h_t = (h_t.to(tl.float32) * rn[None, :]).to(f_rows.dtype)
        acc = tl.dot(h_t, f_rows, acc, input_precision=PRECISION)
    if SPLIT == 1:
        _share_epilogue(acc, f_g, anchor_ptr + g * stride_ag, anchor_norm_ptr, radial_part_ptr,
                        share_ptr, g, slots, slot_ok, offs_o, o_ok, K, C1, NMB, inv_count,
                        stride_fm, stride_fc, stride_ak, BLOCK_A)
    else:
        tile = (g * tl.num_programs(1) + slot_block) * (tl.num_programs(2) // SPLIT) + o_block
        tl.store(_partial_at(part_ptr, tile, split, part_row, part_col, part_chunks, SPLIT,
                             BLOCK_A, BLOCK_O), acc)
        tl.debug_barrier()  # every thread's partial is stored before the ticket is taken
        # fp32 tickets count exactly; acq_rel: the partials stored before an earlier ticket
        # are visible to the program that draws a later one.
        ticket = tl.atomic_add(_tickets(ws_ptr, tl.num_programs(0), M, K, NMB) + tile, 1.0,
                               sem="acq_rel")
        if ticket == SPLIT - 1:
            acc = tl.zeros([BLOCK_A, BLOCK_O], dtype=tl.float32)
            for s_i in range(SPLIT):  # L2 reads (.cg): other programs wrote these
                acc += tl.load(_partial_at(part_ptr, tile, s_i, part_row, part_col, part_chunks,
                                           SPLIT, BLOCK_A, BLOCK_O), cache_modifier=".cg")
            _share_epilogue(acc, f_g, anchor_ptr + g * stride_ag, anchor_norm_ptr,
                            radial_part_ptr, share_ptr, g, slots, slot_ok, offs_o, o_ok, K, C1,
                            NMB, inv_count, stride_fm, stride_fc, stride_ak, BLOCK_A)


@triton.jit
def _row_share_kernel(
    # pointers
    f_ptr, anchor_ptr,                   # model features (G, M, C1), anchors (G, K)
    ws_ptr,                              # the forward's fp32 workspace (``_state``)
    share_ptr,                           # anchor shares of first slots (G, K, C1)
    h_ptr,                               # h rows of (G, M, >= K); may be grad's own buffer
    grad_ptr,                            # out: gradient per unit upstream gradient,
                                         # (G, M, C1) contiguous
    # sizes
    M, K, C1, NMB,                       # NMB: the forward's row blocks
    inv_count,                           # 1 / (G M K)
    # strides
    stride_fg, stride_fm, stride_fc, stride_ag, stride_ak, stride_hg, stride_hm,
    # meta-parameters
    BLOCK_M: tl.constexpr,      # rows per program
    BLOCK_O: tl.constexpr,      # output channels per step
    BLOCK_K: tl.constexpr,      # slots per step: K_PAD (all) when RESIDENT
    BLOCK_Y: tl.constexpr,      # slots compared per step when finding a row's first slot
    RESIDENT: tl.constexpr,     # hold the rows' h on chip (then grad may alias h)
    PRECISION: tl.constexpr,    # tl.dot input precision ("ieee" for fp32 features)
):
    """``grad_i = 1 / (G M K n_i) (sum_a h[i,a] u_{r_a} - [|f_i| >= eps] D_i u_i) + share_i``
    for a block of rows, ``share_i`` the anchor share when row i is an anchor (of its first
    slot): the gradient per unit upstream gradient."""
    g = tl.program_id(0).to(tl.int64)
    norm_ptr, _, radial_row_ptr, anchor_norm_ptr, _ = _state(ws_ptr, tl.num_programs(0), M, K,
                                                             NMB)
    rows = tl.program_id(1) * BLOCK_M + tl.arange(0, BLOCK_M)
    row_ok = rows < M
    rows = rows.to(tl.int64)
    f_g = f_ptr + g * stride_fg
    a_g = anchor_ptr + g * stride_ag
    h_rows = h_ptr + g * stride_hg + rows[:, None] * stride_hm
    offs_k = tl.arange(0, BLOCK_K)
    if RESIDENT:
        # All of the rows' h, read before any gradient is written: the two may share memory,
        # and the barrier keeps every warp's reads ahead of every warp's writes.
        k_ok = offs_k < K
        h = tl.load(h_rows + offs_k[None, :], mask=row_ok[:, None] & k_ok[None, :], other=0.0)
        tl.debug_barrier()
        a_rows = tl.load(a_g + offs_k * stride_ak, mask=k_ok, other=0)
        rn_a = 1.0 / _clamp_norm(tl.load(anchor_norm_ptr + g * K + offs_k, mask=k_ok, other=1.0))
        # h[i, a] / n_a, once: the channel loop's products take the anchors' raw features.
        h = (h.to(tl.float32) * rn_a[None, :]).to(h.dtype)
    # First slot naming each row (K if it is no anchor).
    slot_of = tl.full([BLOCK_M], K, dtype=tl.int32)
    for y0 in range(0, K, BLOCK_Y):
        ys = y0 + tl.arange(0, BLOCK_Y)
        y_rows = tl.load(a_g + ys * stride_ak, mask=ys < K, other=-1)
        hit = tl.where(rows[:, None] == y_rows[None, :], ys[None, :], K)
        slot_of = tl.minimum(slot_of, tl.min(hit, axis=1))
    is_anchor = slot_of < K
    n_x = tl.load(norm_ptr + g * M + rows, mask=row_ok, other=1.0)
    rn_x = 1.0 / _clamp_norm(n_x)
    radial = tl.load(radial_row_ptr + g * M + rows, mask=row_ok, other=0.0)
    radial = tl.where(n_x >= _EPS, radial, 0.0)  # below eps F.normalize is just f / eps
    share_rows = share_ptr + (g * K + slot_of.to(tl.int64))[:, None] * C1
    grad_rows = grad_ptr + (g * M + rows)[:, None] * C1
    for o0 in range(0, C1, BLOCK_O):
        offs_o = o0 + tl.arange(0, BLOCK_O)
        o_ok = offs_o < C1
        if RESIDENT:
            f_a = tl.load(f_g + a_rows[:, None] * stride_fm + offs_o[None, :] * stride_fc,
                          mask=k_ok[:, None] & o_ok[None, :], other=0.0)
            acc = tl.dot(h, f_a, input_precision=PRECISION)
        else:
            acc = tl.zeros([BLOCK_M, BLOCK_O], dtype=tl.float32)
            for k0 in range(0, K, BLOCK_K):
                slots = k0 + offs_k
                k_ok = slots < K
                h_t = tl.load(h_rows + slots[None, :], mask=row_ok[:, None] & k_ok[None, :],
                              other=0.0)
                a_rows = tl.load(a_g + slots * stride_ak, mask=k_ok, other=0)
                rn_a = 1.0 / _clamp_norm(tl.load(anchor_norm_ptr + g * K + slots, mask=k_ok,
                                                 other=1.0))
                f_a = tl.load(f_g + a_rows[:, None] * stride_fm + offs_o[None, :] * stride_fc,
                              mask=k_ok[:, None] & o_ok[None, :], other=0.0)
                h_t = (h_t.to(tl.float32) * rn_a[None, :]).to(f_a.dtype)
                acc = tl.dot(h_t, f_a, acc, input_precision=PRECISION)
        mask = row_ok[:, None] & o_ok[None, :]
        f_x = tl.load(f_g + rows[:, None] * stride_fm + offs_o[None, :] * stride_fc, mask=mask,
                      other=0.0).to(tl.float32)
        out = (acc - (radial * rn_x)[:, None] * f_x) * (inv_count * rn_x)[:, None]
        out += tl.load(share_rows + offs_o[None, :], mask=is_anchor[:, None] & mask,
                       other=0.0).to(tl.float32)
        tl.store(grad_rows + offs_o[None, :], out.to(grad_ptr.dtype.element_ty), mask=mask)


# ----------------------------------------------------------------------------------------------
# Launchers
# ----------------------------------------------------------------------------------------------
_FLOAT_DTYPES = (torch.float32, torch.float16, torch.bfloat16)


# Host-side integer helpers in plain Python (triton.cdiv and triton.next_power_of_2 are
# constexpr functions, a few microseconds a call; the launchers are on the host's critical
# path at the benchmark shapes).
def _cdiv(a: int, b: int) -> int:
    return -(-a // b)


def _next_pow2(n: int) -> int:
    return 1 << max(0, n - 1).bit_length()


def _gpu_tiles(t: torch.Tensor) -> bool:
    """Whether launches on ``t`` take the GPU tiles (else the interpreter's small ones);
    ``benchmarks/ptxas_report.py`` replaces it to compile the GPU tiles on a CPU machine."""
    return t.device.type == "cuda"


def _config(f_model: torch.Tensor, f_teacher: torch.Tensor) -> dict:
    """Tile sizes of the forward and anchor-share kernels (fixed, not autotuned: the reduction
    order, hence every bit, depends on them), and ``resident_k``, the widest ``next_pow2(K)``
    whose h the row kernel holds on chip (``_row_tiles``).

    Interpreter: small tiles, so tests at small shapes cross every block border, and a resident
    limit of 32 slots, so they take both row-kernel paths.  GPU, 16-bit features: the fastest of
    ``benchmarks/tune_relation_loss.py`` on the H100 (bf16, spatial shape: forward 128 x 128
    tiles 0.140 ms against 0.218 for 128 x 64; anchor share 64 x 128 0.087 ms against 0.117 for
    64 x 64).  ``norm_r`` x ``norm_c``: rows x channels per step of the norm pass, whose loads
    are not pipelined (``_sum_squares``), so its programs are many and small (H200, bf16,
    2026-12-20: 0.044 ms a call at both benchmark shapes, 0.037 with 64 channels).
    ``share_split``: the most programs that share an anchor-share tile's rows
    (``_share_split``): 8 for 16-bit features on the GPU (its GPU tests passed, H200,
    2026-12-20), 1 for fp32 ones (not timed), 2 in the interpreter.  fp32 features run IEEE
    FMA dots and get narrower tiles.
    """
    if not _gpu_tiles(f_model):
        return dict(fwd_m=32, fwd_k=32, c=32, fwd_stages=1, fwd_warps=4, share_a=32, share_o=32,
                    share_r=32, share_stages=1, share_warps=4, share_split=2, norm_r=16,
                    norm_c=32, resident_k=32)
    if torch.float32 in (f_model.dtype, f_teacher.dtype):
        return dict(fwd_m=64, fwd_k=64, c=32, fwd_stages=2, fwd_warps=4, share_a=64, share_o=64,
                    share_r=32, share_stages=2, share_warps=4, share_split=1, norm_r=32,
                    norm_c=64, resident_k=256)
    return dict(fwd_m=128, fwd_k=128, c=64, fwd_stages=3, fwd_warps=8, share_a=64, share_o=128,
                share_r=64, share_stages=3, share_warps=4, share_split=8, norm_r=32,
                norm_c=128, resident_k=1024)


def _row_tiles(cfg: dict, f_model: torch.Tensor, K: int) -> tuple[dict, bool]:
    """Row-kernel launch parameters for ``K`` slots and whether h is resident.

    Resident h takes ``BLOCK_M x next_pow2(K)`` of shared memory next to the stages of the
    ``next_pow2(K) x BLOCK_O`` anchor tile. Sizes checked by compiling for sm_90 (ptxas: no
    spills; shared memory under the 227 KiB of a block): K 256 176 KiB, 512 200 KiB,
    1024 192 KiB. Timed on a GPU at K 256 and 512 only; 128-row tiles at K 256 read the
    anchors' features half as often. At least 16 slots: ``tl.dot`` needs
    a reduction width of 16 when compiled (the interpreter does not check).
    """
    k_pad = max(16, _next_pow2(K))
    if not _gpu_tiles(f_model):
        tiles = dict(BLOCK_M=16, BLOCK_O=32, num_warps=4, num_stages=1)
    elif f_model.dtype == torch.float32:
        tiles = dict(BLOCK_M=32, BLOCK_O=64, num_warps=4, num_stages=2)
    elif k_pad <= 256:  # H200, bf16, K 256: 0.104 ms against 0.118 for 64 x 128 tiles of 2 stages
        tiles = dict(BLOCK_M=128, BLOCK_O=64, num_warps=8, num_stages=3)
    elif k_pad <= 512:
        tiles = dict(BLOCK_M=64, BLOCK_O=64, num_warps=8, num_stages=2)
    else:  # 64 x 1024 of h: one stage of 32 channels (32 x 32 tiles of 4 warps spill)
        tiles = dict(BLOCK_M=64, BLOCK_O=32, num_warps=8, num_stages=1)
    resident = k_pad <= cfg["resident_k"]
    if not resident and _gpu_tiles(f_model) and f_model.dtype != torch.float32:
        tiles = dict(BLOCK_M=64, BLOCK_O=128, num_warps=8, num_stages=3)
    block_k = k_pad if resident else cfg["share_r"]
    return {**tiles, "BLOCK_K": block_k, "BLOCK_Y": min(block_k, 64)}, resident


@functools.cache
def _multiprocessors(device: torch.device) -> int:
    return torch.cuda.get_device_properties(device).multi_processor_count


def _share_width(cfg: dict, f_model: torch.Tensor, K: int, h_in_grad: bool):
    """``(share_o, _share_split(...))``: channels per anchor-share program and the split of
    its rows.  ``cfg["share_o"]``, halved (down to 64) while even the split grid would leave
    multiprocessors idle.  Each program loops over all M rows (or its split's share of them),
    reading its ``BLOCK_A`` columns of h and ``BLOCK_O`` channels of every row: halving the
    width doubles what the grid reads in all, a split does not, so the split comes first.
    With few slot blocks (the temporal shape: G 1, K 512 gives 8) the channel blocks and the
    split are the parallelism; an occupancy rule, measured only where it keeps the swept width
    (spatial)."""
    width = cfg["share_o"]
    G, _, C1 = f_model.shape
    slot_blocks = G * _cdiv(K, cfg["share_a"])
    while True:
        split = _share_split(cfg, f_model, K, width, h_in_grad)
        if (not _gpu_tiles(f_model) or width <= 64
                or slot_blocks * _cdiv(C1, width) * split[0] >= _multiprocessors(f_model.device)):
            return width, split
        width //= 2


class _Plan(NamedTuple):
    """Everything about a call's launches that its shapes and dtypes fix (``_plan``)."""

    nmb: int                # the forward's row blocks per group
    ws_fwd: int             # workspace elements of a loss without gradient (``_state``)
    ws_grad: int            # and with the gradient kernels' state
    h_in_grad: bool         # h lives in the gradient's buffer
    inv_count: float        # 1 / (G M K)
    norm_grid: tuple
    norm_meta: dict
    fwd_grid: tuple
    fwd_meta: tuple         # the forward's meta-parameters and num_warps, by WITH_GRAD
    share_grid: tuple
    share_meta: dict        # the anchor-share kernel's meta-parameters, SPLIT included
    share_sizes: tuple      # its (split_rows, part_row, part_col, part_chunks)
    n_tickets: int          # anchor-share tickets per group (0 without a split)
    row_grid: tuple
    row_meta: dict
    # The four kernels' launches, repeated without the JIT's argument binding (``LaunchCache``)
    # under keys of what a call may change: the layouts and data alignment of its inputs.
    norm_launch: LaunchCache
    fwd_launch: LaunchCache
    share_launch: LaunchCache
    row_launch: LaunchCache


_PLANS: dict = {}


def _plan(f_model: torch.Tensor, f_teacher: torch.Tensor, K: int) -> _Plan:
    """The launch plan of a call, built once per (device, dtypes, sizes) and then looked up:
    the launchers sit on the host's critical path at the benchmark shapes, and the tile rules
    (``_config``, ``_row_tiles``, ``_share_width``) cost more host time than the lookup.
    Tools that change those rules (``benchmarks/tune_relation_loss.py``, ``ptxas_report``)
    clear ``_PLANS``."""
    key = (f_model.device, f_model.dtype, f_teacher.dtype, *f_model.shape, f_teacher.shape[2], K)
    plan = _PLANS.get(key)
    if plan is None:
        plan = _PLANS[key] = _build_plan(f_model, f_teacher, K)
    return plan


def _share_split(cfg: dict, f_model: torch.Tensor, K: int, share_o: int, h_in_grad: bool):
    """``(SPLIT, part_row, part_col, part_chunks)``: how many programs share the rows of one
    anchor-share tile, and where their fp32 partials go: the gradient's buffer, which holds
    nothing but h until the row kernel writes the gradient, seen as fp32 rows ``part_row`` wide
    whose columns from ``part_col`` on (past h's, 128-byte aligned; all when h has a buffer of
    its own) take ``part_chunks`` chunks of ``share_o`` fp32 each.  No extra memory.

    GPU: where the unsplit tiles are fewer than the multiprocessors, doubled (up to
    ``cfg["share_split"]``) while the grid holds fewer than two programs per multiprocessor, as
    long as every split keeps 8 row steps.  Measured on the H200 (bf16, 2026-12-20): the
    temporal shape (64 tiles of 128 channels) takes SPLIT 8 and its anchor share 0.233 ms
    against 0.311 unsplit; the spatial shape (256 tiles) is left whole, since a split of 2 took
    0.116 ms there against 0.082.  The interpreter splits in ``cfg["share_split"]`` where that
    fits, so the CPU tests take both paths.  1 where the partials do not fit the free space or
    the buffer's rows are not 16-byte multiples."""
    G, M, C1 = f_model.shape
    size = f_model.element_size()
    part_row = C1 * size // 4
    part_col = -(-K * size // 128) * 32 if h_in_grad else 0
    part_chunks = (part_row - part_col) // share_o
    tiles = G * _cdiv(K, cfg["share_a"]) * _cdiv(C1, share_o)
    if C1 * size % 16 or part_chunks < 1:
        return 1, part_row, part_col, part_chunks
    if _gpu_tiles(f_model):
        split, sms = 1, _multiprocessors(f_model.device)
        while (tiles < sms and tiles * split < 2 * sms and split < cfg["share_split"]
               and M >= 2 * split * 8 * cfg["share_r"]):
            split *= 2
    else:
        split = cfg["share_split"] if M >= cfg["share_split"] * cfg["share_r"] else 1
    while split > 1 and tiles * split * cfg["share_a"] > G * M * part_chunks:
        split //= 2
    return split, part_row, part_col, part_chunks


def _build_plan(f_model: torch.Tensor, f_teacher: torch.Tensor, K: int) -> _Plan:
    G, M, C1 = f_model.shape
    cfg = _config(f_model, f_teacher)
    nmb = _cdiv(M, cfg["fwd_m"])  # the loss kernel's row blocks per group
    row_tiles, resident = _row_tiles(cfg, f_model, K)
    # h can live in the gradient's buffer: it fits its rows, and the row kernel holds it on
    # chip, so it may write the gradient over it.
    h_in_grad = K <= C1 and resident
    slot_blocks = _cdiv(K, cfg["share_a"])
    share_o, (split, *parts) = _share_width(cfg, f_model, K, h_in_grad)
    n_tickets = slot_blocks * _cdiv(C1, share_o) if split > 1 else 0
    split_rows = _cdiv(_cdiv(M, split), cfg["share_r"]) * cfg["share_r"]
    precision = _precision(f_model.dtype)
    return _Plan(
        nmb=nmb, ws_fwd=G * (nmb + 2 * M) + 1,
        ws_grad=G * (nmb * (K + 1) + 3 * M + K + n_tickets) + 1,
        h_in_grad=h_in_grad, inv_count=1.0 / (G * M * K),
        norm_grid=(G, _cdiv(M, cfg["norm_r"])),
        norm_meta=dict(BLOCK_R=cfg["norm_r"], BLOCK_C=cfg["norm_c"], num_warps=4),
        fwd_grid=(G, nmb),
        fwd_meta=tuple(dict(BLOCK_M=cfg["fwd_m"], BLOCK_K=cfg["fwd_k"], BLOCK_C=cfg["c"],
                            NUM_STAGES=cfg["fwd_stages"],
                            PRECISION_F=precision, PRECISION_T=_precision(f_teacher.dtype),
                            WITH_GRAD=with_grad, num_warps=cfg["fwd_warps"])
                       for with_grad in (False, True)),
        share_grid=(G, slot_blocks, _cdiv(C1, share_o) * split),
        share_meta=dict(BLOCK_A=cfg["share_a"], BLOCK_O=share_o, BLOCK_R=cfg["share_r"],
                        SPLIT=split, NUM_STAGES=cfg["share_stages"], PRECISION=precision,
                        num_warps=cfg["share_warps"]),
        share_sizes=(split_rows, *parts), n_tickets=n_tickets,
        row_grid=(G, _cdiv(M, row_tiles["BLOCK_M"])),
        row_meta=dict(RESIDENT=resident, PRECISION=precision, **row_tiles),
        norm_launch=LaunchCache(_row_norms_kernel),
        fwd_launch=LaunchCache(_relation_fwd_kernel),
        share_launch=LaunchCache(_anchor_share_kernel),
        row_launch=LaunchCache(_row_share_kernel),
    )


def _launch_key(with_grad: bool, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor) -> tuple:
    """What may change between calls of one plan and enters Triton's specialisation: the
    strides of a call's inputs ``a, b, c`` (their dtypes and sizes are the plan's) and whether
    their data is 16-byte aligned.  The buffers a call allocates itself (workspace, gradient,
    h, shares) are aligned by the allocator and laid out by the plan.  Spelled out for three
    tensors: the launchers call it on the host's critical path."""
    return (with_grad, a.stride(), b.stride(), c.stride(), a.data_ptr() % 16 == 0,
            b.data_ptr() % 16 == 0, c.data_ptr() % 16 == 0)


def _precision(dtype: torch.dtype) -> str:
    # fp32 inputs: exact IEEE products (TF32 would drop 13 mantissa bits); 16-bit: tensor cores.
    return "ieee" if dtype == torch.float32 else "tf32"


def _forward(f_model, f_teacher, anchors, beta, with_grad):
    """``(loss, grad)``: the 0-d fp32 loss and, ``with_grad``, the gradient w.r.t. ``f_model``
    per unit upstream gradient (else None).  All four kernels run here: the gradient needs
    nothing from the upstream one but a final scale (``_backward``), and formed in the
    forward it is on the GPU while the host hands over to the backward."""
    G, M, C1 = f_model.shape
    K = anchors.shape[1]
    device = f_model.device
    patch_interpreter_loops()
    plan = _plan(f_model, f_teacher, K)
    ws = torch.empty(plan.ws_grad if with_grad else plan.ws_fwd, dtype=torch.float32,
                     device=device)
    loss = torch.empty((), dtype=torch.float32, device=device)
    grad = None
    h = ws  # without a gradient h is never dereferenced: any tensor stands in
    if with_grad:
        grad = torch.empty(G, M, C1, dtype=f_model.dtype, device=device)
        h = grad if plan.h_in_grad else torch.empty(G, M, K, dtype=f_model.dtype, device=device)
    if G * M == 0:
        return loss.fill_(float("nan")), grad
    h_strides = (h.stride(0), h.stride(1)) if with_grad else (0, 0)
    key = _launch_key(with_grad, f_model, f_teacher, anchors)
    _, fs, ts, as_ = key[:4]
    C2 = f_teacher.shape[2]
    with device_guard(f_model):
        plan.norm_launch(key, plan.norm_grid,
                         (f_model, f_teacher, ws, M, K, plan.nmb, C1, C2, *fs, *ts),
                         plan.norm_meta)
        plan.fwd_launch(
            key, plan.fwd_grid,
            (f_model, f_teacher, anchors, ws, h, loss, M, K, C1, C2, plan.inv_count,
             plan.n_tickets, beta, 0.5 / beta if beta > 0 else 0.0,
             1.0 / beta if beta > 0 else 0.0, *fs, *ts, *as_, *h_strides),
            plan.fwd_meta[with_grad])
        if with_grad:
            shares = torch.empty(G, K, C1, dtype=f_model.dtype, device=device)
            # With a split the partials go to grad's free columns, as fp32 (any tensor
            # otherwise).
            parts = grad.view(torch.float32) if plan.n_tickets else grad
            plan.share_launch(
                key, plan.share_grid,
                (f_model, anchors, ws, h, shares, parts, M, K, C1, plan.nmb, plan.inv_count,
                 *plan.share_sizes, *fs, *as_, *h_strides), plan.share_meta)
            plan.row_launch(
                key, plan.row_grid,
                (f_model, anchors, ws, shares, h, grad, M, K, C1, plan.nmb, plan.inv_count,
                 *fs, *as_, *h_strides), plan.row_meta)
    return loss, grad


def _backward(grad_loss: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """``dloss * grad`` in place: the gradient w.r.t. ``f_model`` from the forward's gradient
    per unit upstream gradient (one elementwise pass; rounded twice where ``dloss != 1``).
    PyTorch's ``mul_`` with a 0-d fp32 factor on 16-bit data takes its casting loop, 0.11 ms
    of GPU time at the benchmark shapes (H200, 2026-12-20).  A Triton kernel in its place cut
    the GPU-bound temporal call from 0.81 to 0.73 ms but made the host-bound spatial one slower
    (0.60-0.65 against 0.47 ms, same machine, cause not found), so it stays one PyTorch op."""
    return grad.mul_(grad_loss)


# ----------------------------------------------------------------------------------------------
# torch.library registration and autograd
# ----------------------------------------------------------------------------------------------
@torch.library.custom_op("paiworld::relation_loss_fwd", mutates_args=())
def _relation_loss_fwd(f_model: torch.Tensor, f_teacher: torch.Tensor, anchors: torch.Tensor,
                       beta: float, with_grad: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """``(loss, grad)``: the 0-d fp32 loss and, ``with_grad``, the gradient w.r.t. ``f_model``
    per unit upstream gradient, ``(G, M, C1)`` in ``f_model``'s dtype (else an empty
    tensor)."""
    loss, grad = _forward(f_model, f_teacher, anchors, beta, with_grad)
    return loss, f_model.new_empty(0) if grad is None else grad


@_relation_loss_fwd.register_fake
def _(f_model, f_teacher, anchors, beta, with_grad):
    loss = f_model.new_empty((), dtype=torch.float32)
    return loss, f_model.new_empty(f_model.shape if with_grad else 0)


@torch.library.custom_op("paiworld::relation_loss_bwd", mutates_args=("grad",))
def _relation_loss_bwd(grad_loss: torch.Tensor, grad: torch.Tensor) -> None:
    """Scales the forward's gradient ``grad`` by ``grad_loss`` in place."""
    _backward(grad_loss, grad)


def _consume(ctx) -> None:
    """The backward scales the forward's gradient in place: allow it once per forward."""
    if ctx.consumed:
        raise RuntimeError("the triton relation_loss backward scales the gradient its forward "
                           "formed in place, so it runs once per forward; for a second "
                           "backward (retain_graph) use backend='reference' or 'cpp'")
    ctx.consumed = True


def _setup_context(ctx, inputs, output):
    _f_model, _f_teacher, _anchors, _beta, with_grad = inputs
    _, grad = output
    ctx.mark_non_differentiable(grad)
    # Only the loss is differentiable: no zero gradient materialised for the gradient output
    # (it would be f_model's size).
    ctx.set_materialize_grads(False)
    ctx.with_grad = with_grad
    ctx.consumed = False
    ctx.save_for_backward(grad)


def _backward_rule(ctx, grad_loss, _grad_grad):
    if grad_loss is None or not ctx.needs_input_grad[0]:
        return None, None, None, None, None
    if not ctx.with_grad:
        raise RuntimeError("paiworld::relation_loss_fwd ran with with_grad=False, so it formed "
                           "no gradient; call it with with_grad=True (relation_loss does when "
                           "f_model requires grad)")
    _consume(ctx)
    (grad,) = ctx.saved_tensors
    _relation_loss_bwd(grad_loss, grad)
    return grad, None, None, None, None


_relation_loss_fwd.register_autograd(_backward_rule, setup_context=_setup_context)


class _RelationLossEager(torch.autograd.Function):
    """The eager path: the same launchers as the custom ops, without their dispatch.
    Measured on the CPU with the kernels stubbed out, the custom-op route costs ~220 us of host
    time per forward + backward beyond the launchers' own ~80 us, which at the benchmark shapes
    is as much as the kernels' GPU time; under ``torch.compile`` the ops above are used."""

    @staticmethod
    def forward(ctx, f_model, f_teacher, anchors, beta):
        loss, grad = _forward(f_model, f_teacher, anchors, beta, True)
        ctx.consumed = False
        ctx.save_for_backward(grad)
        return loss

    @staticmethod
    def backward(ctx, grad_loss):
        _consume(ctx)
        (grad,) = ctx.saved_tensors
        return _backward(grad_loss, grad), None, None, None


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
        ``f_model``'s dtype and contiguous, rounds anchor rows twice (the anchor share is
        stored in that dtype before it is added), and every entry once more where the upstream
        gradient is not 1.  When ``f_model`` requires grad, the forward forms the gradient per
        unit upstream gradient (the backward's kernels run in it) and the backward scales it
        in place, so one backward per forward (a second one raises).

    Raises:
        TypeError: float64 features (the Triton path computes in fp32; use the reference).
    """
    for name, t in (("f_model", f_model), ("f_teacher", f_teacher)):
        if t.dtype not in _FLOAT_DTYPES:
            raise TypeError(f"{name}: the triton relation_loss supports float32, float16 and "
                            f"bfloat16, got {t.dtype} (use backend='reference' for float64)")
    with_grad = torch.is_grad_enabled() and f_model.requires_grad
    if torch.compiler.is_compiling():
        return _relation_loss_fwd(f_model, f_teacher, anchors, float(beta), with_grad)[0]
    if with_grad:
        return _RelationLossEager.apply(f_model, f_teacher, anchors, float(beta))
    return _forward(f_model, f_teacher, anchors, float(beta), False)[0]
