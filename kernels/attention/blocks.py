"""Block maps of a group mask: which blocks of its loop a masked attention program visits.

A program owns one block of rows (queries in the forward and dQ, keys in dK/dV) and loops over
blocks of the other axis. For each row block the map lists the loop blocks in which every
(row, column) pair is allowed (the kernels run them unmasked, as the full attention loop) and
those in which some are (masked pair by pair); blocks with no allowed pair are not listed, so
the kernels never visit them and their time scales with the mask's density. Two branch-free
loops over the lists keep the unmasked one software-pipelined, as the full attention loop is.

Layout, int32 ``(B or 1, n_rows, 2, 1 + n_cols)`` contiguous: ``[b, r, kind, 0]`` is the count
of row block r's loop blocks of ``kind`` (0: every pair allowed, 1: some), ``[b, r, kind, 1:]``
their indices in ascending order (entries past the count are unused). The block holding the
loop's tail (S not a multiple of its size) is never kind 0, so kind 0 needs no bounds mask.
"""
from __future__ import annotations

import torch

from .._launch import cdiv

__all__ = ["block_map", "mask_tensors", "no_mask_tensors"]


def _group_spans(S: int, group_size: int, block: int, device) -> tuple[torch.Tensor, ...]:
    """``(first, end)``: the groups ``first .. end - 1`` that each block of ``block`` tokens
    touches."""
    starts = torch.arange(0, S, block, device=device)
    last = (starts + block).clamp(max=S) - 1
    return starts // group_size, last // group_size + 1


def block_map(table: torch.Tensor, group_size: int, S: int, row_block: int, col_block: int,
              rows_are_keys: bool = False) -> torch.Tensor:
    """The block map of a group mask for one tile.

    Args:
        table: int8/bool ``(B or 1, G, G)``, ``table[b, i, j]`` nonzero when the queries of group
            i may attend to the keys of group j; ``G * group_size == S``.
        row_block, col_block: tokens per row block (the program's) and per loop block.
        rows_are_keys: rows are key blocks and the loop runs over query blocks (dK/dV).

    Returns:
        int32 ``(B or 1, cdiv(S, row_block), 2, 1 + cdiv(S, col_block))``, laid out as the
        module docstring says.
    """
    allowed = table.to(torch.int32)
    if rows_are_keys:
        allowed = allowed.transpose(1, 2)
    # Allowed group pairs in every rectangle of groups, from the table's 2-D prefix sums:
    # sum over [r0, r1) x [c0, c1) = P[r1, c1] - P[r0, c1] - P[r1, c0] + P[r0, c0].
    prefix = torch.nn.functional.pad(allowed.cumsum(1).cumsum(2), (1, 0, 1, 0))
    r0, r1 = _group_spans(S, group_size, row_block, table.device)
    c0, c1 = _group_spans(S, group_size, col_block, table.device)
    r0, r1 = r0[:, None], r1[:, None]
    count = prefix[:, r1, c1] - prefix[:, r0, c1] - prefix[:, r1, c0] + prefix[:, r0, c0]
    every = count == (r1 - r0) * (c1 - c0)
    if S % col_block:
        every[..., -1] = False
    some = (count > 0) & ~every
    n_cols = cdiv(S, col_block)
    out = torch.empty((*count.shape[:2], 2, 1 + n_cols), dtype=torch.int32, device=table.device)
    for kind, listed in enumerate((every, some)):
        out[:, :, kind, 0] = listed.sum(-1, dtype=torch.int32)
        # A stable sort of "not listed" puts the listed indices first, in ascending order.
        out[:, :, kind, 1:] = torch.argsort((~listed).to(torch.int8), dim=-1, stable=True)
    return out


def mask_tensors(groups, S: int, row_block: int, col_block: int, rows_are_keys: bool = False):
    """What a masked kernel reads of a group mask: ``((table, blocks), (group_size, G),
    (table batch stride, blocks batch stride))``.

    ``groups`` is ``(table, group_size)``, the int8 ``(B or 1, G, G)`` contiguous table; blocks
    is its ``block_map`` for programs of ``row_block`` rows looping over ``col_block``; the
    batch strides are 0 for one shared table.
    """
    table, group_size = groups
    blocks = block_map(table, group_size, S, row_block, col_block, rows_are_keys)
    strides = (0, 0) if table.shape[0] == 1 else (table.stride(0), blocks.stride(0))
    return (table, blocks), (group_size, table.shape[-1]), strides


def no_mask_tensors(like: torch.Tensor):
    """``mask_tensors``' shape for a launch without a mask: ``like`` stands in for both
    tensors (never read), sizes 1, strides 0."""
    return (like, like), (1, 1), (0, 0)
