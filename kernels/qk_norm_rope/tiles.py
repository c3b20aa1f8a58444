"""Tile policy of the fused RMSNorm + rotary kernels, from Geo-RoPE's tiles (the same memory
pattern: a block of tokens, their heads a few at a time).

The forward takes Geo-RoPE's tiles. The backward holds the tokens, their gradients and their
products at once and runs two reductions per head step (the norm and ``u . x``), during which
a step's loads are done: it takes half the tokens and half the heads per step (a quarter of
the tile) and pipelines its head loop ``stages`` deep, so the loads of the next steps are in
flight, through shared memory (cp.async), while a step reduces. At B 8, S 3600, H 40, D 128,
bf16, Geo-RoPE on sm_90 that measured fastest of the candidates of
``python -m benchmarks.tune_qk_norm_rope`` (tokens and heads per program, warps, 1-4 stages,
a register cap; results in ``benchmarks/results/``): three stages beat one at every tile timed
with both, four beat three at 2 x 4.

``max_registers`` caps ptxas's registers per thread (more programs per multiprocessor, as long
as nothing spills); no default sets it: no capped candidate measured faster.
"""
from __future__ import annotations

import dataclasses
import functools

from ..geo_rope.tiles import geo_rope_tiles

__all__ = ["QkNormRopeTiles", "qk_norm_rope_tiles"]


@dataclasses.dataclass(frozen=True)
class QkNormRopeTiles:
    """Launch shape of the fused kernels: a program normalises and rotates ``block_t``
    tokens, walking their heads ``block_h`` at a time (tile ``[block_t, block_h, D]``),
    the backward's head loop ``stages`` deep and its registers per thread capped at
    ``max_registers`` (None: no cap; the forward ignores both)."""

    block_t: int
    block_h: int
    num_warps: int = 4
    stages: int = 1
    max_registers: int | None = None


@functools.cache
def qk_norm_rope_tiles(H: int, D: int, element_size: int, backward: bool) -> QkNormRopeTiles:
    """The tiles for ``H`` heads of width ``D`` with ``element_size``-byte tokens."""
    geo = geo_rope_tiles(H, D, element_size)
    if not backward:
        return QkNormRopeTiles(block_t=geo.block_t, block_h=geo.block_h, num_warps=geo.num_warps)
    return QkNormRopeTiles(block_t=max(1, geo.block_t // 2), block_h=max(1, geo.block_h // 2),
                           num_warps=geo.num_warps, stages=4)
