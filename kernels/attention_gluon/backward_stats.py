"""The row statistics of the Gluon attention backward (sm_90): one elementwise pass before the
gradient kernels of ``.backward``, ``lse2 = lse log2(e)`` and ``delta = rowsum(dout * out) -
dlse`` per query row (``delta`` is the ``sum_j p_ij dp_ij`` of the softmax's derivative, since
``out = p v``), padded so the gradient kernels load them unmasked.
"""
from triton.experimental import gluon
from triton.experimental.gluon import language as gl

from .tile_ops import LOG2E

__all__ = ["attention_bwd_stats_kernel"]


@gluon.jit
def attention_bwd_stats_kernel(
    # pointers
    out_ptr, dout_ptr,    # (B, S, H, D) 16-bit, unit last stride
    lse_ptr, dlse_ptr,    # (B, H, S) float32, contiguous (dlse: HAS_DLSE only)
    lse2_ptr, delta_ptr,  # (B, H, S_PAD) float32 outputs
    # sizes
    S, S_PAD,             # tokens per sequence; the outputs' row length (ROWS | S_PAD)
    # strides (b, s, h) of out and dout
    stride_ob, stride_os, stride_oh,
    stride_gb, stride_gs, stride_gh,
    # meta-parameters
    HEAD_DIM: gl.constexpr,   # D: the channels reduced
    ROWS: gl.constexpr,       # queries per program
    HAS_DLSE: gl.constexpr,   # lse is used downstream: subtract its gradient
    num_warps: gl.constexpr,  # fixes the load layout's warp split
):
    # lse2 = lse log2(e), delta = rowsum(dout * out) - dlse, padded to S_PAD rows with
    # lse2 = +inf (p = 0 there) and delta = 0, so the gradient kernels load them unmasked.
    layout: gl.constexpr = gl.BlockedLayout([1, 8], [4, 8], [num_warps, 1], [1, 0])
    h = gl.program_id(1).to(gl.int64)
    b = gl.program_id(2).to(gl.int64)
    rows = gl.program_id(0) * ROWS + gl.arange(0, ROWS, layout=gl.SliceLayout(1, layout))
    d = gl.expand_dims(gl.arange(0, HEAD_DIM, layout=gl.SliceLayout(0, layout)), 0)
    ok = rows < S
    at, mask = gl.expand_dims(rows.to(gl.int64), 1), gl.expand_dims(ok, 1)
    o = gl.load(out_ptr + b * stride_ob + h * stride_oh + at * stride_os + d, mask, 0.0)
    g = gl.load(dout_ptr + b * stride_gb + h * stride_gh + at * stride_gs + d, mask, 0.0)
    delta = gl.sum(o.to(gl.float32) * g.to(gl.float32), axis=1)
    row = b * gl.num_programs(1) + h
    if HAS_DLSE:
        delta -= gl.load(dlse_ptr + row * S + rows, mask=ok, other=0.0)
    lse2 = gl.load(lse_ptr + row * S + rows, mask=ok, other=float("inf")) * LOG2E
    gl.store(lse2_ptr + row * S_PAD + rows, lse2)
    gl.store(delta_ptr + row * S_PAD + rows, delta)
