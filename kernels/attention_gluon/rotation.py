"""Geo-RoPE of a token tile in shared memory, for the Gluon attention kernels (sm_90).

The forward's consumer warpgroup rotates its ``[rows, D]`` Q tile in place once the tile's TMA
copy has landed; the backward's epilogues turn their dQ and dK tiles back (``INVERSE``: by
``-theta``, the transposed rotation, which maps the gradient with respect to the rotated
tokens to the gradient with respect to the tokens) before the TMA store. Shared memory to
registers (float32), each pair turned by its token's angle, back to shared memory in the token
dtype, then ``fence_async_shared`` and a barrier of the partition's warps, so the async proxy
(wgmma, TMA store, reading the whole tile) sees every thread's rotated rows.

Angles as ``paiworld.reference.geo_rope`` and ``kernels/geo_rope/rotation.py``: a head of
width D has ``N = D/4`` pairs per half; ray pair ``j`` of token ``s`` turns by
``rays[b, s, j % 3] * ray_freqs[j]``, pose pair ``j`` by ``pose[b, s // L, j % 12] *
pose_freqs[j]``, built in float32 from the geometry (float32 or float64); a pair ``(x1, x2)``
becomes ``(x1 cos - x2 sin, x1 sin + x2 cos)`` (``sin`` negated for ``-theta``). Channel ``c`` of the tile, by layout:

    interleaved:  c = half * 2N + 2 j + e    (pair j of the half is channels 2j, 2j+1)
    rotate-half:  c = half * 2N + e N + j    (quarters x1 ray | x2 ray | x1 pose | x2 pose)

with ``half`` 0 for ray pairs, 1 for pose pairs, and ``e`` 0 for x1, 1 for x2. The tile is
reshaped to 4-D along those digits and permuted to ``[rows, N, e, half]``; two splits give the
four ``[rows, N]`` operands (x1 and x2 of each half), so each half's angles are built without a
select. A split takes its size-2 axis from a thread's own registers: the load layout gives each
thread 8 contiguous channels and repeats every 16 columns, so channels ``c``, ``c ^ 1``,
``c + N`` and ``c + 2N`` (N = 16 or 32 for D 64 or 128) sit in one thread and no value crosses
threads. Rows past S (zero-filled by the TMA copy) get angle 0 and stay zero.
"""
from triton.experimental import gluon
from triton.experimental.gluon import language as gl
from triton.experimental.gluon.language.nvidia.hopper import fence_async_shared

__all__ = ["rotate_tile"]


@gluon.constexpr_function
def _load_layout(num_warps):
    """Registers of a ``[64, D]`` tile: 8 contiguous channels per thread (16-byte shared loads),
    16 rows x 2 column groups per warp, so the layout repeats every 16 columns."""
    return gl.BlockedLayout(size_per_thread=[1, 8], threads_per_warp=[16, 2],
                            warps_per_cta=[num_warps, 1], order=[1, 0])


@gluon.jit
def _cyclic_angles(coord_ptr, freqs_ptr, rows, rows_ok, j, stride_c, stride_f,
                   PERIOD: gl.constexpr):
    """``coord[row, j % PERIOD] * freqs[j]`` in float32, ``[T, J]`` (0 for rows not ok).

    Args:
        rows: ``[T]`` int64 element offsets of each token's coordinate row; rows_ok: ``[T]``.
        j: ``[J]`` int32 pair indices in ``[0, N)``. PERIOD: components the half cycles
            through (3 ray components, 12 pose features), constexpr so ``j % PERIOD`` folds.
    """
    offs = gl.expand_dims(rows, 1) + gl.expand_dims((j % PERIOD) * stride_c, 0)
    c = gl.load(coord_ptr + offs, mask=gl.expand_dims(rows_ok, 1), other=0.0)
    f = gl.load(freqs_ptr + j * stride_f)
    return c.to(gl.float32) * gl.expand_dims(f.to(gl.float32), 0)


@gluon.jit
def _rotate_halves(x, geo, b, row0, S, INVERSE: gl.constexpr):
    """Rotate ``x`` ``[T, N, 2, 2]`` float32 (token, pair, e, half; see the module docstring)
    by the angles of tokens ``row0 .. row0 + T`` of batch ``b`` (their negatives with
    ``INVERSE``); same shape and layout."""
    (rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, L, stride_rb, stride_rs, stride_rc,
     stride_pb, stride_pv, stride_pc, stride_rf, stride_pf) = geo
    ray, pose = gl.split(x)
    x1r, x2r = gl.split(ray)
    x1p, x2p = gl.split(pose)
    layout: gl.constexpr = x1r.type.layout
    T: gl.constexpr = x1r.shape[0]
    N: gl.constexpr = x1r.shape[1]
    s = row0 + gl.arange(0, T, layout=gl.SliceLayout(1, layout))
    s_ok = s < S
    b64 = b.to(gl.int64)
    ray_rows = b64 * stride_rb + s.to(gl.int64) * stride_rs
    pose_rows = b64 * stride_pb + (s // L).to(gl.int64) * stride_pv
    j = gl.arange(0, N, layout=gl.SliceLayout(0, layout))
    theta = _cyclic_angles(rays_ptr, ray_freqs_ptr, ray_rows, s_ok, j, stride_rc, stride_rf, 3)
    cos = gl.cos(theta)
    sin = gl.sin(theta)
    if INVERSE:
        sin = -sin
    ray = gl.join(x1r * cos - x2r * sin, x1r * sin + x2r * cos)
    theta = _cyclic_angles(pose_ptr, pose_freqs_ptr, pose_rows, s_ok, j, stride_pc, stride_pf,
                           12)
    cos = gl.cos(theta)
    sin = gl.sin(theta)
    if INVERSE:
        sin = -sin
    pose = gl.join(x1p * cos - x2p * sin, x1p * sin + x2p * cos)
    return gl.join(ray, pose)


@gluon.jit
def rotate_tile(q, geo, b, row0, S, INTERLEAVED: gl.constexpr, INVERSE: gl.constexpr):
    """Geo-RoPE of the token tile ``q`` (a ``[T, D]`` shared-memory view, 16-bit, D 64 or 128,
    ``T = 16 num_warps``) in place: rows ``row0 .. row0 + T`` of batch ``b`` (those at or past
    S are left as they are: angle 0), by ``-theta`` with ``INVERSE``; then a fence and a barrier
    of the partition's warps, after which wgmmas or TMA stores may read it.

    ``geo``: ``(rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, L, stride_rb, stride_rs,
    stride_rc, stride_pb, stride_pv, stride_pc, stride_rf, stride_pf)``: rays ``(B, S, 3)``,
    pose ``(B, V, 12)``, ray_freqs and pose_freqs ``(D/4,)`` (float32/float64), L = S / V
    tokens per view, strides in elements. ``INTERLEAVED``: the pair layout.
    """
    T: gl.constexpr = q.shape[0]
    D: gl.constexpr = q.shape[1]
    N: gl.constexpr = D // 4
    gl.static_assert(N % 16 == 0, "c and c + N in one thread: N a multiple of 16")
    x = q.load(_load_layout(gl.num_warps())).to(gl.float32)
    if INTERLEAVED:  # (token, half, pair, e) -> (token, pair, e, half)
        x = gl.permute(x.reshape([T, 2, N, 2]), (0, 2, 3, 1))
        y = gl.permute(_rotate_halves(x, geo, b, row0, S, INVERSE), (0, 3, 1, 2))
    else:  # (token, half, e, pair) -> (token, pair, e, half)
        x = gl.permute(x.reshape([T, 2, 2, N]), (0, 3, 2, 1))
        y = gl.permute(_rotate_halves(x, geo, b, row0, S, INVERSE), (0, 3, 2, 1))
    q.store(y.reshape([T, D]).to(q.dtype))
    fence_async_shared()
    gl.thread_barrier()
