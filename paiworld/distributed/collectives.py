"""Autograd-aware collectives of frame (context) parallelism, on ``torch.distributed``.

Every function works on any backend (NCCL on GPUs, gloo on CPU) and on the tensors' own
device; with a group of one rank (or no process group initialised and ``group=None``) it
runs the same math without communicating. Each collective is an ``autograd.Function`` whose
backward is the exact adjoint of its forward: every rank must call backward, as every rank
called forward.

Conventions: a *frame group* is the process group a clip's ``T`` frames are sharded over, in
contiguous blocks of ``T / world_size`` frames, rank ``r`` holding frames
``[r * T_local, (r + 1) * T_local)``.
"""
from __future__ import annotations

import torch
import torch.distributed as dist

__all__ = ["group_size", "group_rank", "all_reduce_sum", "all_reduce_mean", "all_to_all",
           "all_gather", "halo_exchange"]

# torch 2.13 renamed the single-tensor all-gather / reduce-scatter (the old names warn there);
# torch 2.11 has only the old ones.
_all_gather_single = getattr(dist, "all_gather_single", None) or dist.all_gather_into_tensor
_reduce_scatter_single = getattr(dist, "reduce_scatter_single", None) or dist.reduce_scatter_tensor


def group_size(group: dist.ProcessGroup | None = None) -> int:
    """Ranks in ``group`` (the default group for ``None``); 1 when no process group is
    initialised and ``group`` is ``None`` (a plain single-process run)."""
    if group is None and not (dist.is_available() and dist.is_initialized()):
        return 1
    return dist.get_world_size(group)


def group_rank(group: dist.ProcessGroup | None = None) -> int:
    """This process's rank within ``group``; 0 in a single-process run (see ``group_size``)."""
    if group is None and not (dist.is_available() and dist.is_initialized()):
        return 0
    return dist.get_rank(group)


class _ReplicatedSum(torch.autograd.Function):
    """``y = sum_r x_r``, the same on every rank: one logical value held replicated.

    Backward passes the upstream gradient through: with every rank back-propagating the same
    gradient of the replicated value (as for a replicated loss), ``dy/dx_r = 1`` gives each
    rank's ``x_r`` exactly its gradient. (The all-reduce of the gradients would count it once
    per rank.)
    """

    @staticmethod
    def forward(ctx, x, group):
        y = x.clone()
        dist.all_reduce(y, op=dist.ReduceOp.SUM, group=group)
        return y

    @staticmethod
    def backward(ctx, grad):
        return grad, None


def all_reduce_sum(x: torch.Tensor, group: dist.ProcessGroup | None = None) -> torch.Tensor:
    """Sum of ``x`` over the ranks of ``group`` (a new tensor; ``x`` is untouched).

    For frame-parallel losses whose ranks hold unequal shares (e.g. a masked mean): each rank
    passes ``sum over its elements / global element count`` and gets the clip's loss.
    Differentiable as one replicated value: its backward, run on every rank with the same
    upstream gradient, passes that gradient to each rank's ``x`` (see ``_ReplicatedSum``).

    Args:
        x: any floating tensor, same shape and dtype on every rank.
        group: the process group (default: the default group).

    Returns:
        tensor of ``x``'s shape and dtype.
    """
    if group_size(group) == 1:
        return x.clone()
    return _ReplicatedSum.apply(x, group)


def all_reduce_mean(x: torch.Tensor, group: dist.ProcessGroup | None = None) -> torch.Tensor:
    """Mean of ``x`` over the ranks of ``group`` (a new tensor; ``x`` is untouched).

    For logging (under ``no_grad``) and for frame-parallel losses: a loss computed as the mean
    over a rank's own frames, passed through this, is on every rank the mean over the whole
    clip (equal shards). Differentiable as one replicated value: its backward, run on every
    rank with the same upstream gradient, gives each rank's ``x`` the gradient
    ``grad / world_size``, its share of the clip mean. (Do not use it on a data-parallel
    loss whose gradients FSDP/DDP already average.)

    Args:
        x: any floating tensor, same shape and dtype on every rank.
        group: the process group (default: the default group).

    Returns:
        tensor of ``x``'s shape and dtype.
    """
    return all_reduce_sum(x, group) / group_size(group)


def _exchange(x: torch.Tensor, group, out_splits=None, in_splits=None) -> torch.Tensor:
    x = x.contiguous()
    rows = x.shape[0] if out_splits is None else sum(out_splits)
    out = x.new_empty((rows,) + tuple(x.shape[1:]))
    dist.all_to_all_single(out, x, output_split_sizes=out_splits, input_split_sizes=in_splits,
                           group=group)
    return out


class _AllToAll(torch.autograd.Function):
    """Equal-split all-to-all over dim 0 of ``x (W, ...)``: block ``j`` of rank ``i``'s output
    is block ``i`` of rank ``j``'s input.

    The map only permutes blocks between ranks, and applying it to the gradient sends every
    block's gradient back where the block came from: it is its own adjoint.
    """

    @staticmethod
    def forward(ctx, x, group):
        ctx.group = group
        return _exchange(x, group)

    @staticmethod
    def backward(ctx, grad):
        return _exchange(grad, ctx.group), None


def all_to_all(x: torch.Tensor, group: dist.ProcessGroup | None = None) -> torch.Tensor:
    """Differentiable equal-split all-to-all over dim 0.

    Args:
        x: ``(W, ...)`` with ``W`` the group size; block ``x[j]`` goes to rank ``j``.
        group: the process group.

    Returns:
        ``(W, ...)``: block ``j`` is what rank ``j`` sent to this rank; dtype of ``x``.
    """
    W = group_size(group)
    if x.dim() < 1 or x.shape[0] != W:
        raise ValueError(f"x must have shape (W, ...) with W = group size {W}, got "
                         f"{tuple(x.shape)}")
    if W == 1:
        return x
    return _AllToAll.apply(x, group)


class _AllGather(torch.autograd.Function):
    """``y = cat_r x_r`` (dim 0) on every rank, ``x_r (n, ...)`` the same shape everywhere.

    Every rank's ``y`` depends on every ``x_r``, so the adjoint sums the gradients of rank
    ``r``'s block over all ranks: a reduce-scatter (sum) of the gradients.
    """

    @staticmethod
    def forward(ctx, x, group):
        ctx.group = group
        x = x.contiguous()
        out = x.new_empty((group_size(group) * x.shape[0],) + tuple(x.shape[1:]))
        _all_gather_single(out, x, group=group)
        return out

    @staticmethod
    def backward(ctx, grad):
        grad = grad.contiguous()
        out = grad.new_empty((grad.shape[0] // group_size(ctx.group),) + tuple(grad.shape[1:]))
        _reduce_scatter_single(out, grad, op=dist.ReduceOp.SUM, group=ctx.group)
        return out, None


def all_gather(x: torch.Tensor, group: dist.ProcessGroup | None = None) -> torch.Tensor:
    """Differentiable all-gather over dim 0: ``(n, ...)`` per rank -> ``(W * n, ...)``, rank
    ``r``'s rows at ``[r * n, (r + 1) * n)``; gradients of a rank's rows, from every rank,
    are summed back on that rank."""
    if group_size(group) == 1:
        return x
    return _AllGather.apply(x, group)


def _halo_splits(rank: int, W: int, halo: int) -> list[int]:
    """Rows exchanged with each rank: ``halo`` with each neighbour, none with the others."""
    return [halo if abs(j - rank) == 1 else 0 for j in range(W)]


def _to_neighbours(first: torch.Tensor, last: torch.Tensor, rank: int, W: int) -> torch.Tensor:
    """The all-to-all send buffer in rank order: ``first`` for rank - 1, ``last`` for
    rank + 1 (a neighbour past the clip's ends gets nothing)."""
    parts = []
    if rank > 0:
        parts.append(first)
    if rank < W - 1:
        parts.append(last)
    return torch.cat(parts)


class _HaloExchange(torch.autograd.Function):
    """``x (T_local, ...)`` -> ``(T_local + 2 halo, ...)``: the previous rank's last ``halo``
    frames, ``x``, the next rank's first ``halo`` frames (zeros past the clip's ends).

    Forward sends ``x[:halo]`` to rank ``r - 1`` and ``x[-halo:]`` to ``r + 1`` in one
    all-to-all. Backward is the reverse exchange: the gradient of the left halo goes back to
    ``r - 1`` (its last frames), that of the right halo to ``r + 1`` (its first frames), and
    each rank adds what it receives to its own boundary frames' gradient.
    """

    @staticmethod
    def forward(ctx, x, halo, group):
        W, r = group_size(group), group_rank(group)
        ctx.halo, ctx.group, ctx.rank, ctx.W = halo, group, r, W
        recv = _exchange(_to_neighbours(x[:halo], x[-halo:], r, W), group,
                         _halo_splits(r, W, halo), _halo_splits(r, W, halo))
        zeros = x.new_zeros((halo,) + tuple(x.shape[1:]))
        left = recv[:halo] if r > 0 else zeros
        right = recv[-halo:] if r < W - 1 else zeros
        return torch.cat([left, x, right])

    @staticmethod
    def backward(ctx, grad):
        halo, r, W = ctx.halo, ctx.rank, ctx.W
        recv = _exchange(_to_neighbours(grad[:halo], grad[-halo:], r, W), ctx.group,
                         _halo_splits(r, W, halo), _halo_splits(r, W, halo))
        g = grad[halo:grad.shape[0] - halo].clone()
        if r > 0:
            g[:halo] += recv[:halo]
        if r < W - 1:
            g[-halo:] += recv[-halo:]
        return g, None, None


def halo_exchange(x: torch.Tensor, halo: int, *, dim: int = 0,
                  group: dist.ProcessGroup | None = None) -> torch.Tensor:
    """Extend a rank's frames by ``halo`` frames of each neighbouring rank (differentiable).

    What a convolution over time with reach ``halo`` (e.g. a temporal kernel of
    ``2 halo + 1`` with zero padding) needs to give, on the rank's own frames, the values of
    the unsharded clip: zeros stand for frames before the first or after the last (the
    convolution's zero padding).

    Args:
        x: frame-sharded tensor with the rank's ``T_local`` frames on ``dim``; every rank of
            ``group`` holds the same shape, ``1 <= halo <= T_local``.
        halo: frames taken from each side, an int ``>= 1``.
        dim: the frame dim.
        group: the frame group.

    Returns:
        ``x`` with ``T_local + 2 halo`` frames on ``dim``, dtype and device of ``x``.
    """
    if not isinstance(halo, int) or isinstance(halo, bool) or halo < 1:
        raise ValueError(f"halo must be an int >= 1, got {halo!r}")
    dim = dim % x.dim()
    if halo > x.shape[dim]:
        raise ValueError(f"halo={halo} exceeds the {x.shape[dim]} local frames on dim {dim}")
    moved = x.movedim(dim, 0)
    if group_size(group) == 1:
        zeros = moved.new_zeros((halo,) + tuple(moved.shape[1:]))
        out = torch.cat([zeros, moved, zeros])
    else:
        out = _HaloExchange.apply(moved, halo, group)
    return out.movedim(0, dim)
