"""Reference anchor-sampled relation loss (Latent 3D-REPA).

``S(f)[g, i, a] = <f_i, f_{anchors[g, a]}> / (max(|f_i|, eps) max(|f_anchor|, eps))``,
``eps = 1e-12``; ``loss = mean_{g,i,a} smooth_l1(S(f_model) - S(f_teacher), beta)``.
The teacher is a constant. Materialises the ``(G, M, K)`` relation matrices.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from paiworld._dtypes import compute_dtype

__all__ = ["relation_loss", "latent_3d_repa_loss", "repa_groups", "draw_anchors", "NORM_EPS"]

NORM_EPS = 1e-12


def _relation(f: torch.Tensor, anchors: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    fn = F.normalize(f.to(dtype), dim=-1, eps=NORM_EPS)
    an = torch.gather(fn, 1, anchors.unsqueeze(-1).expand(-1, -1, fn.shape[-1]))
    return fn @ an.transpose(1, 2)


def relation_loss(
    f_model: torch.Tensor,
    f_teacher: torch.Tensor,
    anchors: torch.Tensor,
    *,
    beta: float = 1.0,
) -> torch.Tensor:
    """Cosine-relation distillation loss against anchor tokens.

    Args:
        f_model: ``(G, M, C1)`` float16/bfloat16/float32/float64 (gets the gradient).
        f_teacher: ``(G, M, C2)`` same dtypes, constant.
        anchors: ``(G, K)`` int64 in ``[0, M)``.
        beta: SmoothL1 threshold (``0`` gives L1).

    Returns:
        0-d loss, float32 (float64 when ``f_model`` is float64).
    """
    dtype = compute_dtype(f_model.dtype)
    s_model = _relation(f_model, anchors, dtype)
    s_teacher = _relation(f_teacher.detach(), anchors, dtype)
    return F.smooth_l1_loss(s_model, s_teacher, beta=beta)


def draw_anchors(
    num_groups: int,
    group_size: int,
    num_anchors: int,
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """``(num_groups, min(num_anchors, group_size))`` int64 anchors, uniform without replacement.

    Each group's anchors are the top-k of iid uniforms drawn from ``generator`` (on the
    generator's device, then moved to ``device``), so a seeded generator reproduces them.
    """
    k = min(num_anchors, group_size)
    gen_device = generator.device if generator is not None else device
    scores = torch.rand(num_groups, group_size, generator=generator, device=gen_device)
    return torch.topk(scores, k, dim=1).indices.to(device)


def repa_groups(
    f_model: torch.Tensor,
    f_teacher: torch.Tensor,
    *,
    num_frames: int,
    spatial_anchors: int,
    temporal_anchors: int,
    generator: torch.Generator | None = None,
):
    """The two relation-loss problems of Latent 3D-REPA, as ``(f_model, f_teacher, anchors)``
    triples: ``spatial`` groups of one frame each (``(B*T, N, C)`` views of the inputs, anchors
    ``(B*T, min(spatial_anchors, N))``), then ``temporal`` groups of one clip each (the inputs
    themselves, anchors ``(B, min(temporal_anchors, T*N))``). The anchors are drawn in that
    order from ``generator``.

    Args:
        f_model: ``(B, T*N, C1)``, frames contiguous. f_teacher: ``(B, T*N, C2)``.
        num_frames: ``T``. spatial_anchors, temporal_anchors: anchors per group.
        generator: draws the anchors.

    Returns:
        ``(spatial, temporal)``, each ``(f_model, f_teacher, anchors int64)``.
    """
    B, TN, C1 = f_model.shape
    N = TN // num_frames
    device = f_model.device
    a_s = draw_anchors(B * num_frames, N, spatial_anchors, generator=generator, device=device)
    a_t = draw_anchors(B, TN, temporal_anchors, generator=generator, device=device)
    spatial = (f_model.reshape(B * num_frames, N, C1),
               f_teacher.reshape(B * num_frames, N, f_teacher.shape[-1]), a_s)
    return spatial, (f_model, f_teacher, a_t)


def latent_3d_repa_loss(
    f_model: torch.Tensor,
    f_teacher: torch.Tensor,
    *,
    num_frames: int,
    spatial_anchors: int = 256,
    temporal_anchors: int = 1024,
    beta: float = 1.0,
    generator: torch.Generator | None = None,
):
    """Latent 3D-REPA: spatial (per frame) plus temporal (whole clip) relation loss.

    Args:
        f_model: ``(B, T*N, C1)`` projected DiT features, frames contiguous.
        f_teacher: ``(B, T*N, C2)`` frozen teacher features on the same token grid.
        num_frames: ``T``.
        spatial_anchors / temporal_anchors: anchors per group (clamped to the group size).
        generator: draws the anchors, spatial groups first, then the temporal ones.

    Returns:
        ``(loss, {"spatial": l_s, "temporal": l_t})`` with ``loss = l_s + l_t``; NaN for an
        empty batch (means over no entries).
    """
    spatial, temporal = repa_groups(f_model, f_teacher, num_frames=num_frames,
                                    spatial_anchors=spatial_anchors,
                                    temporal_anchors=temporal_anchors, generator=generator)
    l_s = relation_loss(*spatial, beta=beta)
    l_t = relation_loss(*temporal, beta=beta)
    return l_s + l_t, {"spatial": l_s, "temporal": l_t}
