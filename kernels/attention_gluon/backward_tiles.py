"""Tile policy of the Gluon attention backward: which kernel mode, block shapes, ring depths,
warps and register budgets of its dK/dV and dQ kernels, for one problem.

``gluon_backward_tiles`` builds a ``GluonBackwardTiles`` from the head dim, the token dtype and
the sequence length; the launcher takes it as an argument (default: built for its inputs), so
tuning and report tools pass their own.

Constraints the numbers follow (sm_90: 227 KiB of shared memory and 64 K registers per block):

- Accumulator rows: a warpgroup (4 warps, one m64 wgmma row block) per 64 rows. One
  partition ("pipelined"): ``dkdv_block_n / 16`` and ``dq_block_m / 16`` warps, at most 8
  (255 registers per thread). Warp-specialised ("ws"): 2 consumer warpgroups of 64 rows each
  (so both blocks are 128) and a 1-warp producer; warps and registers are handed out per
  warpgroup, so the producer takes a whole warpgroup's registers at ``producer_regs`` and the
  consumers share the rest in multiples of 8 (``consumer_regs``, at most 255); ``maxnreg`` is
  the launch's per-thread budget over the three warpgroups.
- Registers per thread of a warpgroup of the dK/dV kernel (64 key rows): dK and dV ``D / 2``
  float32 each, S^T (then P^T) and dP^T ``dkdv_block_m / 2`` each, P^T and dS^T (16-bit
  register operands) ``dkdv_block_m / 4`` each, lse2 and delta ``dkdv_block_m / 4`` each: 64
  queries per step (at D 128, 128 would need 64 more for S^T and dP^T beside 128 for dK, dV).
- The dQ reduction (``dq_reduce``) adds a ``[dkdv_block_m, DQ_REDUCE_COLS]`` float32
  accumulator (``DQ_REDUCE_COLS / 2`` per thread), one column chunk of dQ at a time, and its
  product reads dS^T as a wgmma's A from shared memory, so ``dkdv_block_m`` is a multiple of
  64 (the wgmma's M).
- Registers per thread of a warpgroup of the dQ kernel (64 query rows): dQ ``D / 2``, S (then
  P) and dP ``dq_block_n / 2`` each, dS ``dq_block_n / 4``: at D 128, 64 keys per step.
- Gluon tensors have power-of-two shapes and a wgmma's K is a multiple of 16, so every block
  is a power of two from 16; a TMA box has at most 256 rows.
- Shared memory: the dK/dV kernel holds K and V (``dkdv_block_n`` rows each) and
  ``dkdv_stages`` Q and dO boxes (``dkdv_block_m`` rows each), with ``dq_reduce`` a dS^T tile
  and a float32 dQ box of ``DQ_REDUCE_COLS`` columns per part (``dq_split``:
  ``DQ_SPLIT_BUFFERS`` buffers of the dS^T tiles, boxes of D / 2 columns); the dQ kernel holds
  Q and dO (``dq_block_m`` rows each) and ``dq_stages`` K and V boxes (``dq_block_n`` rows
  each). With Geo-RoPE each also holds its resident rows' cosines and sines, ``D / 2`` float32
  each per row (the epilogue's angles; the dK/dV kernel only where they fit,
  ``dkdv_holds_angles``). The rings keep their slots on short sequences (slots past the
  last block stay unused): the register file already holds one program per multiprocessor.
"""
from __future__ import annotations

import dataclasses
import functools

import torch

from .tiles import REGISTERS, ROWS_PER_WARPGROUP, SMEM, maxnreg, register_split

__all__ = ["GluonBackwardTiles", "gluon_backward_tiles", "dq_reducible", "BACKWARD_KERNELS",
           "DQ_REDUCE_COLS", "DQ_SPLIT_BUFFERS"]

BACKWARD_KERNELS = ("ws", "pipelined")
DQ_REDUCE_COLS = 64      # dQ columns per TMA reduction of the dK/dV kernel (module docstring)
# dq_split: buffers of the parts' dS^T tiles. Item t's are read by every part in step t + 1
# (beside item t + 1's dK and dV), so a part may run a step ahead of the other; with three it
# writes item t + 1's while the other part still reads item t - 1's.
DQ_SPLIT_BUFFERS = 3

_MAX_WARPS = 8           # 255 registers per thread at most (64 K per block / 256 threads)


def _angle_bytes(rows: int, D: int, rope: bool) -> int:
    """Shared memory of ``rows`` resident tokens' Geo-RoPE angles (``rope``): a float32
    cosine and sine per pair, ``D / 2`` pairs."""
    return rows * D * 4 if rope else 0


@dataclasses.dataclass(frozen=True)
class GluonBackwardTiles:
    """Launch choices of the Gluon attention backward (see the module docstring)."""

    kernel: str         # "ws": producer warp + 2 consumer warpgroups; "pipelined": one partition
    dkdv_block_n: int   # keys per dK/dV program (rows of its dK and dV accumulators)
    dkdv_block_m: int   # queries per step of its loop (columns of S^T and dP^T)
    dkdv_stages: int    # slots of its Q/dO ring
    dq_block_m: int     # queries per dQ program (rows of its dQ accumulator)
    dq_block_n: int     # keys per step of its loop (columns of S and dP)
    dq_stages: int      # slots of its K and V rings
    delta_rows: int     # queries per program of the stats kernel (lse2, delta)
    producer_regs: int  # ws: registers per thread of the producer warpgroup (setmaxnreg)
    consumer_regs: int  # ws: registers per thread of each consumer warpgroup (setmaxnreg)
    # ws, full attention: the dK/dV kernel adds each step's dQ into a float32 buffer by TMA
    # reduction and no dQ kernel runs (not deterministic: under
    # ``torch.use_deterministic_algorithms`` the launcher runs the dQ kernel instead)
    dq_reduce: bool = False
    # with dq_reduce: each part sums half of dQ's columns over both parts' keys (their dS^T
    # tiles side by side in shared memory, DQ_SPLIT_BUFFERS buffers, each item's product one
    # step late, so the parts wait on each other only a step apart), one TMA reduction per
    # part and step instead of D / DQ_REDUCE_COLS
    dq_split: bool = False
    # with Geo-RoPE: the dK/dV epilogue turns dk back by its keys' angles where they fit
    # (``dkdv_holds_angles``); False: a Geo-RoPE pass over dk follows the kernel, and the
    # kernel's shared memory holds no angles (a tile option the tune tool times)
    dk_epilogue: bool = True

    @property
    def parts(self) -> int:
        """Consumer warpgroups per program, each with its own resident boxes (1: one partition
        of all the program's warps)."""
        return 2 if self.kernel == "ws" else 1

    @property
    def dkdv_warps(self) -> int:
        """``num_warps`` of the dK/dV kernel: a warpgroup per 64 key rows (ws: consumer 0)."""
        return 4 if self.kernel == "ws" else 4 * self.dkdv_block_n // ROWS_PER_WARPGROUP

    @property
    def dq_warps(self) -> int:
        """``num_warps`` of the dQ kernel: a warpgroup per 64 query rows (ws: consumer 0)."""
        return 4 if self.kernel == "ws" else 4 * self.dq_block_m // ROWS_PER_WARPGROUP

    @property
    def maxnreg(self) -> int | None:
        """ws: the per-thread register budget over the three warpgroups."""
        if self.kernel != "ws":
            return None
        return maxnreg(self.producer_regs, self.consumer_regs, self.parts)

    def dkdv_smem_bytes(self, D: int, itemsize: int, rope: bool = False) -> int:
        """Shared memory of the dK/dV kernel's tiles: K, V, the Q/dO ring, with ``dq_reduce``
        a dS^T tile and a float32 dQ box per part, with Geo-RoPE (``rope``) the keys' float32
        cosines and sines (barriers aside)."""
        tiles = 2 * (self.dkdv_block_n + self.dkdv_stages * self.dkdv_block_m) * D * itemsize
        tiles += _angle_bytes(self.dkdv_block_n, D, rope)
        if self.dq_reduce:
            ds_buffers = DQ_SPLIT_BUFFERS if self.dq_split else 1
            tiles += self.dkdv_block_m * (ds_buffers * self.dkdv_block_n * itemsize
                                          + self.parts * self.dq_reduce_cols(D) * 4)
        return tiles

    def reduces_dq(self, q: torch.Tensor, k: torch.Tensor, masked: bool) -> bool:
        """Whether the dK/dV kernel sums dQ by TMA reduction for q and k: ``dq_reduce`` and
        ``dq_reducible(q, k, masked)``; else the dQ kernel runs."""
        return self.dq_reduce and dq_reducible(q, k, masked)

    def dkdv_holds_angles(self, D: int, itemsize: int) -> bool:
        """Whether the dK/dV kernel holds its keys' Geo-RoPE angles, so that its epilogue turns
        dK back: with ``dk_epilogue`` where its tiles leave room for them. Where they do not
        (the split dQ reduction at D 128), or without ``dk_epilogue``, a Geo-RoPE pass over dk
        follows the kernel."""
        return self.dk_epilogue and self.dkdv_smem_bytes(D, itemsize, rope=True) <= SMEM

    def dq_reduce_cols(self, D: int) -> int:
        """Columns of each float32 dQ box the dQ reduction adds: a part's half of D with
        ``dq_split``, else a chunk of ``DQ_REDUCE_COLS``."""
        return D // self.parts if self.dq_split else min(D, DQ_REDUCE_COLS)

    def dq_smem_bytes(self, D: int, itemsize: int, rope: bool = False) -> int:
        """Shared memory of the dQ kernel's tiles: Q, dO, the K and V rings, with Geo-RoPE
        (``rope``) the queries' float32 cosines and sines (barriers aside)."""
        return (2 * (self.dq_block_m + self.dq_stages * self.dq_block_n) * D * itemsize
                + _angle_bytes(self.dq_block_m, D, rope))

    def check(self, D: int, itemsize: int, rope: bool = False) -> None:
        """Assert the constraints of the module docstring (``rope``: with Geo-RoPE)."""
        for rows in (self.dkdv_block_n, self.dkdv_block_m, self.dq_block_m, self.dq_block_n):
            assert 16 <= rows <= 256 and rows & (rows - 1) == 0, self
        assert self.kernel in BACKWARD_KERNELS, self
        assert self.dkdv_block_n % (ROWS_PER_WARPGROUP * self.parts) == 0, self
        assert self.dq_block_m % (ROWS_PER_WARPGROUP * self.parts) == 0, self
        assert max(self.dkdv_warps, self.dq_warps) <= _MAX_WARPS, self
        assert not self.dq_reduce or self.kernel == "ws", self
        assert not self.dq_reduce or self.dkdv_block_m % 64 == 0, self  # the dQ wgmma's M
        assert not self.dq_split or self.dq_reduce, self
        if self.kernel == "ws":
            assert self.dkdv_block_n == self.dq_block_m == 128, self
            assert self.consumer_regs <= 255 and self.consumer_regs % 8 == 0, self
            used = (self.producer_regs + self.parts * self.consumer_regs) * 128
            assert used <= REGISTERS, self
        assert min(self.dkdv_stages, self.dq_stages) >= 1, self
        assert self.dkdv_smem_bytes(D, itemsize, rope and self.dkdv_holds_angles(D, itemsize)
                                    ) <= SMEM, self
        assert self.dq_smem_bytes(D, itemsize, rope) <= SMEM, self


def dq_reducible(q: torch.Tensor, k: torch.Tensor, masked: bool) -> bool:
    """Whether a call's dQ may be summed by the dK/dV kernel's TMA reduction, for q ``(B, S, H,
    D)`` and k ``(B, S, H_kv, D)``: full attention (not ``masked``) with q's heads, not under
    ``torch.use_deterministic_algorithms`` (the reduction's order of adds is not fixed).
    Geo-RoPE does not count: the sum's cast turns it back."""
    return (not masked and k.shape[2] == q.shape[2]
            and not torch.are_deterministic_algorithms_enabled())


@functools.lru_cache(maxsize=256)
def gluon_backward_tiles(D: int, dtype: torch.dtype, S: int, kernel: str = "ws",
                         reducible: bool = True) -> GluonBackwardTiles:
    """The tiles for heads of width ``D`` (64 or 128), ``dtype`` tokens (bfloat16 or float16),
    sequences of ``S`` tokens (no choice depends on it: the rings keep their slots),
    ``kernel`` (``BACKWARD_KERNELS``), for calls whose dQ the dK/dV kernel may sum
    (``reducible``: ``dq_reducible``) or not (group masks, GQA, deterministic).

    dK/dV: 128 keys per program (two warpgroups share each Q/dO tile), 64 queries per step
    (registers; under a mask at D 128 the walk's loop state spills a few scalars, measured
    faster on sm_90 than 32 queries per step without spills). ws, ``reducible``: dQ summed in
    the dK/dV kernel, split between the parts (``dq_split``), with 2 dK/dV slots (at D 128 the
    split's dS^T buffers leave no room for a third, nor for Geo-RoPE's angles: a pass turns dk
    back); measured faster on sm_90 than the dQ kernel and than the reduction in column chunks
    at B 8, H 40, S 3600, D 128 and B 16, H 16, S 3072, D 64, and at D 64 than 3 slots
    (``benchmarks/tune_attention_gluon_backward.py``). Else the dQ kernel: 128 queries per
    program, 64 keys per step at D 128 (128 spill there when S is not a multiple of 16) and
    128 at D 64; both rings with 3 slots for ws at D 128 (measured faster than 2 on sm_90 at
    B 8, H 40, S 3600; 160 KiB of shared memory per kernel), else 2.
    """
    assert D in (64, 128) and dtype in (torch.float16, torch.bfloat16), (D, dtype)
    assert kernel in BACKWARD_KERNELS, kernel
    dq_n = 64 if D == 128 else 128
    stages = 3 if kernel == "ws" and D == 128 else 2
    split = kernel == "ws" and reducible
    producer, consumer = register_split(2)
    tiles = GluonBackwardTiles(
        kernel=kernel, dkdv_block_n=128, dkdv_block_m=64,
        dkdv_stages=2 if split else stages, dq_block_m=128, dq_block_n=dq_n, dq_stages=stages,
        delta_rows=64, producer_regs=producer, consumer_regs=consumer, dq_reduce=split,
        dq_split=split)
    tiles.check(D, dtype.itemsize, rope=True)
    return tiles
