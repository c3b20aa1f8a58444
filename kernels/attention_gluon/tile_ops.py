"""Tile helpers the Gluon attention kernels share: the wgmma accumulator layout, the 2-D view
of a TMA box in shared memory, the ``A B^T`` product of a tile with a box, a float32 tile as a
register operand, the bound of a key block past S, a TMA reduce-add of a box into global
memory, and the log constants of their base-2 softmax."""
import math

from triton.experimental import gluon
from triton._C.libtriton import ir
from triton.experimental.gluon import language as gl
from triton.experimental.gluon.language._core import builtin
from triton.experimental.gluon.language.nvidia.hopper import warpgroup_mma

from .._launch import LOG2E as _LOG2E

__all__ = ["mma_layout", "box_tile", "issue_nt", "operand", "keys_below", "tma_reduce_add",
           "LN2", "LOG2E"]

LN2 = gl.constexpr(math.log(2.0))  # lse = ln2 (m + log2 l) from the base-2 running max m
LOG2E = gl.constexpr(_LOG2E)  # scores to base 2: 2^(x log2 e) = e^x


@gluon.constexpr_function
def mma_layout(num_warps, n):
    """The wgmma accumulator layout of a tile ``n`` columns wide: warps stacked along the rows,
    16 rows each (4 warps, a warpgroup, per 64 rows), one instruction spanning all columns."""
    return gl.NVMMADistributedLayout(version=[3, 0], warps_per_cta=[num_warps, 1],
                                     instr_shape=[16, n, 16])


@gluon.jit
def box_tile(box):
    """The ``[rows, D]`` view of a ``[1, rows, 1, D]`` TMA box in shared memory."""
    return box.reshape([box.shape[1], box.shape[3]])


@gluon.jit
def issue_nt(a, b_box, layout: gl.constexpr):
    """Issue ``a box_tile(b_box)^T`` (``a``: a ``[rows, D]`` shared-memory tile; async, a fresh
    float32 accumulator in ``layout``), e.g. the scores ``S = Q K^T``; returns its token."""
    ROWS: gl.constexpr = a.shape[0]
    COLS: gl.constexpr = b_box.shape[1]
    acc = gl.zeros([ROWS, COLS], gl.float32, layout)
    return warpgroup_mma(a, box_tile(b_box).permute((1, 0)), acc, use_acc=False, is_async=True)


@gluon.jit
def operand(x, acc_layout: gl.constexpr, dtype: gl.constexpr):
    """Float32 tile ``x`` in ``dtype`` as the register A operand of a wgmma into ``acc_layout``."""
    layout: gl.constexpr = gl.DotOperandLayout(operand_index=0, parent=acc_layout, k_width=2)
    return gl.convert_layout(x.to(dtype), layout)


@gluon.jit
def keys_below(s, start_n, S, layout: gl.constexpr):
    """The score tile ``s`` (``[rows, BLOCK_N]`` in ``layout``, keys ``start_n ..`` on the
    columns) with -inf at the keys at or past S."""
    cols = start_n + gl.arange(0, s.shape[1], layout=gl.SliceLayout(0, layout))
    return gl.where(gl.expand_dims(cols < S, 0), s, float("-inf"))


@builtin
def tma_reduce_add(tensor_desc, coord, src, _semantic=None):
    """``global[box at coord] += src`` by one TMA bulk reduction (``cp.reduce.async.bulk.tensor``
    ``.add``) from the shared-memory box ``src`` (the descriptor's box shape and layout): async
    like ``tma.async_copy_shared_to_global``, finished by ``tma.store_wait``; each element's
    add is atomic in L2, their order is not fixed. Triton 3.6's Gluon Hopper ``tma`` module
    exports no reduction; its builder has the operation, so this calls it directly."""
    coord = _semantic._convert_to_ir_values(coord, require_i64=False)
    _semantic.builder.create_async_tma_reduce(ir.DESCRIPTOR_REDUCE_KIND.ADD, tensor_desc.handle,
                                              coord, src.handle)
