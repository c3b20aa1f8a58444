"""Tile policy of the fused RMSNorm + rotary kernels: Geo-RoPE's tiles (the same memory
pattern: a block of tokens, their heads a few at a time), with half the tokens per program in
the backward, which holds the tokens, their gradients and their products at once: halving the
tile keeps its registers per thread (and so the warps resident per multiprocessor, which hide
the memory latency) near the forward's (``python -m benchmarks.ptxas_report qk_norm_rope``).
Halving the tokens rather than the heads per step also halves the cos/sin each program holds
and keeps the head loop as short as the forward's; a sweep of the backward's tiles on the GPU
is in ``benchmarks/results/`` (``sweep-*-qk-norm-rope-bwd-tiles-*``)."""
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
        tiles = dataclasses.replace(tiles, block_t=max(1, tiles.block_t // 2))
    return tiles
