"""Public relation-loss ops (Latent 3D-REPA): validate, pick a backend, run it."""
from __future__ import annotations

import torch

from paiworld.reference.relation_loss import repa_groups

from ._backends import check_backend, check_kernel_dtype, default_backend, get_impl
from ._validation import (
    check_anchor_range,
    check_beta,
    check_features,
    check_int,
    check_same_device,
    check_tensor,
)

__all__ = ["relation_loss", "latent_3d_repa_loss"]


def _relation_loss(f_model, f_teacher, anchors, beta, backend):
    check_backend("relation_loss", backend)
    if backend == "auto":
        backend = default_backend("relation_loss", f_model.device, f_model.dtype)
    impl = get_impl("relation_loss", backend, f_model.device)
    check_kernel_dtype("relation_loss", backend, "f_model", f_model)
    check_kernel_dtype("relation_loss", backend, "f_teacher", f_teacher)
    return impl(f_model, f_teacher, anchors, beta=float(beta))


def relation_loss(
    f_model: torch.Tensor,
    f_teacher: torch.Tensor,
    anchors: torch.Tensor,
    *,
    beta: float = 1.0,
    backend: str = "auto",
) -> torch.Tensor:
    """Anchor-sampled cosine-relation distillation loss.

    ``S(f)[g,i,a] = cos(f[g,i], f[g,anchors[g,a]])`` (norms clamped at 1e-12);
    ``loss = mean(smooth_l1(S(f_model) - S(f_teacher), beta))`` over all ``G*M*K`` entries.

    Args:
        f_model: ``(G, M, C1)`` float16/bfloat16/float32/float64; receives the gradient,
            anchor rows included.
        f_teacher: ``(G, M, C2)`` of the same dtypes, must not require grad (``C2`` may differ).
        anchors: ``(G, K)`` int64 indices in ``[0, M)``; repeats are allowed.
        beta: SmoothL1 threshold, ``>= 0`` (0 is L1).
        backend: ``"auto"``, ``"triton"``, ``"cpp"`` or ``"reference"``.

    Returns:
        0-d float32 loss (float64 for float64 ``f_model``).
    """
    check_features(f_model, f_teacher, 3, "(G, M, C)")
    check_tensor("anchors", anchors, 2, (torch.int64,), "(G, K)")
    if anchors.shape[0] != f_model.shape[0]:
        raise ValueError(f"anchors must have shape (G, K) with G={f_model.shape[0]}, "
                         f"got {tuple(anchors.shape)}")
    if anchors.shape[1] < 1:
        raise ValueError("anchors must hold at least one anchor per group (K >= 1)")
    check_same_device("f_model", f_model, anchors=anchors)
    check_beta(beta)
    check_anchor_range(anchors, f_model.shape[1])
    return _relation_loss(f_model, f_teacher, anchors, beta, backend)


def latent_3d_repa_loss(
    f_model: torch.Tensor,
    f_teacher: torch.Tensor,
    *,
    num_frames: int,
    spatial_anchors: int = 256,
    temporal_anchors: int = 1024,
    beta: float = 1.0,
    generator: torch.Generator | None = None,
    backend: str = "auto",
):
    """Latent 3D-REPA: spatial (per-frame anchors) + temporal (clip-wide anchors) relation loss.

    Args:
        f_model: ``(B, T*N, C1)`` projected DiT features, frames contiguous (token ``t*N + n``).
        f_teacher: ``(B, T*N, C2)`` frozen teacher features on the same grid.
        num_frames: ``T``; ``T*N`` must divide evenly.
        spatial_anchors: anchors per frame (clamped to ``N``).
        temporal_anchors: anchors per clip (clamped to ``T*N``).
        beta: SmoothL1 threshold.
        generator: draws the anchors (uniform, without replacement): spatial groups first,
            then temporal, so a seeded generator reproduces a step exactly.
        backend: as ``relation_loss``.

    Returns:
        ``(loss, {"spatial": l_s, "temporal": l_t})``, 0-d tensors (float32; float64 for float64
        ``f_model``), ``loss = l_s + l_t``; NaN for an empty batch (means over no entries).
        The per-frame groups are views of ``f_model`` (no copy for contiguous features).
    """
    check_features(f_model, f_teacher, 3, "(B, T*N, C)")
    check_int("num_frames", num_frames, 1)
    check_int("spatial_anchors", spatial_anchors, 1)
    check_int("temporal_anchors", temporal_anchors, 1)
    check_beta(beta)
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator, got {type(generator).__name__}")
    TN = f_model.shape[1]
    if TN % num_frames != 0:
        raise ValueError(f"f_model has {TN} tokens, not a multiple of num_frames={num_frames}")
    if TN == 0:
        raise ValueError("f_model has no tokens (T*N = 0): there is nothing to relate")
    spatial, temporal = repa_groups(f_model, f_teacher, num_frames=num_frames,
                                    spatial_anchors=spatial_anchors,
                                    temporal_anchors=temporal_anchors, generator=generator)
    l_s = _relation_loss(*spatial, beta, backend)
    l_t = _relation_loss(*temporal, beta, backend)
    return l_s + l_t, {"spatial": l_s, "temporal": l_t}
