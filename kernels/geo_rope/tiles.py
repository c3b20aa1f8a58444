"""Tile policy of the Geo-RoPE kernel: how many tokens and heads one program rotates."""
from __future__ import annotations

import dataclasses
import functools

from .._launch import cdiv, next_power_of_2

__all__ = ["GeoRopeTiles", "geo_rope_tiles"]


@dataclasses.dataclass(frozen=True)
class GeoRopeTiles:
    """Launch shape of ``geo_rope_kernel``: a program rotates ``block_t`` tokens, walking
    their heads ``block_h`` at a time (tile ``[block_t, block_h, next_pow2(D)]``)."""

    block_t: int
    block_h: int
    num_warps: int = 4


@functools.cache
def geo_rope_tiles(H: int, D: int, element_size: int) -> GeoRopeTiles:
    """The tiles for ``H`` heads of width ``D`` with ``element_size``-byte tokens.

    A tile of about 8 KiB per tensor per loop step (4096 elements of 16-bit, 2048 of
    float32), at most 1024 elements per token so several tokens share it and their cos/sin;
    ``block_h`` is the power of two that pads ``H`` least (ties: the larger).
    """
    d_pow2 = next_power_of_2(D)
    tile = 8192 // element_size
    cap = min(next_power_of_2(H), max(1, 1024 // d_pow2))
    options = [1 << i for i in range(cap.bit_length()) if (1 << i) <= cap]
    block_h = min(options, key=lambda bh: (cdiv(H, bh) * bh, -bh))
    block_t = max(1, min(64, tile // (block_h * d_pow2)))
    return GeoRopeTiles(block_t=block_t, block_h=block_h)
