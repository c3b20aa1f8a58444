"""Launcher of the Geo-RoPE kernel: no autograd; inputs validated by ``paiworld.ops``.

Repeat launches go straight to the compiled kernel (``LaunchCache``): a rotation is a few
hundred microseconds of GPU time, and Triton's argument binding would add tens of microseconds
of host time to each.
"""
from __future__ import annotations

import torch

from paiworld._dtypes import KERNEL_TOKEN_DTYPES

from .._launch import LaunchCache, cdiv, device_guard, launch_key, next_power_of_2
from .kernel import geo_rope_kernel, geo_rope_table_kernel
from .tiles import GeoRopeTiles, geo_rope_tiles

__all__ = ["geo_rope_forward", "geo_rope_table", "rotary_outputs"]

_LAUNCH = LaunchCache(geo_rope_kernel)
_TABLE_LAUNCH = LaunchCache(geo_rope_table_kernel)
# Table entries per program of the table kernel (a [2048 / P, P] float32 tile of each output,
# P = next_pow2(D/2)): 16 per thread and output at 4 warps, so registers stay low and many
# programs are resident to cover the write latency.
_TABLE_TILE = 2048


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
    tiles: GeoRopeTiles | None = None,
    in_place: bool = False,
    out_dtype: torch.dtype | None = None,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Launch the Geo-RoPE kernel once on q (and k).

    Args:
        q: ``(B, S, H, D)`` float16/bfloat16/float32, any strides, ``D % 4 == 0``, ``D <= 256``.
        k: ``None`` or a tensor of q's shape and dtype (its own strides).
        rays: ``(B, S, 3)`` float32/float64. pose: ``(B, num_views, 12)`` float32/float64.
        ray_freqs, pose_freqs: ``(D/4,)`` float32/float64.
        num_views: ``V`` with ``S % V == 0``.
        interleaved: pair layout (``(2p, 2p+1)`` if True, rotate-half if False).
        inverse: rotate by ``-theta`` (the backward: transposed rotation).
        tiles: the launch shape; default ``geo_rope_tiles(H, D, q.element_size())``.
        in_place: write over q and k (contiguous; each program reads its elements before it
            writes them) instead of new tensors.
        out_dtype: the new tensors' dtype (float16/bfloat16/float32), default q's: a float32
            sum (the Gluon backward's dQ) rotated and cast in one pass.

    Returns:
        ``(q_out, k_out)``: contiguous ``(B, S, H, D)`` tensors in ``out_dtype``, new or q and
        k themselves (``k_out`` is None when ``k`` is None). Math in float32.
    """
    q_out, k_out, k_in, k_dst, tiles = rotary_outputs(q, k, tiles, in_place, out_dtype)
    if tiles is None:
        return q_out, k_out
    B, S, H, D = q.shape
    n_tokens = B * S
    grid = (cdiv(n_tokens, tiles.block_t),)
    pointers = (q, k_in, q_out, k_dst, rays, pose, ray_freqs, pose_freqs)
    sizes = (n_tokens, S, S // num_views, H, *q.stride(), *k_in.stride(), *rays.stride(),
             *pose.stride(), ray_freqs.stride(0), pose_freqs.stride(0))
    meta = dict(HEAD_DIM=D, D_POW2=next_power_of_2(D), BLOCK_T=tiles.block_t,
                BLOCK_H=tiles.block_h, INTERLEAVED=interleaved, HAS_K=k is not None,
                INVERSE=inverse, num_warps=tiles.num_warps)
    key = launch_key(pointers, sizes, D, tiles, interleaved, k is None, inverse)
    with device_guard(q):
        _LAUNCH(key, grid, (*pointers, *sizes), meta)
    return q_out, k_out


def rotary_outputs(q: torch.Tensor, k: torch.Tensor | None, tiles: GeoRopeTiles | None,
                   in_place: bool = False, out_dtype: torch.dtype | None = None):
    """What a rotary launch on q (and k) needs: ``(q_out, k_out, k_in, k_dst, tiles)`` with
    contiguous outputs, new in ``out_dtype`` (default q's) or (``in_place``) q and k themselves
    (``k_out`` None without k), the kernel's k arguments (q's stand in without k, never read or
    written then: ``HAS_K`` is False) and the tiles (default ``geo_rope_tiles``), None when
    there is nothing to launch (no tokens or no heads)."""
    assert q.dtype in KERNEL_TOKEN_DTYPES and (k is None or k.dtype == q.dtype), q.dtype
    assert k is None or k.shape == q.shape, (q.shape, k.shape)
    out_dtype = q.dtype if out_dtype is None else out_dtype
    assert out_dtype in KERNEL_TOKEN_DTYPES, out_dtype
    if in_place:
        assert q.is_contiguous() and (k is None or k.is_contiguous()), "in place: contiguous"
        assert out_dtype == q.dtype, "in place: q's dtype"
        q_out, k_out = q, k
    else:
        q_out = torch.empty(q.shape, dtype=out_dtype, device=q.device)
        k_out = None if k is None else torch.empty(k.shape, dtype=out_dtype, device=k.device)
    k_in, k_dst = (q, q_out) if k is None else (k, k_out)
    B, S, H, D = q.shape
    if B * S == 0 or H == 0:
        tiles = None
    elif tiles is None:
        tiles = geo_rope_tiles(H, D, q.element_size())
    return q_out, k_out, k_in, k_dst, tiles


def geo_rope_table(rays: torch.Tensor, pose: torch.Tensor, ray_freqs: torch.Tensor,
                   pose_freqs: torch.Tensor, num_views: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Launch the table kernel: the cosine and sine of every pair angle of every token.

    Args:
        rays: ``(B, S, 3)`` float32/float64. pose: ``(B, num_views, 12)`` float32/float64.
        ray_freqs, pose_freqs: ``(D/4,)`` float32/float64. num_views: ``V`` with ``S % V == 0``.

    Returns:
        ``(cos, sin)``: ``(B, S, D/2)`` float32 contiguous each, ray pairs then pose pairs
        (the angles of ``paiworld.reference.geo_rope_angles``, formed in float32 as the
        Geo-RoPE kernel forms them).
    """
    B, S = rays.shape[:2]
    N = ray_freqs.shape[0]
    cos, sin = (torch.empty((B, S, 2 * N), dtype=torch.float32, device=rays.device)
                for _ in range(2))
    n_tokens = B * S
    if n_tokens == 0 or N == 0:
        return cos, sin
    pointers = (rays, pose, ray_freqs, pose_freqs, cos, sin)
    sizes = (n_tokens, S, S // num_views, N, *rays.stride(), *pose.stride(),
             ray_freqs.stride(0), pose_freqs.stride(0))
    pairs = next_power_of_2(2 * N)
    block_t = max(1, _TABLE_TILE // pairs)
    meta = dict(PAIRS=pairs, BLOCK_T=block_t, num_warps=4)
    with device_guard(rays):
        _TABLE_LAUNCH(launch_key(pointers, sizes, N), (cdiv(n_tokens, block_t),),
                      (*pointers, *sizes), meta)
    return cos, sin
