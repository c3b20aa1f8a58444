"""Tile policy of the attention kernels: block shapes, the forward's token path and where q
is rotated, for one problem on one target.

``attention_tiles`` builds an ``AttentionTiles`` from the head dim, the token dtype, whether
Geo-RoPE applies, and the ``Target``; the launchers take it as an argument (default: built
for their inputs), so tuning and report tools pass their own instead.

Each kernel gets a tuple of candidate tiles ``(BLOCK_M, BLOCK_N, num_warps, num_stages)``
(for dK/dV, ``BLOCK_N`` is the program's key block): one candidate is launched as it is;
several are autotuned at the first launch per (S, D, Geo-RoPE on/off, dtype). Launches with a
group mask take the first candidate (``AttentionTiles.first_candidates``), so each list starts
with the tile that measures fastest with a mask (for dQ at D 128 the 8-warp 128 x 64 tile,
which compiles without spills where the 4-warp 128 x 32 one spills with the mask's lookups).

Candidates, per kernel and tile width:
- 16-bit tokens, ``D_PAD <= 128``: the three fastest of ``benchmarks/tune_cross_view_attention.py``
  at B 8, H 40, S 3600, D 128 and B 16, H 16, S 3072, D 64 (bf16); the numbers are in
  ``benchmarks/results/``. 128 x 128 forward tiles on 8 warps (one warpgroup per 64 rows)
  fit the registers only on the descriptor path, which holds no ``[rows, D]`` pointer tensors.
- ``D_PAD = 256``: the tiles that compile for sm_90 with no or the fewest register spills
  (``python -m benchmarks.ptxas_report attention --head-dims 256``).
- float32 tokens: exact (IEEE FMA) dots, small tiles.
"""
from __future__ import annotations

import dataclasses
import functools

import torch

from .._target import Target

__all__ = ["Tile", "AttentionTiles", "attention_tiles", "tile_width"]

Tile = tuple[int, int, int, int]  # (BLOCK_M, BLOCK_N, num_warps, num_stages)

_CANDIDATES: dict[str, dict[object, tuple[Tile, ...]]] = {
    "fwd": {64: ((128, 128, 8, 3), (64, 64, 4, 3), (64, 128, 4, 3)),
            128: ((128, 64, 8, 4), (64, 64, 4, 3), (128, 64, 8, 3)),
            256: ((64, 32, 8, 2), (64, 64, 8, 2), (128, 64, 8, 2)),
            "fp32": ((64, 32, 4, 2), (32, 32, 4, 1))},
    "fwd_tma": {64: ((128, 64, 4, 3), (128, 64, 4, 4), (64, 64, 4, 3)),
                128: ((128, 128, 8, 3), (128, 64, 8, 4), (128, 64, 8, 3)),
                256: ((64, 64, 4, 2), (128, 64, 8, 2), (64, 32, 4, 3))},
    "dkdv": {64: ((32, 128, 4, 3), (64, 64, 4, 3), (32, 128, 8, 3)),
             128: ((64, 128, 8, 3), (32, 128, 8, 3), (32, 64, 4, 3)),
             256: ((32, 64, 8, 2), (64, 64, 8, 2), (32, 32, 8, 2)),
             "fp32": ((32, 32, 4, 1), (16, 32, 4, 1))},
    "dq": {64: ((64, 64, 4, 3), (128, 64, 8, 3), (64, 32, 4, 4)),
           128: ((128, 64, 8, 3), (128, 32, 4, 3), (64, 64, 4, 3)),
           256: ((64, 64, 8, 2), (64, 32, 8, 2), (64, 32, 4, 2)),
           "fp32": ((32, 32, 4, 1), (32, 16, 4, 1))},
}
# The interpreter runs one small tile per kernel, BLOCK_M != BLOCK_N so that both tails of
# every loop are exercised (it ignores num_warps and num_stages).
_INTERPRETER = {"fwd": (32, 64, 4, 1), "fwd_tma": (32, 64, 4, 1), "dkdv": (32, 64, 4, 1),
                "dq": (64, 32, 4, 1)}
# The forward rotates its Q tile in the prologue up to this tile width. Wider, the rotation's
# registers spill on sm_90 in every pointer-path candidate, so the Geo-RoPE kernel rotates q
# with k first: one more read of q, and the forward runs as plain attention (its descriptor
# path included).
_ROPE_IN_KERNEL_MAX_D_PAD = 128


@dataclasses.dataclass(frozen=True)
class AttentionTiles:
    """Launch choices of the attention kernels for one problem (see the module docstring)."""

    fwd: tuple[Tile, ...]       # forward, pointer path
    fwd_tma: tuple[Tile, ...]   # forward, tensor-descriptor path
    dkdv: tuple[Tile, ...]
    dq: tuple[Tile, ...]
    delta_rows: int             # rows per program of the backward's delta kernel
    rope_in_kernel: bool        # the forward rotates its Q tile (else q arrives rotated)
    tma: bool                   # the forward may take its descriptor path (16-bit tokens, a
                                # power-of-two head, no rotation in the prologue, a TMA target;
                                # the launcher also needs TMA-addressable q, k, v)

    def first_candidates(self) -> "AttentionTiles":
        """This policy with each kernel's first candidate only: a group mask's block map is
        built for one tile, so masked launches are not autotuned."""
        return dataclasses.replace(self, fwd=self.fwd[:1], fwd_tma=self.fwd_tma[:1],
                                   dkdv=self.dkdv[:1], dq=self.dq[:1])


def tile_width(D: int) -> int:
    """``D_PAD``: the tile width for head dim ``D``, a power of two >= 16 (``tl.dot``)."""
    return max(16, 1 << (D - 1).bit_length())


@functools.cache
def attention_tiles(D: int, dtype: torch.dtype, has_rope: bool, target: Target) -> AttentionTiles:
    """The tiles for heads of width ``D`` and ``dtype`` tokens, with Geo-RoPE or without."""
    d_pad = tile_width(D)
    rope_in_kernel = has_rope and d_pad <= _ROPE_IN_KERNEL_MAX_D_PAD
    tma = (target.tma and not rope_in_kernel and dtype in (torch.float16, torch.bfloat16)
           and D == d_pad)
    if not target.gpu:
        pick = {kind: (tile,) for kind, tile in _INTERPRETER.items()}
    else:
        width = "fp32" if dtype == torch.float32 else max(64, d_pad)
        pick = {kind: table.get(width, ()) for kind, table in _CANDIDATES.items()}
    return AttentionTiles(**pick, delta_rows=32 if d_pad > 128 else 64,
                          rope_in_kernel=rope_in_kernel, tma=tma)
