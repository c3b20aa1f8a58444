"""Latent 3D-REPA over a frame-sharded clip, equal to the single-process loss and gradients.

Each rank holds ``T_local = T / W`` consecutive frames of every clip. Anchors are drawn from a
generator seeded identically on every rank, exactly as ``paiworld.ops.latent_3d_repa_loss``
draws them (spatial anchors of all ``B*T`` frames, then the temporal ones), so every rank
knows every anchor.

- Spatial term (groups of one frame): each rank's frames are whole groups, so the rank
  computes the relation loss of its ``B*T_local`` groups (``ops.relation_loss``, any backend);
  the global term is the mean of the ranks' means (equal shards).
- Temporal term (one group per clip, ``T*N`` rows, ``K`` anchors): the anchors' features are
  gathered from the ranks that own them (one padded all-gather of at most ``B*K`` rows of
  ``C1 + C2`` channels; its backward returns each anchor row's gradient, summed over all
  ranks, to its owner), then each rank sums the SmoothL1 relation errors of its own rows
  against all anchors and divides by the global ``B*T*N*K``; the sum over ranks is the term.

Both terms are returned replicated (the same value on every rank) through one all-reduce
whose backward passes the gradient through, so ``loss.backward()`` on every rank gives each
rank's features exactly their single-process gradient.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn

from paiworld import ops
from paiworld.nn import Latent3DREPA, align_teacher_features
from paiworld._dtypes import compute_dtype
from paiworld.ops._validation import check_features, check_int
from paiworld.reference.relation_loss import NORM_EPS, draw_anchors

from .collectives import all_gather, all_reduce_sum, group_rank, group_size, halo_exchange
from .frame_parallel import frame_range, shard_frames

__all__ = ["anchor_relation_loss", "frame_parallel_repa_loss", "frame_parallel_repa"]


def anchor_relation_loss(f_model: torch.Tensor, f_teacher: torch.Tensor,
                         anchor_model: torch.Tensor, anchor_teacher: torch.Tensor, *,
                         beta: float = 1.0, num_rows: int | None = None) -> torch.Tensor:
    """Relation loss of rows against anchor features held in separate tensors.

    ``S(f, a)[g, i, j] = cos(f[g, i], a[g, j])`` (norms clamped at 1e-12, as
    ``paiworld.reference.relation_loss``); returns
    ``sum_{g,i,j} smooth_l1(S(f_model, anchor_model) - S(f_teacher, anchor_teacher), beta)
    / (G * num_rows * K)``: with ``num_rows`` the group's total rows, a rank holding part of
    the rows gets its share of the mean. Plain PyTorch, math in float32 (float64 for float64
    ``f_model``); materialises the ``(G, M, K)`` relations.

    Args:
        f_model: ``(G, M, C1)`` rows (get the gradient).
        f_teacher: ``(G, M, C2)`` teacher rows, constant.
        anchor_model: ``(G, K, C1)`` anchor features (get the gradient).
        anchor_teacher: ``(G, K, C2)`` teacher anchor features, constant.
        beta: SmoothL1 threshold, ``>= 0``.
        num_rows: the divisor's row count (default ``M``).

    Returns:
        0-d float32 (float64) tensor.
    """
    check_features(f_model, f_teacher, 3, "(G, M, C)")
    check_features(anchor_model, anchor_teacher, 3, "(G, K, C)")
    if anchor_model.shape[0] != f_model.shape[0] or anchor_model.shape[2] != f_model.shape[2] \
            or anchor_teacher.shape[2] != f_teacher.shape[2]:
        raise ValueError(f"anchor features {tuple(anchor_model.shape)} / "
                         f"{tuple(anchor_teacher.shape)} must have the groups and channels of "
                         f"the rows {tuple(f_model.shape)} / {tuple(f_teacher.shape)}")
    G, M, _ = f_model.shape
    num_rows = M if num_rows is None else check_int("num_rows", num_rows, 1)
    cd = compute_dtype(f_model.dtype)
    s_model = (F.normalize(f_model.to(cd), dim=-1, eps=NORM_EPS)
               @ F.normalize(anchor_model.to(cd), dim=-1, eps=NORM_EPS).transpose(1, 2))
    s_teacher = (F.normalize(f_teacher.to(cd), dim=-1, eps=NORM_EPS)
                 @ F.normalize(anchor_teacher.to(cd), dim=-1, eps=NORM_EPS).transpose(1, 2))
    total = F.smooth_l1_loss(s_model, s_teacher, beta=beta, reduction="sum")
    return total / (G * num_rows * anchor_model.shape[1])


def _gather_anchor_features(f_model, f_teacher, anchors, rows_per_rank, group):
    """Features ``(B, K, C1 + C2)`` (compute dtype) of the global ``anchors (B, K)`` (on the
    generator's device), each row sent by the rank owning it (token ``// rows_per_rank``).

    Every rank knows all anchors, so all agree on the layout without communicating: owner
    ``q``'s anchors, in ``(b, k)`` order, fill slots ``[q * m, q * m + count_q)`` of the
    gathered ``(W * m, C)`` rows, ``m`` the largest count (shorter blocks zero-padded).
    """
    W, r = group_size(group), group_rank(group)
    B, K = anchors.shape
    flat = anchors.flatten()
    owner = flat // rows_per_rank
    counts = torch.bincount(owner, minlength=W)
    m = int(counts.max())
    order = torch.argsort(owner, stable=True)
    starts = torch.cumsum(counts, 0) - counts
    pos = torch.empty_like(flat)
    pos[order] = torch.arange(flat.numel(), device=flat.device) - starts[owner[order]]
    device = f_model.device
    slot = (owner * m + pos).to(device)
    mine = (owner == r).nonzero().squeeze(1)
    b_mine = (mine // K).to(device)
    i_mine = (flat[mine] - r * rows_per_rank).to(device)
    cd = compute_dtype(f_model.dtype)
    rows = torch.cat([f_model[b_mine, i_mine].to(cd), f_teacher[b_mine, i_mine].to(cd)], -1)
    packed = torch.cat([rows, rows.new_zeros(m - rows.shape[0], rows.shape[1])])
    return all_gather(packed, group)[slot].view(B, K, -1)


def frame_parallel_repa_loss(
    f_model: torch.Tensor,
    f_teacher: torch.Tensor,
    *,
    num_frames: int,
    spatial_anchors: int = 256,
    temporal_anchors: int = 1024,
    beta: float = 1.0,
    generator: torch.Generator,
    group: dist.ProcessGroup | None = None,
    backend: str = "auto",
):
    """``paiworld.ops.latent_3d_repa_loss`` of a clip whose frames are sharded over ``group``.

    Call it on every rank with that rank's frames; the loss, its parts and (after
    ``loss.backward()`` on every rank) each rank's feature gradients equal the single-process
    ones on the whole clip with the same generator state, up to float rounding.

    Args:
        f_model: ``(B, T_local*N, C1)`` this rank's frames of the projected features (frames
            contiguous), ``T_local = num_frames / W``; float16/bfloat16/float32/float64.
        f_teacher: ``(B, T_local*N, C2)`` the teacher features of the same frames, constant.
        num_frames: ``T`` of the whole clip, a multiple of the group size.
        spatial_anchors: anchors per frame (clamped to ``N``).
        temporal_anchors: anchors per clip (clamped to ``T*N``).
        beta: SmoothL1 threshold.
        generator: a ``torch.Generator`` in the same state on every rank (e.g. seeded with
            the same seed): the anchors are drawn from it as the single-process op draws
            them, and it advances the same way.
        group: the frame group (rank order = frame order).
        backend: ``ops.relation_loss`` backend of the spatial term; the temporal term is
            plain PyTorch (``anchor_relation_loss``: it materialises this rank's
            ``(B, T_local*N, K)`` relations).

    Returns:
        ``(loss, {"spatial": l_s, "temporal": l_t})``, 0-d float32 (float64 for float64
        features), the same on every rank; ``loss = l_s + l_t``.
    """
    check_features(f_model, f_teacher, 3, "(B, T_local*N, C)")
    check_int("spatial_anchors", spatial_anchors, 1)
    check_int("temporal_anchors", temporal_anchors, 1)
    if not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator seeded the same on every rank, "
                        f"got {type(generator).__name__}")
    start, stop = frame_range(num_frames, group)
    T_local = stop - start
    B, TN_local, _ = f_model.shape
    if TN_local % T_local != 0:
        raise ValueError(f"f_model has {TN_local} tokens, not a multiple of the "
                         f"T_local={T_local} frames of this rank (num_frames={num_frames})")
    N = TN_local // T_local
    a_s = draw_anchors(B * num_frames, N, spatial_anchors, generator=generator,
                       device=generator.device)
    a_t = draw_anchors(B, num_frames * N, temporal_anchors, generator=generator,
                       device=generator.device)
    a_s = a_s.view(B, num_frames, -1)[:, start:stop].reshape(B * T_local, -1).to(f_model.device)
    l_s = ops.relation_loss(f_model.reshape(B * T_local, N, -1),
                            f_teacher.reshape(B * T_local, N, -1), a_s, beta=beta,
                            backend=backend)
    anchors = _gather_anchor_features(f_model, f_teacher, a_t, TN_local, group)
    C1 = f_model.shape[-1]
    l_t = anchor_relation_loss(f_model, f_teacher, anchors[..., :C1], anchors[..., C1:].detach(),
                               beta=beta, num_rows=num_frames * N)
    l_s, l_t = all_reduce_sum(torch.stack([l_s.to(l_t.dtype) / group_size(group), l_t]),
                              group).unbind(0)
    return l_s + l_t, {"spatial": l_s, "temporal": l_t}


def _temporal_halo(projector: nn.Module) -> int:
    """Frames each side the projector's one temporal convolution reaches."""
    reaches = []
    for m in projector.modules():
        if isinstance(m, nn.Conv3d):
            reach = (m.kernel_size[0] - 1) // 2 * m.dilation[0]
            if m.stride[0] != 1 or m.padding[0] != reach:
                raise ValueError(f"frame-parallel REPA needs temporal stride 1 and 'same' zero "
                                 f"padding in the projector, got {m}")
            if reach:
                reaches.append(reach)
    if len(reaches) > 1:
        raise ValueError("frame-parallel REPA supports one projector conv reaching across "
                         "frames (stacked ones would need the inner layers' zero padding at "
                         f"the clip's ends); got reaches {reaches}")
    return reaches[0] if reaches else 0


def frame_parallel_repa(repa: Latent3DREPA, features: torch.Tensor,
                        teacher_features: torch.Tensor, *, num_frames: int,
                        grid_hw: Sequence[int], generator: torch.Generator,
                        group: dist.ProcessGroup | None = None):
    """``Latent3DREPA.forward`` for frame-sharded DiT features (same loss and gradients).

    The projector's temporal conv needs the neighbouring frames: the features are extended by
    the conv's reach from the neighbouring ranks (``halo_exchange``; zeros at the clip's ends,
    as the conv's padding), projected, and cropped back to this rank's frames. The teacher
    features of the whole clip are aligned to the ``num_frames`` grid on every rank (the time
    resize mixes frames) and this rank's frames kept. Then ``frame_parallel_repa_loss`` with
    ``repa``'s anchors, ``beta`` and backend.

    Under FSDP the projector must be its own FSDP unit (``shard_model`` makes it one), since
    it is called directly.

    Args:
        repa: the ``paiworld.nn.Latent3DREPA`` module, identical on every rank.
        features: ``(B, T_local*N, model_dim)`` this rank's DiT features (a frame-parallel
            ``MultiViewDiT`` with ``return_features=True``).
        teacher_features: ``(B, V, T', h', w', C_t)`` frozen teacher features of the whole
            clip (the same on every rank).
        num_frames: ``T`` of the whole clip.
        grid_hw: ``(h, w)`` token grid.
        generator: seeded the same on every rank (see ``frame_parallel_repa_loss``).
        group: the frame group.

    Returns:
        ``(repa.weight * (spatial + temporal), {"spatial": l_s, "temporal": l_t})``, the same
        on every rank.
    """
    if not isinstance(repa, Latent3DREPA):
        raise TypeError(f"repa must be a paiworld.nn.Latent3DREPA, got {type(repa).__name__}")
    if not isinstance(teacher_features, torch.Tensor) or teacher_features.dim() != 6:
        raise ValueError("teacher_features must have shape (B, V, T', h', w', C)")
    start, stop = frame_range(num_frames, group)
    T_local = stop - start
    if not isinstance(features, torch.Tensor):
        raise TypeError(f"features must be a torch.Tensor, got {type(features).__name__}")
    if features.dim() != 3 or features.shape[1] % T_local != 0:
        raise ValueError(f"features must have shape (B, T_local*N, C) with T_local={T_local}, "
                         f"got {tuple(features.shape)}")
    with torch.no_grad():
        teacher = align_teacher_features(teacher_features.detach(), num_frames, grid_hw)
    teacher = shard_frames(teacher, 1, group, num_frames=num_frames)
    B, TN_local, C = features.shape
    halo = _temporal_halo(repa.projector)
    if halo:
        frames = halo_exchange(features.reshape(B, T_local, -1, C), halo, dim=1, group=group)
        projected = repa.projector(frames.reshape(B, -1, C), num_frames=T_local + 2 * halo,
                                   grid_hw=grid_hw)
        projected = projected.reshape(B, T_local + 2 * halo, TN_local // T_local, -1)
        projected = projected[:, halo:halo + T_local].reshape(B, TN_local, -1)
    else:
        projected = repa.projector(features, num_frames=T_local, grid_hw=grid_hw)
    loss, parts = frame_parallel_repa_loss(projected, teacher, num_frames=num_frames,
                                           spatial_anchors=repa.spatial_anchors,
                                           temporal_anchors=repa.temporal_anchors,
                                           beta=repa.beta, generator=generator, group=group,
                                           backend=repa.backend)
    return repa.weight * loss, parts
