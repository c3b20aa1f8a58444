"""Launchers of the relation-loss kernels: no autograd; inputs validated by ``paiworld.ops``.

``relation_loss_forward`` runs the norm pass and the loss kernel and, when a gradient is
asked for, both gradient kernels too, returning the gradient per unit upstream gradient
(linear in that scalar); ``scale_gradient`` is the whole backward. Formed in the forward, the
gradient's kernels run on the GPU while the host hands over to the backward.

Memory: none of the launches holds a ``(G, M, K)`` relation matrix of its own. ``h`` lives in
the gradient's buffer (the row kernel overwrites it with the gradient) when ``K <= C1`` and
the row kernel holds a row block's h on chip; then the extra memory is the ``(G, K, C1)``
share buffer plus ``O(GM + GMK / BLOCK_M)`` fp32 norms and partials, e.g. 1.8 MiB at G 1,
M 28800, K 512, C 1024 in bf16 (3% of ``f_model``). Otherwise h gets a ``(G, M, K)`` buffer
and the row kernel streams it in anchor blocks. The fp32 state (norms, partials, tickets) is
one workspace allocation (``common.state_layout``). Channel widths change loop trip counts
only, so registers do not grow with ``C``.

The launches sit on the host's critical path at the benchmark shapes: everything a call's
shapes, dtypes and tiles fix is computed once into a plan, and the launches are replayed
without Triton's argument binding (``LaunchCache``).
"""
from __future__ import annotations

from typing import NamedTuple

import torch

from paiworld._dtypes import KERNEL_TOKEN_DTYPES

from .._interpreter import patch_interpreter_loops
from .._launch import LaunchCache, cdiv, device_guard
from .._target import target_of
from .forward import relation_loss_kernel, row_norms_kernel
from .gradient import anchor_share_kernel, row_share_kernel
from .tiles import RelationLossTiles, relation_loss_tiles, share_partials, split_fits

__all__ = ["relation_loss_forward", "scale_gradient"]


class _Launch(NamedTuple):
    grid: tuple
    meta: dict
    run: LaunchCache


class _Plan(NamedTuple):
    """What a call's shapes, dtypes and tiles fix (``_plan``)."""

    tiles: RelationLossTiles
    nmb: int                # the loss kernel's row blocks per group
    ws_fwd: int             # workspace elements of a loss without gradient
    ws_grad: int            # and with the gradient kernels' state
    h_in_grad: bool         # h lives in the gradient's buffer
    inv_count: float        # 1 / (G M K)
    n_tickets: int          # anchor-share tickets per group (0 without a split)
    share_sizes: tuple      # the anchor share's (split_rows, part_row, part_col, part_chunks)
    norms: _Launch
    loss: tuple             # (without, with the gradient's outputs): two metas, one cache
    share: _Launch
    rows: _Launch


_PLANS: dict = {}
# CUDA caps grid axes 1 and 2 at 65535 programs (row blocks and anchor blocks sit there), and
# the loss's fp32 ticket counts its programs exactly up to 2^24.
_MAX_GRID_YZ = 65535
_MAX_TICKETS = 1 << 24


def _check_grid(plan: _Plan, G: int, M: int, K: int) -> None:
    """A ValueError naming the argument whose size the kernels' grids cannot hold."""
    launches = (plan.norms, plan.loss[0], plan.share, plan.rows)
    if any(n > _MAX_GRID_YZ for launch in launches for n in launch.grid[1:]):
        t = plan.tiles
        most_rows = _MAX_GRID_YZ * min(t.norm_rows, t.fwd_rows, t.row_rows)
        if M > most_rows:
            raise ValueError(f"f_model: the triton relation loss takes at most {most_rows} "
                             f"rows per group here, got M = {M}; backend='reference' takes "
                             "any M")
        raise ValueError(f"anchors: the triton relation loss takes at most "
                         f"{_MAX_GRID_YZ * t.share_slots} anchors per group here, got K = {K}")
    if G * plan.nmb >= _MAX_TICKETS:
        raise ValueError(f"f_model: the triton relation loss takes fewer than {_MAX_TICKETS} "
                         f"row blocks of {plan.tiles.fwd_rows} in all, got G = {G} groups of "
                         f"M = {M} rows; backend='reference' takes any size")


def _precision(dtype: torch.dtype) -> str:
    # fp32 inputs: exact IEEE products (TF32 would drop 13 mantissa bits); 16-bit: tensor cores.
    return "ieee" if dtype == torch.float32 else "tf32"


def _plan(f_model: torch.Tensor, f_teacher: torch.Tensor, K: int,
          tiles: RelationLossTiles | None) -> _Plan:
    key = (f_model.device, f_model.dtype, f_teacher.dtype, *f_model.shape, f_teacher.shape[2],
           K, tiles)
    plan = _PLANS.get(key)
    if plan is None:
        G, M, C1 = f_model.shape
        if tiles is None:
            tiles = relation_loss_tiles(G, M, C1, K, f_model.dtype, f_teacher.dtype,
                                        target_of(f_model.device))
        plan = _build_plan(G, M, C1, K, f_model.dtype, f_teacher.dtype, tiles)
        _check_grid(plan, G, M, K)
        _PLANS[key] = plan
    return plan


def _build_plan(G: int, M: int, C1: int, K: int, model_dtype: torch.dtype,
                teacher_dtype: torch.dtype, t: RelationLossTiles) -> _Plan:
    nmb = cdiv(M, t.fwd_rows)
    h_in_grad = K <= C1 and t.resident
    split = t.share_split
    assert split_fits(G, M, C1, K, model_dtype.itemsize, h_in_grad, t.share_slots,
                      t.share_cols, split), f"no room for the partials of {split} splits"
    slot_blocks = cdiv(K, t.share_slots)
    n_tickets = slot_blocks * cdiv(C1, t.share_cols) if split > 1 else 0
    split_rows = cdiv(cdiv(M, split), t.share_rows) * t.share_rows
    precision = _precision(model_dtype)
    loss_run = LaunchCache(relation_loss_kernel)
    loss = tuple(_Launch((G, nmb), dict(
        BLOCK_M=t.fwd_rows, BLOCK_K=t.fwd_slots, BLOCK_C=t.channels, NUM_STAGES=t.fwd_stages,
        PRECISION_F=precision, PRECISION_T=_precision(teacher_dtype), WITH_GRAD=with_grad,
        num_warps=t.fwd_warps), loss_run) for with_grad in (False, True))
    return _Plan(
        tiles=t, nmb=nmb, ws_fwd=G * (nmb + 2 * M) + 1,
        ws_grad=G * (nmb * (K + 1) + 3 * M + K + n_tickets) + 1,
        h_in_grad=h_in_grad, inv_count=1.0 / (G * M * K), n_tickets=n_tickets,
        share_sizes=(split_rows, *share_partials(C1, K, model_dtype.itemsize, h_in_grad,
                                                 t.share_cols)),
        norms=_Launch((G, cdiv(M, t.norm_rows)),
                      dict(BLOCK_R=t.norm_rows, BLOCK_C=t.norm_cols, num_warps=4),
                      LaunchCache(row_norms_kernel)),
        loss=loss,
        share=_Launch((G, slot_blocks, cdiv(C1, t.share_cols) * split),
                      dict(BLOCK_A=t.share_slots, BLOCK_O=t.share_cols, BLOCK_R=t.share_rows,
                           SPLIT=split, COMPENSATED=t.share_compensated,
                           NUM_STAGES=t.share_stages, PRECISION=precision,
                           num_warps=t.share_warps),
                      LaunchCache(anchor_share_kernel)),
        rows=_Launch((G, cdiv(M, t.row_rows)),
                     dict(BLOCK_M=t.row_rows, BLOCK_O=t.row_cols, BLOCK_K=t.row_slots,
                          BLOCK_Y=t.row_compare, RESIDENT=t.resident, PRECISION=precision,
                          num_warps=t.row_warps, num_stages=t.row_stages),
                     LaunchCache(row_share_kernel)),
    )


def _launch_key(with_grad: bool, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor) -> tuple:
    """What may change between calls of one plan and enters Triton's specialisation: the
    strides of a call's inputs ``a, b, c`` (their dtypes and sizes are the plan's) and whether
    their data is 16-byte aligned.  The buffers a call allocates itself (workspace, gradient,
    h, shares) are aligned by the allocator and laid out by the plan.  Spelled out for three
    tensors: the launchers call it on the host's critical path."""
    return (with_grad, a.stride(), b.stride(), c.stride(), a.data_ptr() % 16 == 0,
            b.data_ptr() % 16 == 0, c.data_ptr() % 16 == 0)


def relation_loss_forward(f_model, f_teacher, anchors, beta: float, with_grad: bool,
                          tiles: RelationLossTiles | None = None):
    """``(loss, grad)``: the 0-d fp32 loss and, ``with_grad``, the gradient w.r.t. ``f_model``
    per unit upstream gradient (else None); the backward is ``scale_gradient``.

    Args:
        f_model: ``(G, M, C1)`` float32/float16/bfloat16, any strides.
        f_teacher: ``(G, M, C2)`` float32/float16/bfloat16, any strides.
        anchors: ``(G, K)`` int64 in ``[0, M)``, ``K >= 1``.
        beta: SmoothL1 threshold, ``>= 0``.
        with_grad: also form the gradient (``(G, M, C1)`` contiguous, ``f_model``'s dtype).
        tiles: default ``relation_loss_tiles`` for these inputs on their device.
    """
    G, M, C1 = f_model.shape
    K = anchors.shape[1]
    device = f_model.device
    assert f_model.dtype in KERNEL_TOKEN_DTYPES and f_teacher.dtype in KERNEL_TOKEN_DTYPES
    if G * M == 0:  # a mean over no entries, as the reference's; nothing to launch
        grad = torch.empty(G, M, C1, dtype=f_model.dtype, device=device) if with_grad else None
        return torch.full((), float("nan"), dtype=torch.float32, device=device), grad
    patch_interpreter_loops()
    plan = _plan(f_model, f_teacher, K, tiles)
    ws = torch.empty(plan.ws_grad if with_grad else plan.ws_fwd, dtype=torch.float32,
                     device=device)
    loss = torch.empty((), dtype=torch.float32, device=device)
    grad = None
    h = ws  # without a gradient h is never dereferenced: any tensor stands in
    if with_grad:
        grad = torch.empty(G, M, C1, dtype=f_model.dtype, device=device)
        h = (grad if plan.h_in_grad
             else torch.empty(G, M, K, dtype=f_model.dtype, device=device))
    h_strides = (h.stride(0), h.stride(1)) if with_grad else (0, 0)
    key = _launch_key(with_grad, f_model, f_teacher, anchors)
    _, fs, ts, as_ = key[:4]
    C2 = f_teacher.shape[2]
    with device_guard(f_model):
        norms, loss_launch = plan.norms, plan.loss[with_grad]
        norms.run(key, norms.grid, (f_model, f_teacher, ws, M, K, plan.nmb, C1, C2, *fs, *ts),
                  norms.meta)
        loss_launch.run(
            key, loss_launch.grid,
            (f_model, f_teacher, anchors, ws, h, loss, M, K, C1, C2, plan.inv_count,
             plan.n_tickets, beta, 0.5 / beta if beta > 0 else 0.0,
             1.0 / beta if beta > 0 else 0.0, *fs, *ts, *as_, *h_strides),
            loss_launch.meta)
        if with_grad:
            shares = torch.empty(G, K, C1, dtype=f_model.dtype, device=device)
            # With a split the partials go to grad's free columns, as fp32 (any tensor
            # otherwise).
            parts = grad.view(torch.float32) if plan.n_tickets else grad
            share, rows = plan.share, plan.rows
            share.run(key, share.grid,
                      (f_model, anchors, ws, h, shares, parts, M, K, C1, plan.nmb,
                       plan.inv_count, *plan.share_sizes, *fs, *as_, *h_strides), share.meta)
            rows.run(key, rows.grid,
                     (f_model, anchors, ws, shares, h, grad, M, K, C1, plan.nmb,
                      plan.inv_count, *fs, *as_, *h_strides), rows.meta)
    return loss, grad


def scale_gradient(grad_loss: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """``grad_loss * grad`` in place: the gradient w.r.t. ``f_model`` from the forward's
    gradient per unit upstream gradient (one elementwise pass; rounded twice where
    ``grad_loss != 1``). One PyTorch op: a Triton kernel in its place measured faster where
    the call is GPU-bound and slower where it is host-bound (``benchmarks/RESULTS.md``)."""
    return grad.mul_(grad_loss)
