"""The relation loss's gradient kernels (run in the forward when ``f_model`` needs a
gradient; the result is per unit upstream gradient).

* ``anchor_share_kernel``: one program per (group, slot block, channel block) reads the column
  of ``h`` of its slots for all rows, forms ``sum_i h u_i``, subtracts the radial part and
  writes the finished share of the first slot of every distinct anchor row (times its number
  of repeats) to a small ``(G, K, C1)`` buffer. Where those tiles are too few to fill the GPU,
  ``SPLIT`` programs share a tile's rows; their fp32 partials go to the gradient buffer's free
  columns and the program that takes the last ticket of the tile adds them in split order and
  finishes.
* ``row_share_kernel``: one program per (group, block of rows) loads its rows of ``h`` once
  (they stay on chip when ``RESIDENT``), then, channel block by channel block, forms
  ``h @ u_anchors``, subtracts the radial part, adds the share when the row is an anchor and
  writes the gradient over the ``h`` it has read (in place, its own rows only).

The products take raw feature tiles as loaded, against ``h`` scaled by the inverse norms of
the other side's rows and rounded to the features' dtype (the smaller of the two operands to
scale).
"""
import triton
import triton.language as tl

from .common import EPS, clamp_norm, compensated_add, share_tickets, state_layout

__all__ = ["anchor_share_kernel", "row_share_kernel"]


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
                    stride_ak, BLOCK_A: tl.constexpr, COMPENSATED: tl.constexpr):
    """The finished share of each first slot, per unit upstream gradient, from
    ``acc = sum_i h[i, a] u_i`` (all rows)."""
    # E_a from the forward's per-row-block partials, in a fixed order.
    radial = tl.zeros([BLOCK_A], dtype=tl.float32)
    carry = tl.zeros([BLOCK_A], dtype=tl.float32)
    for mb in range(NMB):
        part = tl.load(radial_part_ptr + (g * NMB + mb) * K + slots, mask=slot_ok, other=0.0)
        if COMPENSATED:
            radial, carry = compensated_add(radial, carry, part)
        else:
            radial += part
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
    rn_r = 1.0 / clamp_norm(n_r)
    radial = tl.where(n_r >= EPS, radial, 0.0)  # below eps F.normalize is just f / eps
    mask = first[:, None] & o_ok[None, :]
    f_r = tl.load(f_g + x_rows[:, None] * stride_fm + offs_o[None, :] * stride_fc,
                  mask=mask, other=0.0).to(tl.float32)
    weight = inv_count * repeats.to(tl.float32) * rn_r
    share = (acc - (radial * rn_r)[:, None] * f_r) * weight[:, None]
    tl.store(share_ptr + (g * K + slots)[:, None] * C1 + offs_o[None, :],
             share.to(share_ptr.dtype.element_ty), mask=mask)


@triton.jit
def _share_product(h_g, f_g, norm_g, slots, slot_ok, offs_o, o_ok, r_start, M, split_rows,
                   stride_fm, stride_fc, stride_hm, BLOCK_A: tl.constexpr,
                   BLOCK_O: tl.constexpr, BLOCK_R: tl.constexpr, NUM_STAGES: tl.constexpr,
                   COMPENSATED: tl.constexpr, PRECISION: tl.constexpr):
    """``A = sum_i h[i, a] u_i`` over rows ``r_start .. r_start + split_rows`` (clipped to M):
    a (slots x rows) @ (rows x channels) product, ``[BLOCK_A, BLOCK_O]`` fp32; with
    ``COMPENSATED`` the row steps' products are added with Kahan's compensation."""
    acc = tl.zeros([BLOCK_A, BLOCK_O], dtype=tl.float32)
    carry = tl.zeros([BLOCK_A, BLOCK_O], dtype=tl.float32)
    offs_r = tl.arange(0, BLOCK_R)
    r_end = tl.minimum(r_start + split_rows, M)
    for r0 in tl.range(r_start, r_end, BLOCK_R, num_stages=NUM_STAGES):
        rows = (r0 + offs_r).to(tl.int64)
        row_ok = rows < r_end
        h_t = tl.load(h_g + rows[None, :] * stride_hm + slots[:, None],
                      mask=slot_ok[:, None] & row_ok[None, :], other=0.0)
        rn = 1.0 / clamp_norm(tl.load(norm_g + rows, mask=row_ok, other=1.0))
        f_rows = tl.load(f_g + rows[:, None] * stride_fm + offs_o[None, :] * stride_fc,
                         mask=row_ok[:, None] & o_ok[None, :], other=0.0)
        # h[i, a] / n_i times the raw rows: the (rows x slots) scaling is half the size of the
        # (rows x channels) one, and the feature tile goes to the dot as loaded.
        h_t = (h_t.to(tl.float32) * rn[None, :]).to(f_rows.dtype)
        if COMPENSATED:
            acc, carry = compensated_add(acc, carry,
                                         tl.dot(h_t, f_rows, input_precision=PRECISION))
        else:
            acc = tl.dot(h_t, f_rows, acc, input_precision=PRECISION)
    return acc


@triton.jit
def anchor_share_kernel(
    # pointers
    f_ptr, anchor_ptr,                   # model features (G, M, C1), anchors (G, K)
    ws_ptr,                              # the forward's fp32 workspace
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
    COMPENSATED: tl.constexpr,  # Kahan-compensated row sum: long row ranges only (it costs
                                # a second accumulator tile of registers)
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
    norm_ptr, _, _, anchor_norm_ptr, radial_part_ptr = state_layout(
        ws_ptr, tl.num_programs(0), M, K, NMB)
    slot_block = tl.program_id(1)
    slots = slot_block * BLOCK_A + tl.arange(0, BLOCK_A)
    slot_ok = slots < K
    o_block = tl.program_id(2) // SPLIT
    split = tl.program_id(2) % SPLIT
    offs_o = o_block * BLOCK_O + tl.arange(0, BLOCK_O)
    o_ok = offs_o < C1
    f_g = f_ptr + g * stride_fg
    acc = _share_product(h_ptr + g * stride_hg, f_g, norm_ptr + g * M, slots, slot_ok, offs_o,
                         o_ok, split * split_rows, M, split_rows, stride_fm, stride_fc,
                         stride_hm, BLOCK_A, BLOCK_O, BLOCK_R, NUM_STAGES, COMPENSATED,
                         PRECISION)
    if SPLIT == 1:
        _share_epilogue(acc, f_g, anchor_ptr + g * stride_ag, anchor_norm_ptr, radial_part_ptr,
                        share_ptr, g, slots, slot_ok, offs_o, o_ok, K, C1, NMB, inv_count,
                        stride_fm, stride_fc, stride_ak, BLOCK_A, COMPENSATED)
    else:
        tile = (g * tl.num_programs(1) + slot_block) * (tl.num_programs(2) // SPLIT) + o_block
        tl.store(_partial_at(part_ptr, tile, split, part_row, part_col, part_chunks, SPLIT,
                             BLOCK_A, BLOCK_O), acc)
        tl.debug_barrier()  # every thread's partial is stored before the ticket is taken
        # fp32 tickets count exactly; acq_rel: the partials stored before an earlier ticket
        # are visible to the program that draws a later one.
        ticket = tl.atomic_add(share_tickets(ws_ptr, tl.num_programs(0), M, K, NMB) + tile, 1.0,
                               sem="acq_rel")
        if ticket == SPLIT - 1:
            acc = tl.zeros([BLOCK_A, BLOCK_O], dtype=tl.float32)
            for s_i in range(SPLIT):  # L2 reads (.cg): other programs wrote these
                acc += tl.load(_partial_at(part_ptr, tile, s_i, part_row, part_col, part_chunks,
                                           SPLIT, BLOCK_A, BLOCK_O), cache_modifier=".cg")
            _share_epilogue(acc, f_g, anchor_ptr + g * stride_ag, anchor_norm_ptr,
                            radial_part_ptr, share_ptr, g, slots, slot_ok, offs_o, o_ok, K, C1,
                            NMB, inv_count, stride_fm, stride_fc, stride_ak, BLOCK_A, COMPENSATED)


@triton.jit
def _first_slot(rows, a_g, K, stride_ak, BLOCK_M: tl.constexpr, BLOCK_Y: tl.constexpr):
    """The first slot naming each row, ``[BLOCK_M]`` int32 (K where the row is no anchor)."""
    slot_of = tl.full([BLOCK_M], K, dtype=tl.int32)
    for y0 in range(0, K, BLOCK_Y):
        ys = y0 + tl.arange(0, BLOCK_Y)
        y_rows = tl.load(a_g + ys * stride_ak, mask=ys < K, other=-1)
        hit = tl.where(rows[:, None] == y_rows[None, :], ys[None, :], K)
        slot_of = tl.minimum(slot_of, tl.min(hit, axis=1))
    return slot_of


@triton.jit
def _streamed_products(h_rows, row_ok, a_g, anchor_norm_g, f_g, offs_o, o_ok, K, stride_fm,
                       stride_fc, stride_ak, BLOCK_M: tl.constexpr, BLOCK_O: tl.constexpr,
                       BLOCK_K: tl.constexpr, PRECISION: tl.constexpr):
    """``sum_a h[i, a] / n_a f_{r_a}`` for the rows and ``BLOCK_O`` channels, h streamed in
    blocks of ``BLOCK_K`` slots (h not resident): ``[BLOCK_M, BLOCK_O]`` fp32."""
    offs_k = tl.arange(0, BLOCK_K)
    acc = tl.zeros([BLOCK_M, BLOCK_O], dtype=tl.float32)
    for k0 in range(0, K, BLOCK_K):
        slots = k0 + offs_k
        k_ok = slots < K
        h_t = tl.load(h_rows + slots[None, :], mask=row_ok[:, None] & k_ok[None, :], other=0.0)
        a_rows = tl.load(a_g + slots * stride_ak, mask=k_ok, other=0)
        rn_a = 1.0 / clamp_norm(tl.load(anchor_norm_g + slots, mask=k_ok, other=1.0))
        f_a = tl.load(f_g + a_rows[:, None] * stride_fm + offs_o[None, :] * stride_fc,
                      mask=k_ok[:, None] & o_ok[None, :], other=0.0)
        h_t = (h_t.to(tl.float32) * rn_a[None, :]).to(f_a.dtype)
        acc = tl.dot(h_t, f_a, acc, input_precision=PRECISION)
    return acc


@triton.jit
def row_share_kernel(
    # pointers
    f_ptr, anchor_ptr,                   # model features (G, M, C1), anchors (G, K)
    ws_ptr,                              # the forward's fp32 workspace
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
    norm_ptr, _, radial_row_ptr, anchor_norm_ptr, _ = state_layout(
        ws_ptr, tl.num_programs(0), M, K, NMB)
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
        rn_a = 1.0 / clamp_norm(tl.load(anchor_norm_ptr + g * K + offs_k, mask=k_ok, other=1.0))
        # h[i, a] / n_a, once: the channel loop's products take the anchors' raw features.
        h = (h.to(tl.float32) * rn_a[None, :]).to(h.dtype)
    slot_of = _first_slot(rows, a_g, K, stride_ak, BLOCK_M, BLOCK_Y)
    is_anchor = slot_of < K
    n_x = tl.load(norm_ptr + g * M + rows, mask=row_ok, other=1.0)
    rn_x = 1.0 / clamp_norm(n_x)
    radial = tl.load(radial_row_ptr + g * M + rows, mask=row_ok, other=0.0)
    radial = tl.where(n_x >= EPS, radial, 0.0)  # below eps F.normalize is just f / eps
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
            acc = _streamed_products(h_rows, row_ok, a_g, anchor_norm_ptr + g * K, f_g, offs_o,
                                     o_ok, K, stride_fm, stride_fc, stride_ak, BLOCK_M,
                                     BLOCK_O, BLOCK_K, PRECISION)
        mask = row_ok[:, None] & o_ok[None, :]
        f_x = tl.load(f_g + rows[:, None] * stride_fm + offs_o[None, :] * stride_fc, mask=mask,
                      other=0.0).to(tl.float32)
        out = (acc - (radial * rn_x)[:, None] * f_x) * (inv_count * rn_x)[:, None]
        out += tl.load(share_rows + offs_o[None, :], mask=is_anchor[:, None] & mask,
                       other=0.0).to(tl.float32)
        tl.store(grad_rows + offs_o[None, :], out.to(grad_ptr.dtype.element_ty), mask=mask)

