"""Tile policy of the relation-loss kernels, for one problem on one target.

``relation_loss_tiles`` builds a ``RelationLossTiles`` from the sizes, the feature dtypes and
the ``Target``; the launcher takes it as an argument (default: built for its inputs), so
tuning and report tools pass their own (``dataclasses.replace`` of the default).

Tiles are fixed, not autotuned: the reduction order, hence every bit of the loss and the
gradient, depends on them.
- Interpreter: small tiles, so tests at small shapes cross every block border; a resident
  limit of 32 slots and a split of 2, so they take every row-kernel and anchor-share path.
- GPU, 16-bit features: the fastest of ``benchmarks/tune_relation_loss.py`` at the benchmark
  shapes (``benchmarks/results/``). The norm pass's loads are not pipelined
  (``common.sum_squares``), so its programs are many and small.
- GPU, float32 features: IEEE FMA dots, narrower tiles, no split.
"""
from __future__ import annotations

import dataclasses

import torch

from .._launch import cdiv, next_power_of_2
from .._target import Target

__all__ = ["RelationLossTiles", "relation_loss_tiles", "share_partials", "split_fits"]


@dataclasses.dataclass(frozen=True)
class RelationLossTiles:
    """Block sizes, warps and pipeline depths of the four kernels, and two choices that
    follow from the shape: ``resident`` (the row kernel holds all of a row block's h on chip)
    and ``share_split`` (programs that share an anchor-share tile's rows)."""

    norm_rows: int          # row_norms_kernel: rows per program
    norm_cols: int          # ... channels per step
    fwd_rows: int           # relation_loss_kernel: rows per program (BLOCK_M)
    fwd_slots: int          # ... anchor slots per tile (BLOCK_K)
    channels: int           # ... channels per tl.dot step (BLOCK_C)
    fwd_stages: int
    fwd_warps: int
    share_slots: int        # anchor_share_kernel: slots per program (BLOCK_A)
    share_cols: int         # ... output channels per program (BLOCK_O)
    share_rows: int         # ... rows per tl.dot step (BLOCK_R)
    share_stages: int
    share_warps: int
    share_split: int        # ... programs per (slot block, channel block) (SPLIT)
    share_compensated: bool  # ... Kahan-compensated sums over the rows (long fp32 sums)
    row_rows: int           # row_share_kernel: rows per program (BLOCK_M)
    row_cols: int           # ... output channels per step (BLOCK_O)
    row_slots: int          # ... slots per step (BLOCK_K): next_pow2(K) when resident
    row_compare: int        # ... slots compared per step to find a row's first slot (BLOCK_Y)
    row_warps: int
    row_stages: int
    resident: bool          # the row kernel holds its rows' h on chip (then h may live in the
                            # gradient's buffer, which the row kernel overwrites)


# (norm r, norm c, fwd m, fwd k, channels, fwd stages, fwd warps, share a, share o, share r,
#  share stages, share warps, most programs per share tile, widest resident next_pow2(K))
_BASE = {
    "interpreter": (16, 32, 32, 32, 32, 1, 4, 32, 32, 32, 1, 4, 2, 32),
    "gpu fp32": (32, 64, 64, 64, 32, 2, 4, 64, 64, 32, 2, 4, 1, 256),
    "gpu 16-bit": (32, 128, 128, 128, 64, 3, 8, 64, 128, 64, 3, 4, 8, 1024),
}


# The anchor share is a small difference of two sums over every row of a group: the product
# sum, in steps of ``share_rows`` rows per program, and the radial sum over the forward's row
# blocks. A plain fp32 running sum loses about ``steps * eps`` of its magnitude. Up to this
# many steps that stays within twice PyTorch's fp32 error (its GEMMs sum in short chains); past
# it, fp32 features get Kahan-compensated sums, whose second accumulator tile costs registers
# (spills at the 16-bit tile's 64 x 128). 16-bit features skip it: their products' rounding
# (2^-9 relative and more) outweighs a running sum's loss at any row count the grids hold.
_PLAIN_SUM_STEPS = 64


def share_partials(C1: int, K: int, element_size: int, h_in_grad: bool, share_cols: int):
    """``(part_row, part_col, part_chunks)``: where a split anchor share keeps its fp32
    partials. The gradient's buffer holds nothing but h until the row kernel writes the
    gradient; seen as fp32 rows ``part_row`` wide, its columns from ``part_col`` on (past h's,
    128-byte aligned; all of them when h has a buffer of its own) take ``part_chunks`` chunks
    of ``share_cols`` fp32 each. No extra memory."""
    part_row = C1 * element_size // 4
    part_col = -(-K * element_size // 128) * 32 if h_in_grad else 0
    return part_row, part_col, (part_row - part_col) // share_cols


def split_fits(G: int, M: int, C1: int, K: int, element_size: int, h_in_grad: bool,
               share_slots: int, share_cols: int, split: int) -> bool:
    """Whether ``split`` programs per anchor-share tile find room for their partials: the
    gradient's rows are 16-byte multiples and their free columns hold every partial."""
    if split == 1:
        return True
    _, _, chunks = share_partials(C1, K, element_size, h_in_grad, share_cols)
    tiles = G * cdiv(K, share_slots) * cdiv(C1, share_cols)
    return (C1 * element_size % 16 == 0 and chunks >= 1
            and tiles * split * share_slots <= G * M * chunks)


def _row_tiles(target: Target, model_dtype: torch.dtype, k_pad: int, resident: bool):
    """``(BLOCK_M, BLOCK_O, num_warps, num_stages)`` of the row kernel. Resident h takes
    ``BLOCK_M x next_pow2(K)`` of shared memory next to the stages of the
    ``next_pow2(K) x BLOCK_O`` anchor tile: the tiles below fit sm_90's 227 KiB a block with no
    spills (``python -m benchmarks.ptxas_report relation_loss relation_loss_edges``)."""
    if not target.gpu:
        return 16, 32, 4, 1
    if model_dtype == torch.float32:
        return 32, 64, 4, 2
    if not resident:
        return 64, 128, 8, 3
    if k_pad <= 256:  # 128-row tiles read the anchors' features half as often
        return 128, 64, 8, 3
    if k_pad <= 512:
        return 64, 64, 8, 2
    return 64, 32, 8, 1  # 64 x 1024 of h: one stage of 32 channels (32 x 32 on 4 warps spill)


def _share_split(G, M, C1, K, element_size, h_in_grad, share_slots, share_cols, share_rows,
                 most: int, target: Target) -> int:
    """Programs per anchor-share tile. GPU: where the unsplit tiles are fewer than the
    multiprocessors, doubled (up to ``most``) while the grid holds fewer than two programs per
    multiprocessor, as long as every split keeps 8 row steps. Interpreter: ``most`` where it
    fits. Then halved until the partials fit (``split_fits``)."""
    _, _, chunks = share_partials(C1, K, element_size, h_in_grad, share_cols)
    if C1 * element_size % 16 or chunks < 1:
        return 1
    tiles = G * cdiv(K, share_slots) * cdiv(C1, share_cols)
    if target.gpu:
        split, sms = 1, target.multiprocessors
        while (tiles < sms and tiles * split < 2 * sms and split < most
               and M >= 2 * split * 8 * share_rows):
            split *= 2
    else:
        split = most if M >= most * share_rows else 1
    while split > 1 and not split_fits(G, M, C1, K, element_size, h_in_grad, share_slots,
                                       share_cols, split):
        split //= 2
    return split


def relation_loss_tiles(G: int, M: int, C1: int, K: int, model_dtype: torch.dtype,
                        teacher_dtype: torch.dtype, target: Target) -> RelationLossTiles:
    """The tiles for ``G`` groups of ``M`` rows, ``C1`` model channels and ``K`` anchors.

    The anchor share's width starts at the table's and halves (down to 64) while even the
    split grid would leave multiprocessors idle: each program reads its slots' columns of h
    and ``share_cols`` channels of every row, so halving the width doubles what the grid reads
    in all and a split does not; the split comes first.
    """
    if not target.gpu:
        kind = "interpreter"
    elif torch.float32 in (model_dtype, teacher_dtype):
        kind = "gpu fp32"
    else:
        kind = "gpu 16-bit"
    (norm_r, norm_c, fwd_m, fwd_k, chans, fwd_s, fwd_w, share_a, width, share_r, share_s,
     share_w, most, resident_k) = _BASE[kind]
    k_pad = max(16, next_power_of_2(K))  # tl.dot needs a reduction width of 16 when compiled
    resident = k_pad <= resident_k
    h_in_grad = K <= C1 and resident
    size = model_dtype.itemsize
    while True:
        split = _share_split(G, M, C1, K, size, h_in_grad, share_a, width, share_r, most,
                             target)
        if (not target.gpu or width <= 64
                or G * cdiv(K, share_a) * cdiv(C1, width) * split >= target.multiprocessors):
            break
        width //= 2
    row_m, row_o, row_w, row_s = _row_tiles(target, model_dtype, k_pad, resident)
    row_k = k_pad if resident else share_r
    return RelationLossTiles(
        norm_rows=norm_r, norm_cols=norm_c, fwd_rows=fwd_m, fwd_slots=fwd_k, channels=chans,
        fwd_stages=fwd_s, fwd_warps=fwd_w, share_slots=share_a, share_cols=width,
        share_rows=share_r, share_stages=share_s, share_warps=share_w, share_split=split,
        share_compensated=(model_dtype == torch.float32 and max(
            cdiv(cdiv(M, split), share_r), cdiv(M, fwd_m)) > _PLAIN_SUM_STEPS),
        row_rows=row_m, row_cols=row_o, row_slots=row_k, row_compare=min(row_k, 64),
        row_warps=row_w, row_stages=row_s, resident=resident)
