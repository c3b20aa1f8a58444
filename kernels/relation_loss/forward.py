"""The relation loss's forward kernels: the row norms of both sides, then the loss.

* ``row_norms_kernel``: the fp32 norm of every row of both sides into the workspace, one read
  of the inputs; it spares the loss kernel's programs a norm loop over their rows and one over
  every anchor block (an anchor's norm is its row's).
* ``relation_loss_kernel``: one program per (group, block of rows) loops over all anchors;
  per anchor block it takes the cosine tiles of both sides as matrix products of the raw
  features (``tl.dot``, fp32 accumulation) and scales them by the norms afterwards. SmoothL1
  sums, divided by ``G M K``, go to one partial per program; the program that takes the last
  ticket adds them in a fixed order into the loss. With ``WITH_GRAD`` it also writes ``h`` (in
  ``f_model``'s dtype, ``|h| <= 1``) for the gradient kernels, plus ``D`` per row and ``E`` per
  (row block, slot) partials, summed from the rounded ``h`` the gradient kernels read.
"""
import triton
import triton.language as tl

from .common import (
    clamp_norm,
    loss_ticket,
    rows_dot,
    share_tickets,
    smooth_l1,
    smooth_l1_grad,
    state_layout,
    sum_squares,
)

__all__ = ["row_norms_kernel", "relation_loss_kernel"]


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
    s_f = rows_dot(f_g, rows, row_ok, a_rows, slot_ok, C1, stride_fm, stride_fc, BLOCK_C,
                   NUM_STAGES, PRECISION_F)
    s_t = rows_dot(t_g, rows, row_ok, a_rows, slot_ok, C2, stride_tm, stride_tc, BLOCK_C,
                   NUM_STAGES, PRECISION_T)
    return s_f, s_t, n_f_y, n_t_y, slots, slot_ok


@triton.jit
def _anchor_block_terms(
    s_f, s_t, rn_f_x, rn_t_x, n_f_y, n_t_y, rows, row_ok, slots, slot_ok, mb, g,
    anchor_norm_ptr, h_ptr, radial_part_ptr, K, stride_hg, stride_hm,
    beta, half_inv_beta, inv_beta, WITH_GRAD: tl.constexpr,
):
    """SmoothL1 row sums of one ``[rows, slots]`` tile of raw products; with ``WITH_GRAD`` also
    its ``h`` (stored), the tile's ``D`` row sums (returned) and ``E`` column sums (stored)."""
    rn_f_y = 1.0 / clamp_norm(n_f_y)
    rn_t_y = 1.0 / clamp_norm(n_t_y)
    s_f = s_f * (rn_f_x[:, None] * rn_f_y[None, :])
    d = s_f - s_t * (rn_t_x[:, None] * rn_t_y[None, :])
    ok = row_ok[:, None] & slot_ok[None, :]
    loss_rows = tl.sum(tl.where(ok, smooth_l1(d, beta, half_inv_beta), 0.0), axis=1)
    radial_rows = tl.zeros_like(loss_rows)
    if WITH_GRAD:
        if mb == 0:  # every program sees all anchors; the first of the group keeps their norms
            tl.store(anchor_norm_ptr + g * K + slots, n_f_y, mask=slot_ok)
        h = tl.where(ok, smooth_l1_grad(d, beta, inv_beta), 0.0).to(h_ptr.dtype.element_ty)
        tl.store(h_ptr + g * stride_hg + rows[:, None] * stride_hm + slots[None, :], h, mask=ok)
        # D and E from the rounded h that the share kernels read.
        hs = h.to(tl.float32) * s_f
        radial_rows = tl.sum(hs, axis=1)
        tl.store(radial_part_ptr + (g * tl.num_programs(1) + mb) * K + slots,
                 tl.sum(hs, axis=0), mask=slot_ok)
    return loss_rows, radial_rows


@triton.jit
def row_norms_kernel(
    # pointers
    f_ptr, t_ptr,                        # features (G, M, C1), (G, M, C2)
    ws_ptr,                              # out: the workspace's row norms of both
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
        tl.store(loss_ticket(ws_ptr, tl.num_programs(0), NMB), 0.0)
    rows = tl.program_id(1) * BLOCK_R + tl.arange(0, BLOCK_R)
    row_ok = rows < M
    rows = rows.to(tl.int64)
    norm_ptr, teacher_norm_ptr, _, _, _ = state_layout(ws_ptr, tl.num_programs(0), M, K,
                                                       NMB)
    n_f = tl.sqrt(sum_squares(f_ptr + g * stride_fg, rows, row_ok, C1, stride_fm, stride_fc,
                              BLOCK_C))
    tl.store(norm_ptr + g * M + rows, n_f, mask=row_ok)
    n_t = tl.sqrt(sum_squares(t_ptr + g * stride_tg, rows, row_ok, C2, stride_tm, stride_tc,
                              BLOCK_C))
    tl.store(teacher_norm_ptr + g * M + rows, n_t, mask=row_ok)


@triton.jit
def relation_loss_kernel(
    # pointers
    f_ptr, t_ptr, anchor_ptr,            # features (G, M, C1), (G, M, C2); anchors (G, K) int64
    ws_ptr,                              # out: fp32 workspace: the loss partials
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
    norm_ptr, teacher_norm_ptr, radial_row_ptr, anchor_norm_ptr, radial_part_ptr = state_layout(
        ws_ptr, tl.num_programs(0), M, K, tl.num_programs(1))
    rows = mb * BLOCK_M + tl.arange(0, BLOCK_M)
    row_ok = rows < M
    rows = rows.to(tl.int64)
    f_g = f_ptr + g * stride_fg
    t_g = t_ptr + g * stride_tg
    norm_f_g = norm_ptr + g * M
    norm_t_g = teacher_norm_ptr + g * M
    rn_f_x = 1.0 / clamp_norm(tl.load(norm_f_g + rows, mask=row_ok, other=0.0))
    rn_t_x = 1.0 / clamp_norm(tl.load(norm_t_g + rows, mask=row_ok, other=0.0))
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
    ticket = tl.atomic_add(loss_ticket(ws_ptr, tl.num_programs(0), tl.num_programs(1)), 1.0,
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
            tickets = share_tickets(ws_ptr, tl.num_programs(0), M, K, tl.num_programs(1))
            for t0 in range(0, n_tickets, BLOCK_M):
                offs_t = t0 + tl.arange(0, BLOCK_M)
                tl.store(tickets + g * n_tickets + offs_t, tl.zeros([BLOCK_M], tl.float32),
                         mask=offs_t < n_tickets)

