"""Layout helpers the Gluon attention kernels share: the wgmma accumulator layout and the 2-D
view of a TMA box in shared memory."""
from triton.experimental import gluon
from triton.experimental.gluon import language as gl

__all__ = ["mma_layout", "box_tile"]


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
