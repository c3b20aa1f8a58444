"""``@triton.jit`` Geo-RoPE helpers: rotation angles from camera geometry, pair rotation.

A head of width ``D`` has ``D/2`` pairs, ``N = D/4`` per half (``docs/conventions.md``,
"Geo-RoPE"). Pair ``p`` turns by

    theta[b, s, p] = rays[b, s, p % 3]       * ray_freqs[p]       for p <  N  (ray half)
                   = pose[b, s // L, j % 12] * pose_freqs[j]      for p >= N, j = p - N  (pose)

and a pair ``(x1, x2)`` becomes ``(x1 cos - x2 sin, x1 sin + x2 cos)``. The angles are built
in float32 from the geometry inside the kernels (no per-token angle tensor in memory). The
Geo-RoPE kernel (``kernel.py``) and the Triton attention kernels use these; the table kernel
(``kernel.py``) writes their cos and sin once for the Gluon attention kernels.

Fusing Geo-RoPE into another kernel (one head per program): for a block of flat token ids
``offs_n = b * S + s`` (int64), ``geo_rope_cos_sin(..., PAIRS=D_POW2 // 2)`` gives
``[T, D_POW2 // 2]`` cos/sin and ``rotate_interleaved`` rotates a ``[T, D_POW2]`` tile; for
rotate-half, load the four quarters and call ``rotate_pairs`` with the
``geo_rope_ray_angles`` / ``geo_rope_pose_angles`` of ``j = tl.arange(0, D_POW2 // 4)``.
"""
import triton
import triton.language as tl

__all__ = [
    "geo_rope_token_rows",
    "geo_rope_ray_angles",
    "geo_rope_pose_angles",
    "geo_rope_pair_angles",
    "geo_rope_cos_sin",
    "rotate_pairs",
    "rotate_interleaved",
    "token_block",
]


@triton.jit
def geo_rope_token_rows(offs_n, S, L, stride_rb, stride_rs, stride_pb, stride_pv):
    """Element offsets of each token's ray row and pose row.

    Args:
        offs_n: ``[T]`` int64 flat token ids ``n = b * S + s``.
        S, L: tokens per sequence and per view (``S = V * L``).
        stride_rb, stride_rs: strides of ``rays (B, S, 3)`` over b and s.
        stride_pb, stride_pv: strides of ``pose (B, V, 12)`` over b and v.

    Returns:
        ``(ray_rows, pose_rows)``, each ``[T]`` int64: ``b * stride_rb + s * stride_rs`` and
        ``b * stride_pb + (s // L) * stride_pv``.
    """
    b = offs_n // S
    s = offs_n - b * S
    ray_rows = b * stride_rb + s * stride_rs
    pose_rows = b * stride_pb + (s // L) * stride_pv
    return ray_rows, pose_rows


@triton.jit
def _cyclic_angles(coord_ptr, freqs_ptr, rows, j, tok_mask, N, stride_c, stride_f,
                   PERIOD: tl.constexpr):
    """``coord[tok, j % PERIOD] * freqs[j]`` in float32, ``[T, J]``; 0 for padding tokens and
    for ``j`` outside ``[0, N)``. ``PERIOD`` is the number of geometry components the half
    cycles through (3 ray components, 12 pose features): constexpr so ``j % PERIOD`` folds."""
    valid_j = (j >= 0) & (j < N)
    j = tl.where(valid_j, j, 0)
    c = tl.load(coord_ptr + rows[:, None] + (j % PERIOD)[None, :] * stride_c,
                mask=tok_mask[:, None] & valid_j[None, :], other=0.0)
    f = tl.load(freqs_ptr + j * stride_f, mask=valid_j, other=0.0)
    return c.to(tl.float32) * f.to(tl.float32)[None, :]


@triton.jit
def geo_rope_ray_angles(rays_ptr, ray_freqs_ptr, ray_rows, j, tok_mask, N, stride_rc,
                        stride_rf):
    """Ray-half angles ``rays[tok, j % 3] * ray_freqs[j]`` in float32, shape ``[T, J]``.

    Args:
        rays_ptr: ``rays (B, S, 3)`` float32/float64. ray_freqs_ptr: ``(N,)`` float32/float64.
        ray_rows: ``[T]`` int64 offsets of each token's ray row (``geo_rope_token_rows``).
        j: ``[J]`` int32 ray-pair indices; entries outside ``[0, N)`` (padding) give 0.
        tok_mask: ``[T]`` bool, False for padding tokens (they give 0).
        N: ``D / 4``, pairs per half. stride_rc, stride_rf: strides of rays over the component
            and of ray_freqs.
    """
    return _cyclic_angles(rays_ptr, ray_freqs_ptr, ray_rows, j, tok_mask, N, stride_rc,
                          stride_rf, 3)


@triton.jit
def geo_rope_pose_angles(pose_ptr, pose_freqs_ptr, pose_rows, j, tok_mask, N, stride_pc,
                         stride_pf):
    """Pose-half angles ``pose[b, s // L, j % 12] * pose_freqs[j]`` in float32, ``[T, J]``.

    Args:
        pose_ptr: ``pose (B, V, 12)`` float32/float64. pose_freqs_ptr: ``(N,)``.
        pose_rows: ``[T]`` int64 offsets of each token's view pose row (``geo_rope_token_rows``).
        j: ``[J]`` int32 pose-pair indices; entries outside ``[0, N)`` give 0.
        tok_mask: ``[T]`` bool, False for padding tokens. N: ``D / 4``.
        stride_pc, stride_pf: strides of pose over the component and of pose_freqs.
    """
    return _cyclic_angles(pose_ptr, pose_freqs_ptr, pose_rows, j, tok_mask, N, stride_pc,
                          stride_pf, 12)


@triton.jit
def geo_rope_pair_angles(rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, ray_rows,
                         pose_rows, p, tok_mask, N, stride_rc, stride_pc, stride_rf, stride_pf):
    """Angle of every pair ``p`` of a head, ``[T, P]`` float32: ray pairs ``p < N``, pose pairs
    ``N <= p < 2N`` (pose pair ``p - N``), 0 for padding ``p >= 2N``. Pair ``p`` is channels
    ``(2p, 2p+1)`` in the interleaved layout: pass ``p = tl.arange(0, D_POW2 // 2)`` and rotate
    the ``[..., D_POW2]`` tile with ``rotate_interleaved``. Arguments as the two half helpers.
    """
    ray = geo_rope_ray_angles(rays_ptr, ray_freqs_ptr, ray_rows, p, tok_mask, N, stride_rc,
                              stride_rf)
    pose = geo_rope_pose_angles(pose_ptr, pose_freqs_ptr, pose_rows, p - N, tok_mask, N,
                                stride_pc, stride_pf)
    return tl.where((p < N)[None, :], ray, pose)


@triton.jit
def geo_rope_cos_sin(rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, offs_n, tok_mask, S, L,
                     N, stride_rb, stride_rs, stride_rc, stride_pb, stride_pv, stride_pc,
                     stride_rf, stride_pf, PAIRS: tl.constexpr, INVERSE: tl.constexpr):
    """``(cos, sin)`` of every pair of a block of tokens, each ``[T, PAIRS]`` float32.

    Loads the tokens' rays and view poses and builds the angles in float32 (pair order of
    ``geo_rope_pair_angles``: ray pairs, then pose pairs, then zero padding), ready for
    ``rotate_interleaved`` on a ``[T, ..., 2 * PAIRS]`` tile.

    Args:
        rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr: the geometry (float32/float64).
        offs_n: ``[T]`` int64 flat token ids ``b * S + s``. tok_mask: ``[T]`` bool.
        S, L: tokens per sequence and per view. N: ``D / 4``.
        stride_*: strides of rays ``(B, S, 3)``, pose ``(B, V, 12)`` and the frequencies.
        PAIRS: tile width in pairs (``D_POW2 // 2``; a power of two, >= ``2 * N``).
        INVERSE: return ``-sin``, i.e. the rotation by ``-theta`` (backward / un-rotation).
    """
    ray_rows, pose_rows = geo_rope_token_rows(offs_n, S, L, stride_rb, stride_rs, stride_pb,
                                              stride_pv)
    theta = geo_rope_pair_angles(rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, ray_rows,
                                 pose_rows, tl.arange(0, PAIRS), tok_mask, N, stride_rc,
                                 stride_pc, stride_rf, stride_pf)
    sin = tl.sin(theta)
    if INVERSE:
        sin = -sin
    return tl.cos(theta), sin


@triton.jit
def rotate_pairs(x1, x2, cos, sin):
    """Rotate pairs: ``(x1 cos - x2 sin, x1 sin + x2 cos)``; pass ``-sin`` for the inverse
    (transposed) rotation. Float32 tensors of broadcast-compatible shapes."""
    return x1 * cos - x2 * sin, x1 * sin + x2 * cos


@triton.jit
def rotate_interleaved(x, cos, sin):
    """Rotate a tile whose last dim holds adjacent pairs ``(2p, 2p+1)``.

    Args:
        x: ``[..., 2P]`` float32 (``2P`` a power of two).
        cos, sin: ``[..., P]`` float32, broadcastable against ``x``'s leading dims.

    Returns:
        ``[..., 2P]`` float32, the rotated tile in the same channel order.
    """
    x1, x2 = tl.split(tl.reshape(x, x.shape[:-1] + [x.shape[-1] // 2, 2]))
    y1, y2 = rotate_pairs(x1, x2, cos, sin)
    return tl.reshape(tl.join(y1, y2), x.shape)



@triton.jit
def token_block(n_tokens, S, H, stride_qb, stride_qs, stride_kb, stride_ks,
                HEAD_DIM: tl.constexpr, BLOCK_T: tl.constexpr):
    """The rotary kernels' block of ``BLOCK_T`` flat tokens ``n = b * S + s`` for this program,
    int64: ``(offs_n, tok_mask, b, s, q_rows, k_rows, out_rows, tmask)`` with the row offsets
    of q and k (by their strides) and of the contiguous ``(B, S, H, D)`` outputs, and the
    token mask, shaped ``[BLOCK_T, 1, 1]`` for ``[token, head, channel]`` tiles."""
    pid = tl.program_id(0).to(tl.int64)
    offs_n = pid * BLOCK_T + tl.arange(0, BLOCK_T).to(tl.int64)
    tok_mask = offs_n < n_tokens
    b = offs_n // S
    s = offs_n - b * S
    q_rows = (b * stride_qb + s * stride_qs)[:, None, None]
    k_rows = (b * stride_kb + s * stride_ks)[:, None, None]
    out_rows = (offs_n * H * HEAD_DIM)[:, None, None]
    return offs_n, tok_mask, b, s, q_rows, k_rows, out_rows, tok_mask[:, None, None]
