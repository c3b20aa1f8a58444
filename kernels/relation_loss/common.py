"""``@triton.jit`` helpers of the relation-loss kernels: the norm clamp, SmoothL1 and its
derivative, chunked row products, and the places of the fp32 state in the workspace.
"""
import triton
import triton.language as tl

from paiworld.reference.relation_loss import NORM_EPS

__all__ = [
    "EPS",
    "clamp_norm",
    "smooth_l1",
    "smooth_l1_grad",
    "rows_dot",
    "sum_squares",
    "compensated_add",
    "state_layout",
    "loss_ticket",
    "share_tickets",
]

EPS = tl.constexpr(NORM_EPS)


@triton.jit
def clamp_norm(n):
    # max(n, eps), written so that a NaN norm stays NaN (tl.maximum may drop it).
    return tl.where(n < EPS, EPS, n)


@triton.jit
def smooth_l1(d, beta, half_inv_beta):
    # l(d) = 0.5 d^2 / beta if |d| < beta else |d| - 0.5 beta  (beta = 0: |d|, never the quadratic)
    ad = tl.abs(d)
    return tl.where(ad < beta, half_inv_beta * d * d, ad - 0.5 * beta)


@triton.jit
def smooth_l1_grad(d, beta, inv_beta):
    # l'(d) = sign(d) outside [-beta, beta], d / beta inside (inv_beta = 0 for beta = 0, so
    # l'(0) = 0 as for L1); NaN stays NaN through the last branch.
    return tl.where(d > beta, 1.0, tl.where(d < -beta, -1.0, d * inv_beta))


@triton.jit
def rows_dot(base_ptr, x_rows, x_ok, y_rows, y_ok, C, stride_m, stride_c,
             BLOCK_C: tl.constexpr, NUM_STAGES: tl.constexpr, PRECISION: tl.constexpr):
    """``<row x_rows[x], row y_rows[y]>`` of one group's ``(M, C)`` features, ``[X, Y]`` fp32, in
    chunks of ``BLOCK_C`` channels (registers bounded for any C).  The loads feed the dot and
    nothing else: an anchor tile that also gave the anchors' sums of squares compiled (sm_90,
    Triton 3.6) to a pipeline of two shared-memory buffers against the row tile's three whose
    cosines differed between identical calls, so the norms come from a pass of their own
    (``row_norms_kernel``), and identical calls are bitwise equal."""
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
def compensated_add(total, carry, x):
    """Kahan's step: ``(total + x, carry)`` with the rounding error of the sum kept in
    ``carry`` (start at 0).  The anchor shares are sums over every row of a group, taken one
    block at a time, and their tangential part is a small difference of two such sums: plain
    fp32 running sums lose about ``blocks * eps`` of the larger one, compensated ones about
    ``eps`` (the block products themselves are short sums)."""
    y = x - carry
    t = total + y
    return t, (t - total) - y


@triton.jit
def sum_squares(base_ptr, rows, row_ok, C, stride_m, stride_c, BLOCK_C: tl.constexpr):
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
def state_layout(ws_ptr, G, M, K, NMB):
    """The fp32 state's places in the workspace (one allocation, sized by the launcher): after
    the ``G * NMB`` loss partials and their ticket (``loss_ticket``) come the row norms of
    ``f_model`` and of ``f_teacher`` ``(G, M)`` each (without a gradient the workspace ends
    there), then ``D`` ``(G, M)``, the slot norms ``(G, K)``, the ``E`` partials
    ``(G, NMB, K)`` and the anchor-share tickets (``share_tickets``)."""
    norm_ptr = loss_ticket(ws_ptr, G, NMB) + 1
    teacher_norm_ptr = norm_ptr + G.to(tl.int64) * M
    radial_row_ptr = teacher_norm_ptr + G.to(tl.int64) * M
    anchor_norm_ptr = radial_row_ptr + G.to(tl.int64) * M
    radial_part_ptr = anchor_norm_ptr + G.to(tl.int64) * K
    return norm_ptr, teacher_norm_ptr, radial_row_ptr, anchor_norm_ptr, radial_part_ptr


@triton.jit
def loss_ticket(ws_ptr, G, NMB):
    """The fp32 counter after the loss partials that picks the forward program which adds them
    (the norm pass zeroes it)."""
    return ws_ptr + G.to(tl.int64) * NMB


@triton.jit
def share_tickets(ws_ptr, G, M, K, NMB):
    """The anchor-share tickets, one fp32 counter per (group, slot block, channel block), after
    the ``E`` partials, the last of the rest of the state (``state_layout``); the forward zeroes
    them."""
    radial_part_ptr = state_layout(ws_ptr, G, M, K, NMB)[4]
    return radial_part_ptr + G.to(tl.int64) * NMB * K

