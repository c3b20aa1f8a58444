"""Launcher of the angle-RoPE kernel: no autograd; inputs validated by ``paiworld.ops``.

The memory pattern is Geo-RoPE's (one read and one write of every token, a token's cos/sin
shared by its heads), so the tiles are Geo-RoPE's tile policy (``geo_rope_tiles``).
"""
from __future__ import annotations

import torch

from .._launch import LaunchCache, cdiv, device_guard, launch_key, next_power_of_2
from ..geo_rope.launch import rotary_outputs
from ..geo_rope.tiles import GeoRopeTiles
from .kernel import rope_kernel

__all__ = ["rope_forward"]

# Repeat launches skip Triton's argument binding (host time; see ``LaunchCache``).
_LAUNCH = LaunchCache(rope_kernel)


def rope_forward(
    q: torch.Tensor,
    k: torch.Tensor | None,
    angles: torch.Tensor,
    rotary_dim: int,
    interleaved: bool,
    inverse: bool,
    tiles: GeoRopeTiles | None = None,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Launch the angle-RoPE kernel once on q (and k).

    Args:
        q: ``(B, S, H, D)`` float16/bfloat16/float32, any strides.
        k: ``None`` or a tensor of q's shape and dtype (its own strides).
        angles: ``(B, S, R/2)`` float32/float64, any strides (a stride-0 batch broadcasts).
        rotary_dim: ``R``, even, ``2 <= R <= D``.
        interleaved: pair layout (``(2p, 2p+1)`` if True, ``(p, p + R/2)`` if False).
        inverse: rotate by ``-angle`` (the backward: transposed rotation).
        tiles: the launch shape; default ``geo_rope_tiles(H, D, q.element_size())``.

    Returns:
        ``(q_out, k_out)``: new contiguous ``(B, S, H, D)`` tensors in q's dtype (``k_out`` is
        None when ``k`` is None). Math in float32.
    """
    q_out, k_out, k_in, k_dst, tiles = rotary_outputs(q, k, tiles)
    if tiles is None:
        return q_out, k_out
    B, S, H, D = q.shape
    n_tokens = B * S
    tail = D - rotary_dim
    grid = (cdiv(n_tokens, tiles.block_t),)
    pointers = (q, k_in, q_out, k_dst, angles)
    sizes = (n_tokens, S, H, *q.stride(), *k_in.stride(), *angles.stride())
    meta = dict(HEAD_DIM=D, D_POW2=next_power_of_2(D), ROTARY_DIM=rotary_dim,
                HALF_POW2=next_power_of_2(rotary_dim // 2),
                TAIL_POW2=next_power_of_2(tail) if tail else 0, BLOCK_T=tiles.block_t,
                BLOCK_H=tiles.block_h, INTERLEAVED=interleaved, HAS_K=k is not None,
                INVERSE=inverse, num_warps=tiles.num_warps)
    key = launch_key(pointers, sizes, D, rotary_dim, tiles, interleaved, k is None, inverse)
    with device_guard(q):
        _LAUNCH(key, grid, (*pointers, *sizes), meta)
    return q_out, k_out
