"""Fused Geo-RoPE in Triton: split ray/pose rotary embedding of q and k, forward and backward.

Math (``SPEC.md``, "Geo-RoPE"): a head of width ``D`` has ``D/2`` pairs, ``N = D/4`` per half.
Pair ``p`` has angle

    theta[b, s, p] = rays[b, s, p % 3]       * ray_freqs[p]       for p <  N  (ray half)
                   = pose[b, s // L, j % 12] * pose_freqs[j]      for p >= N, j = p - N  (pose)

and a pair ``(x1, x2)`` becomes ``(x1 cos - x2 sin, x1 sin + x2 cos)``. The map is a rotation,
so its derivative is the transposed rotation (by ``-theta``) of the incoming gradient: the
backward runs the same kernel with ``INVERSE``. Angles are built in float32 inside the kernel
from the geometry (no cos/sin table, no per-token angle tensor), so a pass over q and k is all
the memory traffic there is.

Pair layouts: ``interleaved=True`` pairs channels ``(2p, 2p+1)``; ``interleaved=False``
(rotate-half) splits the head into quarters ``[x1_ray | x2_ray | x1_pose | x2_pose]`` of width
``N`` each, ray pair ``j`` being channels ``(j, j + N)`` and pose pair ``j`` channels
``(2N + j, 3N + j)``.

Layout of this file: ``@triton.jit`` helpers (angles, rotation; importable by other kernels),
the kernel, the launcher ``geo_rope_forward``, then the ``torch.library`` custom ops with their
autograd and the public ``geo_rope`` / ``geo_rope_qk``.

Fusing Geo-RoPE into another kernel (e.g. attention, one head per program): for a block of
flat token ids ``offs_n = b * S + s`` (int64), ``geo_rope_cos_sin(..., PAIRS=D_POW2 // 2)``
gives ``[T, D_POW2 // 2]`` cos/sin and ``rotate_interleaved`` rotates a ``[T, D_POW2]`` tile;
for rotate-half, load the four quarters and call ``rotate_pairs`` with the
``geo_rope_ray_angles`` / ``geo_rope_pose_angles`` of ``j = tl.arange(0, D_POW2 // 4)``.
"""
from __future__ import annotations

import torch
import triton
import triton.language as tl

from ._launch import device_guard

__all__ = [
    "geo_rope",
    "geo_rope_qk",
    "geo_rope_forward",
    "geo_rope_token_rows",
    "geo_rope_ray_angles",
    "geo_rope_pose_angles",
    "geo_rope_pair_angles",
    "geo_rope_cos_sin",
    "rotate_pairs",
    "rotate_interleaved",
]

_TRITON_TOKEN_DTYPES = (torch.float16, torch.bfloat16, torch.float32)


# ----------------------------------------------------------------------------------------------
# Triton helpers: angles from the geometry, pair rotation
# ----------------------------------------------------------------------------------------------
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


# ----------------------------------------------------------------------------------------------
# Kernel
# ----------------------------------------------------------------------------------------------
@triton.jit
def _store_rotate_half(out_ptrs, x0, x1, x2, x3, cos_r, sin_r, cos_p, sin_p, mask,
                       N: tl.constexpr):
    """Rotate the four rotate-half quarters in float32 and store them at ``out_ptrs + iN``."""
    y0, y1 = rotate_pairs(x0.to(tl.float32), x1.to(tl.float32), cos_r, sin_r)
    y2, y3 = rotate_pairs(x2.to(tl.float32), x3.to(tl.float32), cos_p, sin_p)
    dtype = out_ptrs.dtype.element_ty
    tl.store(out_ptrs, y0.to(dtype), mask=mask)
    tl.store(out_ptrs + N, y1.to(dtype), mask=mask)
    tl.store(out_ptrs + 2 * N, y2.to(dtype), mask=mask)
    tl.store(out_ptrs + 3 * N, y3.to(dtype), mask=mask)


@triton.jit
def _geo_rope_kernel(
    # pointers
    q_ptr, k_ptr, q_out_ptr, k_out_ptr, rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr,
    # sizes
    n_tokens, S, L, H,
    # strides (elements)
    stride_qb, stride_qs, stride_qh, stride_qd,
    stride_kb, stride_ks, stride_kh, stride_kd,
    stride_rb, stride_rs, stride_rc,
    stride_pb, stride_pv, stride_pc,
    stride_rf, stride_pf,
    # meta-parameters
    HEAD_DIM: tl.constexpr,     # D: fixes the quarter offsets and lets full-width masks fold
    D_POW2: tl.constexpr,       # next power of two >= D: tile width (masked when D is not one)
    BLOCK_T: tl.constexpr,      # tokens per program; their cos/sin are reused for all heads
    BLOCK_H: tl.constexpr,      # heads per loop step: tile [BLOCK_T, BLOCK_H, D_POW2]
    INTERLEAVED: tl.constexpr,  # pair layout: (2p, 2p+1) if True, else rotate-half quarters
    HAS_K: tl.constexpr,        # rotate k as well as q (geo_rope_qk); False for one tensor
    INVERSE: tl.constexpr,      # rotate by -theta: the backward (transposed rotation)
):
    # One program = BLOCK_T consecutive flat tokens n = b * S + s, all H heads of q (and k).
    # Forward: y = R(theta) x, pairwise (y1, y2) = (x1 c - x2 s, x1 s + x2 c).
    # Backward: dx = R(theta)^T dy = R(-theta) dy, i.e. the same code with s -> -s.
    # Heads are walked by a while loop, not `range(0, H, BLOCK_H)`: the Triton 3.6 interpreter
    # (the CPU tests) calls int() on a 1-element array for a runtime range bound, an error
    # with NumPy 2.4; compiled, both are the same scf loop.
    N: tl.constexpr = HEAD_DIM // 4
    pid = tl.program_id(0).to(tl.int64)
    offs_n = pid * BLOCK_T + tl.arange(0, BLOCK_T).to(tl.int64)
    tok_mask = offs_n < n_tokens
    b = offs_n // S
    s = offs_n - b * S
    q_rows = (b * stride_qb + s * stride_qs)[:, None, None]
    k_rows = (b * stride_kb + s * stride_ks)[:, None, None]
    out_rows = (offs_n * H * HEAD_DIM)[:, None, None]
    tmask = tok_mask[:, None, None]

    if INTERLEAVED:
        # Tile [BLOCK_T, BLOCK_H, D_POW2] loaded whole (contiguous, vectorised), split into
        # even/odd channels in registers; cos/sin per pair: [BLOCK_T, 1, D_POW2 // 2].
        d = tl.arange(0, D_POW2)
        dmask = (d < HEAD_DIM)[None, None, :]
        d64 = d.to(tl.int64)[None, None, :]
        cos, sin = geo_rope_cos_sin(rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, offs_n,
                                    tok_mask, S, L, N, stride_rb, stride_rs, stride_rc,
                                    stride_pb, stride_pv, stride_pc, stride_rf, stride_pf,
                                    D_POW2 // 2, INVERSE)
        cos = cos[:, None, :]
        sin = sin[:, None, :]
        h0 = 0
        while h0 < H:
            offs_h = (h0 + tl.arange(0, BLOCK_H)).to(tl.int64)[None, :, None]
            mask = tmask & (offs_h < H) & dmask
            xq = tl.load(q_ptr + q_rows + offs_h * stride_qh + d64 * stride_qd, mask=mask)
            if HAS_K:
                xk = tl.load(k_ptr + k_rows + offs_h * stride_kh + d64 * stride_kd, mask=mask)
            out_offs = out_rows + offs_h * HEAD_DIM + d64
            yq = rotate_interleaved(xq.to(tl.float32), cos, sin)
            tl.store(q_out_ptr + out_offs, yq.to(q_out_ptr.dtype.element_ty), mask=mask)
            if HAS_K:
                yk = rotate_interleaved(xk.to(tl.float32), cos, sin)
                tl.store(k_out_ptr + out_offs, yk.to(k_out_ptr.dtype.element_ty), mask=mask)
            h0 += BLOCK_H
    else:
        # Rotate-half: four contiguous quarter tiles [BLOCK_T, BLOCK_H, D_POW2 // 4] at channel
        # offsets 0, N, 2N, 3N; the ray pairs are (q0, q1), the pose pairs (q2, q3).
        j = tl.arange(0, D_POW2 // 4)
        jmask = (j < N)[None, None, :]
        j64 = j.to(tl.int64)[None, None, :]
        ray_rows, pose_rows = geo_rope_token_rows(offs_n, S, L, stride_rb, stride_rs,
                                                  stride_pb, stride_pv)
        theta_r = geo_rope_ray_angles(rays_ptr, ray_freqs_ptr, ray_rows, j, tok_mask, N,
                                      stride_rc, stride_rf)
        theta_p = geo_rope_pose_angles(pose_ptr, pose_freqs_ptr, pose_rows, j, tok_mask, N,
                                       stride_pc, stride_pf)
        cos_r = tl.cos(theta_r)[:, None, :]
        sin_r = tl.sin(theta_r)[:, None, :]
        cos_p = tl.cos(theta_p)[:, None, :]
        sin_p = tl.sin(theta_p)[:, None, :]
        if INVERSE:
            sin_r = -sin_r
            sin_p = -sin_p
        h0 = 0
        while h0 < H:
            offs_h = (h0 + tl.arange(0, BLOCK_H)).to(tl.int64)[None, :, None]
            mask = tmask & (offs_h < H) & jmask
            q_base = q_ptr + q_rows + offs_h * stride_qh
            q0 = tl.load(q_base + j64 * stride_qd, mask=mask)
            q1 = tl.load(q_base + (j64 + N) * stride_qd, mask=mask)
            q2 = tl.load(q_base + (j64 + 2 * N) * stride_qd, mask=mask)
            q3 = tl.load(q_base + (j64 + 3 * N) * stride_qd, mask=mask)
            if HAS_K:
                k_base = k_ptr + k_rows + offs_h * stride_kh
                k0 = tl.load(k_base + j64 * stride_kd, mask=mask)
                k1 = tl.load(k_base + (j64 + N) * stride_kd, mask=mask)
                k2 = tl.load(k_base + (j64 + 2 * N) * stride_kd, mask=mask)
                k3 = tl.load(k_base + (j64 + 3 * N) * stride_kd, mask=mask)
            out_offs = out_rows + offs_h * HEAD_DIM + j64
            _store_rotate_half(q_out_ptr + out_offs, q0, q1, q2, q3, cos_r, sin_r, cos_p,
                               sin_p, mask, N)
            if HAS_K:
                _store_rotate_half(k_out_ptr + out_offs, k0, k1, k2, k3, cos_r, sin_r, cos_p,
                                   sin_p, mask, N)
            h0 += BLOCK_H


# ----------------------------------------------------------------------------------------------
# Launcher
# ----------------------------------------------------------------------------------------------
def _check_triton_dtype(name: str, x: torch.Tensor) -> None:
    if x.dtype not in _TRITON_TOKEN_DTYPES:
        raise TypeError(f"{name}: the triton backend of Geo-RoPE takes float16, bfloat16 or "
                        f"float32 tokens, got {x.dtype}; use backend='cpp' or 'reference' for "
                        "float64")


def _block_sizes(H: int, D: int, elem_size: int) -> tuple[int, int]:
    """``(BLOCK_T, BLOCK_H)``: a tile of about 8 KiB per tensor per loop step (4096 elements
    of 16-bit, 2048 of float32), at most 1024 elements per token so several tokens share it;
    BLOCK_H is the power of two that pads H least (ties: the larger)."""
    d_pow2 = triton.next_power_of_2(D)
    tile = 8192 // elem_size
    cap = min(triton.next_power_of_2(H), max(1, 1024 // d_pow2))
    options = [1 << i for i in range(cap.bit_length()) if (1 << i) <= cap]
    block_h = min(options, key=lambda bh: (triton.cdiv(H, bh) * bh, -bh))
    block_t = max(1, min(64, tile // (block_h * d_pow2)))
    return block_t, block_h


def geo_rope_forward(
    q: torch.Tensor,
    k: torch.Tensor | None,
    rays: torch.Tensor,
    pose: torch.Tensor,
    ray_freqs: torch.Tensor,
    pose_freqs: torch.Tensor,
    num_views: int,
    interleaved: bool,
    inverse: bool,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Launch the Geo-RoPE kernel once on q (and k): no autograd, no input validation beyond
    the token dtype (callers pass inputs checked like ``paiworld.ops`` does).

    Args:
        q: ``(B, S, H, D)`` float16/bfloat16/float32, any strides, ``D % 4 == 0``, ``D <= 256``.
        k: ``None`` or a tensor of q's shape and dtype (its own strides).
        rays: ``(B, S, 3)`` float32/float64. pose: ``(B, num_views, 12)`` float32/float64.
        ray_freqs, pose_freqs: ``(D/4,)`` float32/float64.
        num_views: ``V`` with ``S % V == 0``.
        interleaved: pair layout (``(2p, 2p+1)`` if True, rotate-half if False).
        inverse: rotate by ``-theta`` (the backward: transposed rotation).

    Returns:
        ``(q_out, k_out)``: new contiguous ``(B, S, H, D)`` tensors in q's dtype (``k_out`` is
        None when ``k`` is None). Math in float32.
    """
    _check_triton_dtype("q", q)
    if k is not None:
        _check_triton_dtype("k", k)
    B, S, H, D = q.shape
    q_out = torch.empty((B, S, H, D), dtype=q.dtype, device=q.device)
    k_out = None if k is None else torch.empty((B, S, H, D), dtype=k.dtype, device=k.device)
    n_tokens = B * S
    if n_tokens == 0 or H == 0:
        return q_out, k_out
    block_t, block_h = _block_sizes(H, D, q.element_size())
    k_in, k_dst = (q, q_out) if k is None else (k, k_out)
    grid = (triton.cdiv(n_tokens, block_t),)
    with device_guard(q):
        _geo_rope_kernel[grid](
            q, k_in, q_out, k_dst, rays, pose, ray_freqs, pose_freqs,
            n_tokens, S, S // num_views, H,
            *q.stride(), *k_in.stride(), *rays.stride(), *pose.stride(),
            ray_freqs.stride(0), pose_freqs.stride(0),
            HEAD_DIM=D, D_POW2=triton.next_power_of_2(D), BLOCK_T=block_t, BLOCK_H=block_h,
            INTERLEAVED=interleaved, HAS_K=k is not None, INVERSE=inverse,
            num_warps=4,
        )
    return q_out, k_out


# ----------------------------------------------------------------------------------------------
# Custom ops (opaque to torch.compile) and autograd
# ----------------------------------------------------------------------------------------------
@torch.library.custom_op("paiworld::geo_rope_triton", mutates_args=())
def _geo_rope_op(x: torch.Tensor, rays: torch.Tensor, pose: torch.Tensor,
                 ray_freqs: torch.Tensor, pose_freqs: torch.Tensor, num_views: int,
                 interleaved: bool, inverse: bool) -> torch.Tensor:
    return geo_rope_forward(x, None, rays, pose, ray_freqs, pose_freqs, num_views,
                            interleaved, inverse)[0]


@_geo_rope_op.register_fake
def _geo_rope_fake(x, rays, pose, ray_freqs, pose_freqs, num_views, interleaved, inverse):
    return torch.empty(x.shape, dtype=x.dtype, device=x.device)


@torch.library.custom_op("paiworld::geo_rope_qk_triton", mutates_args=())
def _geo_rope_qk_op(q: torch.Tensor, k: torch.Tensor, rays: torch.Tensor, pose: torch.Tensor,
                    ray_freqs: torch.Tensor, pose_freqs: torch.Tensor, num_views: int,
                    interleaved: bool, inverse: bool) -> tuple[torch.Tensor, torch.Tensor]:
    return geo_rope_forward(q, k, rays, pose, ray_freqs, pose_freqs, num_views, interleaved,
                            inverse)


@_geo_rope_qk_op.register_fake
def _geo_rope_qk_fake(q, k, rays, pose, ray_freqs, pose_freqs, num_views, interleaved,
                      inverse):
    return (torch.empty(q.shape, dtype=q.dtype, device=q.device),
            torch.empty(k.shape, dtype=k.dtype, device=k.device))


def _setup_context(ctx, inputs, output):
    *_, rays, pose, ray_freqs, pose_freqs, num_views, interleaved, inverse = inputs
    # An output that takes no part in the loss gets grad None (not a zero tensor), so its
    # backward pass is skipped rather than rotating zeros.
    ctx.set_materialize_grads(False)
    ctx.save_for_backward(rays, pose, ray_freqs, pose_freqs)
    ctx.num_views, ctx.interleaved, ctx.inverse = num_views, interleaved, inverse


def _transposed(ctx, grad: torch.Tensor | None) -> torch.Tensor | None:
    """``R(theta)^T grad``: the same op with the opposite rotation (itself differentiable)."""
    if grad is None:
        return None
    rays, pose, ray_freqs, pose_freqs = ctx.saved_tensors
    return _geo_rope_op(grad, rays, pose, ray_freqs, pose_freqs, ctx.num_views,
                        ctx.interleaved, not ctx.inverse)


def _geo_rope_backward(ctx, grad_out):
    return _transposed(ctx, grad_out), None, None, None, None, None, None, None


def _geo_rope_qk_backward(ctx, grad_q, grad_k):
    if grad_q is not None and grad_k is not None:
        rays, pose, ray_freqs, pose_freqs = ctx.saved_tensors
        dq, dk = _geo_rope_qk_op(grad_q, grad_k, rays, pose, ray_freqs, pose_freqs,
                                 ctx.num_views, ctx.interleaved, not ctx.inverse)
    else:
        dq, dk = _transposed(ctx, grad_q), _transposed(ctx, grad_k)
    return dq, dk, None, None, None, None, None, None, None


_geo_rope_op.register_autograd(_geo_rope_backward, setup_context=_setup_context)
_geo_rope_qk_op.register_autograd(_geo_rope_qk_backward, setup_context=_setup_context)


# ----------------------------------------------------------------------------------------------
# Public API (signatures of paiworld.reference)
# ----------------------------------------------------------------------------------------------
def geo_rope(
    x: torch.Tensor,
    rays: torch.Tensor,
    pose: torch.Tensor,
    ray_freqs: torch.Tensor,
    pose_freqs: torch.Tensor,
    *,
    num_views: int,
    interleaved: bool = True,
) -> torch.Tensor:
    """Geo-RoPE of one token tensor with the Triton kernel (one launch).

    Args:
        x: ``(B, S, H, D)`` float16/bfloat16/float32 (float64 raises TypeError), any strides,
            ``S = num_views * L``, ``D % 4 == 0``, ``D <= 256``.
        rays: ``(B, S, 3)`` float32/float64. pose: ``(B, num_views, 12)`` float32/float64.
        ray_freqs, pose_freqs: ``(D/4,)`` float32/float64.
        num_views: ``V``. interleaved: pairs ``(2p, 2p+1)`` if True, else rotate-half.

    Returns:
        ``(B, S, H, D)`` contiguous, in ``x.dtype``; math in float32. Differentiable in ``x``
        only (the backward is the transposed rotation, by the same kernel): rays, pose and the
        frequencies get no gradient.
    """
    _check_triton_dtype("x", x)
    return _geo_rope_op(x, rays, pose, ray_freqs, pose_freqs, num_views, interleaved, False)


def geo_rope_qk(
    q: torch.Tensor,
    k: torch.Tensor,
    rays: torch.Tensor,
    pose: torch.Tensor,
    ray_freqs: torch.Tensor,
    pose_freqs: torch.Tensor,
    *,
    num_views: int,
    interleaved: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Geo-RoPE of q and k with one geometry, in one kernel launch.

    Args:
        q, k: ``(B, S, H, D)`` of one shape and dtype, float16/bfloat16/float32 (float64 raises
            TypeError), each with any strides (e.g. slices of a packed ``(B, S, 3, H, D)`` qkv,
            read without a copy).
        rays, pose, ray_freqs, pose_freqs, num_views, interleaved: as ``geo_rope``.

    Returns:
        ``(q_rot, k_rot)``, contiguous ``(B, S, H, D)`` in the input dtype. Differentiable in q
        and k only (rays, pose and frequencies get no gradient); when only one output is used,
        the backward rotates just that gradient.
    """
    _check_triton_dtype("q", q)
    _check_triton_dtype("k", k)
    return _geo_rope_qk_op(q, k, rays, pose, ray_freqs, pose_freqs, num_views, interleaved,
                           False)
