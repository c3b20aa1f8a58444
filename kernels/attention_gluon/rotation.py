"""Geo-RoPE of a token tile, for the Gluon attention kernels (sm_90).

The forward's consumer warpgroup rotates its ``[rows, D]`` Q tile in shared memory once the
tile's TMA copy has landed (``rotate_tile``, with the tile's cosines and sines loaded by
``tile_angles`` before the copy is waited for): shared memory to registers (float32), each pair
turned by its token's angle, back to shared memory in the token dtype, then
``fence_async_shared`` and a barrier of the partition's warps, so the wgmmas (async proxy,
reading the whole tile) see every thread's rotated rows. The backward's epilogues turn their
float32 dQ and dK accumulators back in registers (``rotate_values`` with ``INVERSE``: by
``-theta``, the transposed rotation, which maps the gradient with respect to the rotated
tokens to the gradient with respect to the tokens) before the 16-bit store. Their cosines and
sines come from shared memory: TMA copies of the rows' table entries, issued when the program
starts (``load_angles``) and landed long before the epilogue, which would otherwise wait on
every thread's scattered global loads of them (one 4-byte entry per pair, after the main
loop, with nothing left to overlap).

The angles are those of ``paiworld.reference.geo_rope_angles``, but the kernels read their
cosines and sines from a table built once per call (``.geometry.rotation_table``: ``(B, S,
D/2)`` float32 each, a head of width D has ``N = D/4`` ray pairs then N pose pairs per token):
the angles depend on the token and the pair only, and computing them in the kernel would
repeat every sine and cosine once per head, on the critical path of a compute-bound kernel. A
pair ``(x1, x2)`` becomes ``(x1 cos - x2 sin, x1 sin + x2 cos)`` (``sin`` negated for
``-theta``). Channel ``c`` of the tile, by layout:

    interleaved:  c = half * 2N + 2 j + e    (pair j of the half is channels 2j, 2j+1)
    rotate-half:  c = half * 2N + e N + j    (quarters x1 ray | x2 ray | x1 pose | x2 pose)

with ``half`` 0 for ray pairs, 1 for pose pairs, and ``e`` 0 for x1, 1 for x2. The tile is
reshaped to 4-D along those digits and permuted to ``[rows, N, e, half]``; two splits give the
four ``[rows, N]`` operands (x1 and x2 of each half), so each half's table entries are read
without a select. A split takes its size-2 axis from a thread's own registers: the load layout
gives each thread 8 contiguous channels and repeats every 16 columns, and a wgmma accumulator
gives each thread channel pairs ``(2t, 2t + 1)`` repeating every 8 columns, so in either
channels ``c``, ``c ^ 1``, ``c + N`` and ``c + 2N`` (N = 16 or 32 for D 64 or 128) sit in one
thread and no value crosses threads. Rows of a Q tile past S (zero-filled by the TMA copy) get
cos 1 and sin 0 and are left as they are; accumulator rows past S, which the store drops, get
the zeros the angles' TMA copy fills in.
"""
from triton.experimental import gluon
from triton.experimental.gluon import language as gl
from triton.experimental.gluon.language.nvidia.hopper import fence_async_shared, mbarrier, tma

from .tile_ops import box_tile

__all__ = ["tile_angles", "rotate_tile", "q_landed", "angle_boxes", "load_angles",
           "rotate_values"]


@gluon.constexpr_function
def _load_layout(num_warps):
    """Registers of a ``[16 num_warps, D]`` tile: 8 contiguous channels per thread (16-byte
    shared loads), 16 rows x 2 column groups per warp, so the layout repeats every 16
    columns."""
    return gl.BlockedLayout(size_per_thread=[1, 8], threads_per_warp=[16, 2],
                            warps_per_cta=[num_warps, 1], order=[1, 0])


@gluon.jit
def _table(ptr, rows, rows_ok, cols, other: gl.constexpr):
    """``ptr[row, col]`` float32 ``[T, J]`` (``other`` where the row is not ok).

    Args:
        rows: ``[T]`` int64 element offsets of each token's table row; rows_ok: ``[T]``.
        cols: ``[J]`` int32 pair indices of the half.
    """
    offs = gl.expand_dims(rows, 1) + gl.expand_dims(cols, 0)
    return gl.load(ptr + offs, mask=gl.expand_dims(rows_ok, 1), other=other)


@gluon.jit
def _pairs(x, INTERLEAVED: gl.constexpr):
    """``[T, D]`` -> ``[T, N, 2, 2]`` (token, pair, e, half; see the module docstring)."""
    T: gl.constexpr = x.shape[0]
    N: gl.constexpr = x.shape[1] // 4
    if INTERLEAVED:  # (token, half, pair, e)
        return gl.permute(x.reshape([T, 2, N, 2]), (0, 2, 3, 1))
    else:  # (token, half, e, pair)
        return gl.permute(x.reshape([T, 2, 2, N]), (0, 3, 2, 1))


@gluon.jit
def _channels(y, INTERLEAVED: gl.constexpr):
    """The inverse of ``_pairs``: ``[T, N, 2, 2]`` -> ``[T, D]``."""
    T: gl.constexpr = y.shape[0]
    D: gl.constexpr = 4 * y.shape[1]
    if INTERLEAVED:
        return gl.permute(y, (0, 3, 1, 2)).reshape([T, D])
    else:
        return gl.permute(y, (0, 3, 2, 1)).reshape([T, D])


@gluon.jit
def _angles(table, b, row0, S, like):
    """``(cos_ray, sin_ray, cos_pose, sin_pose)`` of tokens ``row0 .. row0 + T`` of batch
    ``b``, each ``[T, N]`` float32 in the layout of ``like`` (an operand split from
    ``_pairs``); tokens at or past S get cos 1, sin 0."""
    layout: gl.constexpr = like.type.layout
    T: gl.constexpr = like.shape[0]
    N: gl.constexpr = like.shape[1]
    s = row0 + gl.arange(0, T, layout=gl.SliceLayout(1, layout))
    s_ok = s < S
    rows = b.to(gl.int64) * table[2] + s.to(gl.int64) * table[3]  # batch, token strides
    j = gl.arange(0, N, layout=gl.SliceLayout(0, layout))
    return (_table(table[0], rows, s_ok, j, 1.0), _table(table[1], rows, s_ok, j, 0.0),
            _table(table[0], rows, s_ok, j + N, 1.0), _table(table[1], rows, s_ok, j + N, 0.0))


@gluon.jit
def _operand(y):
    """The first of the four ``[T, N]`` operands of ``_pairs``'s ``y`` (its layout is
    theirs)."""
    ray, pose = gl.split(y)
    x1, x2 = gl.split(ray)
    return x1


@gluon.jit
def _turn(x1, x2, cos, sin):
    """``(x1 cos - x2 sin, x1 sin + x2 cos)``, joined along a new last axis."""
    return gl.join(x1 * cos - x2 * sin, x1 * sin + x2 * cos)


@gluon.jit
def _rotate_halves(y, angles, INVERSE: gl.constexpr):
    """Turn ``y`` ``[T, N, 2, 2]`` float32 (``_pairs``) by ``angles`` (``_angles``, in the
    layout of ``y``'s operands; by their negatives with ``INVERSE``); same shape and layout."""
    cos_ray, sin_ray, cos_pose, sin_pose = angles
    if INVERSE:
        sin_ray = -sin_ray
        sin_pose = -sin_pose
    ray, pose = gl.split(y)
    x1r, x2r = gl.split(ray)
    x1p, x2p = gl.split(pose)
    return gl.join(_turn(x1r, x2r, cos_ray, sin_ray), _turn(x1p, x2p, cos_pose, sin_pose))


@gluon.jit
def q_landed(q, bars, buf, use, table, b, row0, S, HAS_ROPE: gl.constexpr,
             INTERLEAVED: gl.constexpr):
    """Wait for the Q tile ``q`` (rows ``row0 ..`` of batch ``b``) to land: use ``use`` of Q
    set ``buf``'s barrier in ``bars``; with ``HAS_ROPE`` its angles loaded before the wait
    (``tile_angles``) and the tile rotated after it (``rotate_tile``), ready for the wgmmas."""
    if HAS_ROPE:
        angles = tile_angles(q, table, b, row0, S, INTERLEAVED)
    mbarrier.wait(bars.index(buf), use & 1)
    if HAS_ROPE:
        rotate_tile(q, angles, INTERLEAVED)


@gluon.jit
def angle_boxes(descs, PARTS: gl.constexpr):
    """``(descs, boxes, bars)``: for each of ``PARTS`` row blocks, shared memory for the four
    ``[1, T, 1, N]`` angle boxes of ``descs`` (``load_angles``; ``boxes`` ``[4 PARTS, 1, T, 1,
    N]`` float32, part ``c``'s at ``4 c ..``) and a barrier they land on (``bars`` ``[PARTS,
    1]``)."""
    desc = descs[0]
    boxes = gl.allocate_shared_memory(gl.float32, [4 * PARTS] + desc.block_type.shape,
                                      desc.layout)
    bars = gl.allocate_shared_memory(gl.int64, [PARTS, 1], mbarrier.MBarrierLayout())
    for c in gl.static_range(PARTS):
        mbarrier.init(bars.index(c), count=1)
    return descs, boxes, bars


@gluon.jit
def load_angles(rope, part: gl.constexpr, b, row0):
    """Issue the TMA copies of the cosines and sines of tokens ``row0 .. row0 + T`` of batch
    ``b`` into the boxes of part ``part`` in ``rope`` (``angle_boxes``: cos and sin of the ray
    pairs, then of the pose pairs), all on the part's barrier (one ``expect`` of their bytes).
    ``rope[0]``: ``(cos, sin)`` descriptors over the ``(B, S, 1, D/2)`` view of the tables of
    ``.geometry.rotation_table`` with boxes ``[1, T, 1, N]``; tokens past S are zero-filled
    (their rows are never stored)."""
    descs, boxes, bars = rope
    N: gl.constexpr = boxes.shape[4]
    bar = bars.index(part)
    mbarrier.expect(bar, 4 * descs[0].block_type.nbytes)
    for half in gl.static_range(2):
        for i in gl.static_range(2):
            tma.async_copy_global_to_shared(descs[i], [b, row0, 0, half * N], bar,
                                            boxes.index(4 * part + 2 * half + i))


@gluon.jit
def rotate_values(x, rope, part: gl.constexpr, INTERLEAVED: gl.constexpr,
                  INVERSE: gl.constexpr):
    """Geo-RoPE of the float32 ``[T, D]`` tile ``x`` (registers, any layout that keeps
    channels ``c``, ``c ^ 1``, ``c + N`` and ``c + 2N`` in one thread) by the angles of part
    ``part`` in ``rope`` (``load_angles``'s copies, waited for here), by ``-theta`` with
    ``INVERSE``; returns float32 ``[T, D]``."""
    _, boxes, bars = rope
    y = _pairs(x, INTERLEAVED)
    layout: gl.constexpr = _operand(y).type.layout
    mbarrier.wait(bars.index(part), 0)
    angles = (box_tile(boxes.index(4 * part)).load(layout),
              box_tile(boxes.index(4 * part + 1)).load(layout),
              box_tile(boxes.index(4 * part + 2)).load(layout),
              box_tile(boxes.index(4 * part + 3)).load(layout))
    return _channels(_rotate_halves(y, angles, INVERSE), INTERLEAVED)


@gluon.jit
def tile_angles(q, table, b, row0, S, INTERLEAVED: gl.constexpr):
    """The cosines and sines ``rotate_tile`` turns the ``[T, D]`` shared-memory tile ``q`` by
    (rows ``row0 .. row0 + T`` of batch ``b``), loaded into registers. Called before the tile's
    TMA copy is waited for, so the table's global loads are in flight during the wait instead
    of after it, on the path to the first wgmma.

    ``table``: ``(cos_ptr, sin_ptr, stride_tb, stride_ts)``: the ``(B, S, D/2)`` float32
    tables of ``.geometry.rotation_table`` and their batch and token strides in elements
    (unit pair stride). ``INTERLEAVED``: the pair layout.
    """
    gl.static_assert(q.shape[1] % 64 == 0, "c and c + N in one thread: N a multiple of 16")
    T: gl.constexpr = q.shape[0]
    D: gl.constexpr = q.shape[1]
    probe = gl.zeros([T, D], gl.float32, _load_layout(gl.num_warps()))
    return _angles(table, b, row0, S, _operand(_pairs(probe, INTERLEAVED)))


@gluon.jit
def rotate_tile(q, angles, INTERLEAVED: gl.constexpr):
    """Geo-RoPE of the token tile ``q`` (a ``[T, D]`` shared-memory view, 16-bit, D 64 or 128,
    ``T = 16 num_warps``) in place, by ``angles`` (``tile_angles``; rows at or past S are left
    as they are: angle 0); then a fence and a barrier of the partition's warps, after which
    wgmmas or TMA stores may read it. ``INTERLEAVED``: the pair layout."""
    x = _pairs(q.load(_load_layout(gl.num_warps())).to(gl.float32), INTERLEAVED)
    q.store(_channels(_rotate_halves(x, angles, False), INTERLEAVED).to(q.dtype))
    fence_async_shared()
    gl.thread_barrier()
