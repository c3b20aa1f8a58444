"""The sample scores of a run, per view and averaged over the generated views: cross-view
consistency of each generated view with the other views and with the context view (depth
warping, ``paiworld.data.pairwise_consistency``), and PSNR / SSIM against the ground truth,
all over the generated frames.
"""
from __future__ import annotations

import math

import torch

from paiworld.data import pairwise_consistency, psnr, ssim

__all__ = ["view_scores", "view_scores_of_pairs"]


def _summary(per_view: list[float]) -> dict:
    known = [x for x in per_view if not math.isnan(x)]  # a view with no counted pixels: NaN
    return {"per_view": per_view, "mean": sum(known) / len(known) if known else float("nan")}


def _pair_error(error_sum: torch.Tensor, pixels: torch.Tensor, a: int, others) -> float:
    """Mean error of view ``a`` against ``others``, both warp directions counted."""
    err = sum(float(error_sum[a, b] + error_sum[b, a]) for b in others)
    px = sum(float(pixels[a, b] + pixels[b, a]) for b in others)
    return err / px if px else float("nan")


def view_scores(images: torch.Tensor, truth: torch.Tensor, depth: torch.Tensor, K: torch.Tensor,
                R: torch.Tensor, t: torch.Tensor, *, frames, context_view: int | None) -> dict:
    """Scores of ``images`` on the generated frames and views.

    Args:
        images: ``(B, V, 3, T, H, W)`` samples (or the ground truth itself) in ``[0, 1]``.
        truth: ``(B, V, 3, T, H, W)`` the ground truth; depth ``(B, V, T, H, W)``;
            ``K, R (B, T, V, 3, 3)``, ``t (B, T, V, 3)`` its cameras.
        frames: the generated frame indices.
        context_view: the view given whole as context (not scored itself), or None.

    Returns:
        ``{"views": [scored view indices], "consistency", "context_consistency", "psnr",
        "ssim"}``, each score ``{"per_view": [one per scored view], "mean"}``;
        ``context_consistency`` is None without a context view. Consistency is the mean
        absolute photometric error of depth-warped pixel pairs (lower is better).
    """
    pairs = pairwise_consistency(images, depth, K, R, t, frames=frames)
    return view_scores_of_pairs(images, truth, pairs, frames=frames, context_view=context_view)


def view_scores_of_pairs(images: torch.Tensor, truth: torch.Tensor,
                         pairs: tuple[torch.Tensor, torch.Tensor], *, frames,
                         context_view: int | None) -> dict:
    """``view_scores`` from the ``(error_sum, pixels)`` of ``pairwise_consistency`` of the
    same images and frames (for a caller that also needs them otherwise)."""
    V = images.shape[1]
    views = [v for v in range(V) if v != context_view]
    error_sum, pixels = pairs
    f = torch.tensor(list(frames), device=images.device)
    picked = images.index_select(3, f).transpose(2, 3)  # (B, V, T', 3, H, W)
    ground = truth.index_select(3, f).transpose(2, 3)
    quality_psnr = psnr(picked, ground).mean(dim=(0, 2))
    quality_ssim = ssim(picked, ground).mean(dim=(0, 2))
    scores = {
        "views": views,
        "consistency": _summary([_pair_error(error_sum, pixels, a, [b for b in range(V) if b != a])
                                 for a in views]),
        "context_consistency": (None if context_view is None else _summary(
            [_pair_error(error_sum, pixels, a, [context_view]) for a in views])),
        "psnr": _summary([float(quality_psnr[a]) for a in views]),
        "ssim": _summary([float(quality_ssim[a]) for a in views]),
    }
    return scores
