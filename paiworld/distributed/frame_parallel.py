"""Frame (context) parallelism of ``paiworld.nn.MultiViewDiT``.

A clip's ``T`` frames are sharded over the ranks of a frame group in contiguous blocks
(``shard_frames``, ``frame_range``). Everything in the DiT works per frame (patch embedding,
spatial-concat and cross-view attention, MLPs) except per-view temporal attention, which sees
the whole clip: it runs Ulysses-style, an all-to-all over heads taking each rank from (its
frames, all heads) to (all frames, ``H / W`` heads), the unchanged attention core on the whole
sequence, and the reverse all-to-all back. The 3D RoPE is applied before the exchange with the
global frame index (``frame_offset``), so positions match the unsharded model.
"""
from __future__ import annotations

import copy
import functools
from typing import Callable

import torch
import torch.distributed as dist
from torch import nn
from torch.distributed.tensor import DTensor

from paiworld.nn import MultiViewDiT, TemporalAttention

from .collectives import all_gather, all_to_all, group_rank, group_size

__all__ = ["frame_range", "shard_frames", "gather_frames", "ulysses_attention", "UlyssesAttend",
           "make_frame_parallel", "sum_gradients"]


def frame_range(num_frames: int, group: dist.ProcessGroup | None = None) -> tuple[int, int]:
    """``(start, stop)``: the global frames ``start .. stop-1`` this rank holds.

    Args:
        num_frames: ``T`` of the whole clip, a multiple of the group size.
        group: the frame group.
    """
    if not isinstance(num_frames, int) or isinstance(num_frames, bool) or num_frames < 1:
        raise ValueError(f"num_frames must be a positive int, got {num_frames!r}")
    W = group_size(group)
    if num_frames % W != 0:
        raise ValueError(f"num_frames={num_frames} must be a multiple of the frame group's "
                         f"{W} ranks (equal contiguous shards)")
    per_rank = num_frames // W
    start = group_rank(group) * per_rank
    return start, start + per_rank


def shard_frames(x: torch.Tensor, dim: int, group: dist.ProcessGroup | None = None, *,
                 num_frames: int | None = None) -> torch.Tensor:
    """This rank's contiguous block of frames of ``x`` (a view, no copy).

    Args:
        x: a tensor of the whole clip, e.g. a latent ``(B, V, C, T, h, w)`` (``dim=3``) or
            features ``(B, T*N, C)`` (``dim=1, num_frames=T``).
        dim: the dim holding the frames.
        group: the frame group.
        num_frames: ``T`` when ``dim`` packs ``T`` frames of ``x.shape[dim] / T`` entries
            each (frames contiguous); default: ``dim`` is the frame dim itself.

    Returns:
        ``x.narrow(dim, ...)`` with ``x.shape[dim] / W`` entries.
    """
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"x must be a torch.Tensor, got {type(x).__name__}")
    if not isinstance(dim, int) or not -x.dim() <= dim < x.dim():
        raise ValueError(f"dim must be an int in [-{x.dim()}, {x.dim()}), got {dim!r}")
    size = x.shape[dim]
    T = size if num_frames is None else num_frames
    if not isinstance(T, int) or T < 1 or size % T != 0:
        raise ValueError(f"x.shape[{dim}]={size} must hold num_frames={T} equal frames")
    per_frame = size // T
    start, stop = frame_range(T, group)
    return x.narrow(dim, start * per_frame, (stop - start) * per_frame)


def gather_frames(x: torch.Tensor, dim: int,
                  group: dist.ProcessGroup | None = None) -> torch.Tensor:
    """The whole clip from every rank's block of frames: the inverse of ``shard_frames``
    (all-gather, differentiable; every rank gets the clip).

    Args:
        x: this rank's frames on ``dim`` (e.g. a velocity ``(B, V, C, T_local, h, w)``,
            ``dim=3``, or features ``(B, T_local*N, C)``, ``dim=1``), the same shape on
            every rank.
        dim: the frame dim.
        group: the frame group.

    Returns:
        ``x`` with ``W`` times as many entries on ``dim``, in rank (= frame) order.
    """
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"x must be a torch.Tensor, got {type(x).__name__}")
    if not isinstance(dim, int) or not -x.dim() <= dim < x.dim():
        raise ValueError(f"dim must be an int in [-{x.dim()}, {x.dim()}), got {dim!r}")
    return all_gather(x.movedim(dim, 0), group).movedim(0, dim)


def _heads_for_all_frames(qkv: torch.Tensor, group) -> torch.Tensor:
    """``(P, N, S_local, H, D)`` -> ``(P, N, W * S_local, H / W, D)``: rank ``j`` gets heads
    ``[j H/W, (j+1) H/W)`` of every rank's frames, in rank (= frame) order."""
    P, N, S, H, D = qkv.shape
    W = group_size(group)
    blocks = qkv.reshape(P, N, S, W, H // W, D).permute(3, 0, 1, 2, 4, 5)
    recv = all_to_all(blocks, group)                      # recv[j]: rank j's frames
    return recv.permute(1, 2, 0, 3, 4, 5).reshape(P, N, W * S, H // W, D)


def _frames_for_all_heads(y: torch.Tensor, group) -> torch.Tensor:
    """The inverse of ``_heads_for_all_frames`` on ``(N, W * S_local, H / W, D)`` ->
    ``(N, S_local, H, D)``."""
    N, WS, Hl, D = y.shape
    W = group_size(group)
    blocks = y.reshape(N, W, WS // W, Hl, D).permute(1, 0, 2, 3, 4)
    recv = all_to_all(blocks, group)                      # recv[j]: rank j's heads
    return recv.permute(1, 2, 0, 3, 4).reshape(N, WS // W, W * Hl, D)


def ulysses_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                      attend: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor],
                      *, group: dist.ProcessGroup | None = None) -> torch.Tensor:
    """Full attention over a frame-sharded sequence by all-to-all over heads (Ulysses).

    ``q, k, v`` hold this rank's ``S_local`` tokens (its frames, frame-major) of every
    sequence; one all-to-all (q, k, v packed) gives each rank all ``W * S_local`` tokens of
    ``H / W`` heads, ``attend`` runs on them, and the reverse all-to-all returns this rank's
    tokens of all heads. Attention is per head, so this equals ``attend`` on the unsharded
    sequence; backward runs the two exchanges in reverse.

    Args:
        q, k, v: ``(N, S_local, H, D)``, same shape and dtype; ``S_local`` equal on every rank,
            ``H`` a multiple of the group size. Positional rotations must already be applied
            with global positions.
        attend: ``attend(q, k, v) -> out`` on ``(N, S, H', D)`` (e.g. the original
            ``TemporalAttention.attend``).
        group: the frame group (rank order = frame order).

    Returns:
        ``(N, S_local, H, D)``, dtype of ``attend``'s output.
    """
    if q.shape != k.shape or q.shape != v.shape or q.dim() != 4:
        raise ValueError(f"q, k, v must share one (N, S, H, D) shape, got {tuple(q.shape)}, "
                         f"{tuple(k.shape)}, {tuple(v.shape)}")
    if k.dtype != q.dtype or v.dtype != q.dtype:
        raise TypeError(f"q, k, v must share one dtype, got {q.dtype}, {k.dtype}, {v.dtype}")
    W = group_size(group)
    H = q.shape[2]
    if H % W != 0:
        raise ValueError(f"Ulysses attention needs num_heads % world_size == 0, got "
                         f"num_heads={H} over {W} ranks")
    if W == 1:
        return attend(q, k, v)
    qh, kh, vh = _heads_for_all_frames(torch.stack([q, k, v]), group).unbind(0)
    return _frames_for_all_heads(attend(qh, kh, vh), group)


class UlyssesAttend:
    """The frame-parallel replacement of a ``TemporalAttention``'s ``attend``:
    ``ulysses_attention`` around the layer's own attention core.

    Args:
        attend: the layer's original ``attend`` (a bound method).
        group: the frame group.
    """

    def __init__(self, attend: Callable, group: dist.ProcessGroup | None):
        self.attend = attend
        self.group = group

    def __call__(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                 frame_tokens: int) -> torch.Tensor:
        # After the exchange each rank holds whole frames of all ranks: frame_tokens holds.
        return ulysses_attention(q, k, v, functools.partial(self.attend,
                                                            frame_tokens=frame_tokens),
                                 group=self.group)

    def __deepcopy__(self, memo):
        # A copied model (e.g. an EMA copy) gets its own bound attend but the same group: a
        # process group is a handle, not data.
        return UlyssesAttend(copy.deepcopy(self.attend, memo), self.group)

    def __repr__(self) -> str:
        return f"UlyssesAttend(world_size={group_size(self.group)})"


def _frame_offset_hook(group):
    def hook(module, args, kwargs):
        latent = args[0] if args else kwargs["latent"]
        expected = group_rank(group) * latent.shape[3]
        given = kwargs.get("frame_offset")
        if given is not None and given != expected:
            raise ValueError(f"frame_offset={given} given to a frame-parallel MultiViewDiT; "
                             f"rank {group_rank(group)} of {latent.shape[3]} local frames "
                             f"starts at frame {expected} (leave frame_offset out)")
        kwargs["frame_offset"] = expected
        return args, kwargs

    return hook


def make_frame_parallel(model: MultiViewDiT,
                        group: dist.ProcessGroup | None = None) -> MultiViewDiT:
    """Make a ``MultiViewDiT`` frame-parallel over ``group``, in place.

    Every ``TemporalAttention.attend`` becomes a ``UlyssesAttend``, and a forward pre-hook
    passes ``frame_offset = rank * T_local`` (``T_local = latent.shape[3]``), so the model is
    called exactly as before, on this rank's frames: ``model(latent (B, V, C, T_local, h, w),
    s, text, cameras.select_frames(*frame_range(T, group)), action_maps=<local frames>)``.
    Outputs (velocity, features) are this rank's frames of the unsharded model's. All ranks
    of the group must hold the same number of frames of the same clips (same ``s``, ``text``)
    and run the model together. Parameter gradients are then per-rank parts: sum them over the
    group (``sum_gradients``, or FSDP with ``gradient_divide_factor`` - see ``shard_model``).

    Args:
        model: the DiT; its ``num_heads`` must be a multiple of the group size.
        group: the frame group.

    Returns:
        ``model``.
    """
    if not isinstance(model, MultiViewDiT):
        raise TypeError(f"model must be a paiworld.nn.MultiViewDiT, got {type(model).__name__}")
    W = group_size(group)
    if model.config.num_heads % W != 0:
        raise ValueError(f"frame parallelism needs num_heads % world_size == 0, got "
                         f"num_heads={model.config.num_heads} over {W} ranks")
    layers = [m for m in model.modules() if isinstance(m, TemporalAttention)]
    if any(isinstance(m.attend, UlyssesAttend) for m in layers):
        raise ValueError("model is already frame-parallel")
    for m in layers:
        m.attend = UlyssesAttend(m.attend, group)
    model.register_forward_pre_hook(_frame_offset_hook(group), with_kwargs=True)
    return model


def sum_gradients(module: nn.Module, group: dist.ProcessGroup | None = None) -> None:
    """All-reduce (sum) every parameter gradient of ``module`` over ``group``, in place.

    For replicated (not FSDP-sharded) parameters of a frame-parallel model: each rank's
    backward gives the gradient of its frames' paths only; their sum is the unsharded
    gradient.
    """
    grads = [p.grad for p in module.parameters() if p.grad is not None]
    if any(isinstance(g, DTensor) for g in grads):
        raise TypeError("module is FSDP-sharded: FSDP reduces its gradients; pass "
                        "gradient_divide_factor to shard_model instead")
    if group_size(group) == 1:
        return
    for g in grads:
        dist.all_reduce(g, op=dist.ReduceOp.SUM, group=group)
