"""Tile policy of the fused RMSNorm + rotary kernels: Geo-RoPE's tiles (the same memory
pattern: a block of tokens, their heads a few at a time), with half the tokens per program in
the backward, which holds the tokens, their gradients and their products at once: halving the
tile keeps its registers per thread (and so the warps resident per multiprocessor, which hide
the memory latency) near the forward's (``python -m benchmarks.ptxas_report qk_norm_rope``).
Halving the tokens rather than the heads per step also halves the cos/sin each program holds
and keeps the head loop as short as the forward's; a sweep of the backward's tiles on the GPU
is in ``benchmarks/results/`` (``sweep-*-qk-norm-rope-bwd-tiles-*``), and
``python -m benchmarks.tune_qk_norm_rope`` repeats it.

The backward's head steps can be software-pipelined (``stages`` > 1: the loads of the next
steps are issued, through shared memory, while a step's reductions run); one stage keeps each
step's loads, reductions and stores in order. ``max_registers`` caps ptxas's registers per
thread: fewer registers let more programs reside per multiprocessor, which hides the memory
latency, as long as nothing spills (for sm_90 the interleaved Geo-RoPE backward at 2 tokens x
8 heads fits 80 without spills; rotate-half layouts spill there).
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
    block_t = max(1, geo.block_t // 2) if backward else geo.block_t
    return QkNormRopeTiles(block_t=block_t, block_h=geo.block_h, num_warps=geo.num_warps)
