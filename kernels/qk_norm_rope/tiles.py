"""Tile policy of the fused RMSNorm + rotary kernels: Geo-RoPE's tiles (the same memory
pattern: a block of tokens, their heads a few at a time), with half the heads per loop step in
the backward, which holds the tokens, their gradients and their products at once: halving the
step keeps its registers per thread (and so the warps resident per multiprocessor, which hide
the memory latency) near the forward's (``python -m benchmarks.ptxas_report qk_norm_rope``)."""
from __future__ import annotations

import dataclasses
import functools

from ..geo_rope.tiles import GeoRopeTiles, geo_rope_tiles

__all__ = ["qk_norm_rope_tiles"]


@functools.cache
def qk_norm_rope_tiles(H: int, D: int, element_size: int, backward: bool) -> GeoRopeTiles:
    """The tiles for ``H`` heads of width ``D`` with ``element_size``-byte tokens."""
    tiles = geo_rope_tiles(H, D, element_size)
    if backward:
        tiles = dataclasses.replace(tiles, block_h=max(1, tiles.block_h // 2))
    return tiles
