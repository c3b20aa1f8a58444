"""Latent 3D-REPA: the 3D-conv projector g_phi, teacher-feature alignment to the token grid,
and the weighted spatial + temporal relation loss over ``ops.latent_3d_repa_loss``."""
from __future__ import annotations

import math
import numbers
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from paiworld._dtypes import compute_dtype

from paiworld import ops
from paiworld.ops._backends import check_backend
from paiworld.ops._validation import check_beta, check_int

__all__ = ["REPAProjector", "align_teacher_features", "Latent3DREPA"]


def _grid_tokens(features: torch.Tensor, num_frames: int, grid_hw: Sequence[int],
                 num_views: int | None = None) -> int:
    """Validate ``features (B, T*V*h*w, C)`` and return ``V``."""
    if not isinstance(features, torch.Tensor):
        raise TypeError(f"features must be a torch.Tensor, got {type(features).__name__}")
    if features.dim() != 3:
        raise ValueError(f"features must have shape (B, T*N, C), got {tuple(features.shape)}")
    per_view = num_frames * grid_hw[0] * grid_hw[1]
    if features.shape[1] % per_view != 0:
        raise ValueError(f"features have {features.shape[1]} tokens, not a multiple of "
                         f"T*h*w = {num_frames}*{grid_hw[0]}*{grid_hw[1]}")
    V = features.shape[1] // per_view
    if num_views is not None and V != num_views:
        raise ValueError(f"features hold {V} views of T={num_frames}, grid_hw={tuple(grid_hw)}, "
                         f"the teacher features {num_views}")
    return V


class REPAProjector(nn.Module):
    """g_phi: a lightweight 3D-conv projector of DiT features over ``(T, h, w)`` per view.

    ``Conv3d(k) -> SiLU -> Conv3d(1)`` on each view's ``(C, T, h, w)`` volume (zero padding
    at the clip's borders), mapping ``model_dim`` to ``teacher_dim`` channels.

    Args:
        model_dim: DiT feature width.
        teacher_dim: teacher feature width.
        hidden_dim: width between the convs (default ``model_dim``).
        kernel_size: odd size of the first conv's cube.
    """

    def __init__(self, model_dim: int, teacher_dim: int, *, hidden_dim: int | None = None,
                 kernel_size: int = 3):
        super().__init__()
        check_int("model_dim", model_dim, 1)
        check_int("teacher_dim", teacher_dim, 1)
        hidden = model_dim if hidden_dim is None else check_int("hidden_dim", hidden_dim, 1)
        if check_int("kernel_size", kernel_size, 1) % 2 != 1:
            raise ValueError(f"kernel_size must be odd, got {kernel_size}")
        self.model_dim = model_dim
        self.conv1 = nn.Conv3d(model_dim, hidden, kernel_size, padding=kernel_size // 2)
        self.conv2 = nn.Conv3d(hidden, teacher_dim, 1)

    def forward(self, features: torch.Tensor, *, num_frames: int,
                grid_hw: Sequence[int]) -> torch.Tensor:
        """``features (B, T*V*h*w, model_dim)`` in DiT token order ``(t, v, row, col)`` ->
        ``(B, T*V*h*w, teacher_dim)`` in the same order."""
        V = _grid_tokens(features, num_frames, grid_hw)
        if features.shape[-1] != self.model_dim:
            raise ValueError(f"features must have {self.model_dim} channels (the projector's "
                             f"model_dim), got {features.shape[-1]}")
        B, _, C = features.shape
        h, w = grid_hw
        x = features.reshape(B, num_frames, V, h, w, C).permute(0, 2, 5, 1, 3, 4)
        y = self.conv2(F.silu(self.conv1(x.reshape(B * V, C, num_frames, h, w))))
        y = y.reshape(B, V, -1, num_frames, h, w).permute(0, 3, 1, 4, 5, 2)
        return y.reshape(B, num_frames * V * h * w, -1)


def _resize_axis(x: torch.Tensor, axis: int, size: int) -> torch.Tensor:
    """Resize axis ``axis`` (2, 3 or 4) of ``x (N, C, T, h, w)``: area average when it
    shrinks, linear interpolation with aligned cell centres when it grows."""
    if x.shape[axis] == size:
        return x
    target = list(x.shape[2:])
    target[axis - 2] = size
    if size < x.shape[axis]:
        return F.interpolate(x, size=target, mode="area")
    return F.interpolate(x, size=target, mode="trilinear", align_corners=False)


def align_teacher_features(feats: torch.Tensor, num_frames: int,
                           grid_hw: Sequence[int]) -> torch.Tensor:
    """Resize teacher features to the DiT's token grid and token order.

    Each axis (time, then rows, then columns) is resized on its own: area averaging when it
    shrinks, linear interpolation of cell centres (``align_corners=False``) when it grows; an
    axis already of the target size is untouched. E.g. Depth Anything 3 features of every
    video frame ``(B, V, T', h', w', C)`` go to the ``T`` latent frames and ``(h, w)`` tokens.

    Args:
        feats: ``(B, V, T', h', w', C)`` floating point.
        num_frames: ``T``.
        grid_hw: ``(h, w)`` token grid.

    Returns:
        ``(B, T*V*h*w, C)`` in token order ``(t, v, row, col)`` (frames contiguous), dtype of
        ``feats`` (math in float32 for half inputs).
    """
    if not isinstance(feats, torch.Tensor) or not feats.is_floating_point():
        raise TypeError("feats must be a floating-point torch.Tensor")
    if feats.dim() != 6:
        raise ValueError(f"feats must have shape (B, V, T', h', w', C), got {tuple(feats.shape)}")
    if not isinstance(num_frames, int) or num_frames < 1:
        raise ValueError(f"num_frames must be a positive int, got {num_frames!r}")
    h, w = grid_hw
    B, V, Tt, ht, wt, C = feats.shape
    cd = compute_dtype(feats.dtype)
    x = feats.to(cd).permute(0, 1, 5, 2, 3, 4).reshape(B * V, C, Tt, ht, wt)
    for axis, size in ((2, num_frames), (3, h), (4, w)):
        x = _resize_axis(x, axis, size)
    x = x.reshape(B, V, C, num_frames, h, w).permute(0, 3, 1, 4, 5, 2)
    return x.reshape(B, num_frames * V * h * w, C).to(feats.dtype)


def _check_weight(weight) -> float:
    """The loss weight: a finite real ``>= 0`` (0 turns the loss off)."""
    if not isinstance(weight, numbers.Real) or isinstance(weight, bool):
        raise TypeError(f"weight must be a real number, got {type(weight).__name__}")
    if not 0 <= weight < math.inf:  # NaN fails too
        raise ValueError(f"weight must be finite and >= 0, got {weight}")
    return float(weight)


class Latent3DREPA(nn.Module):
    """Latent 3D-REPA loss ``weight * (L_spatial + L_temporal)`` of projected DiT features
    against a frozen 3D teacher.

    ``g_phi`` (``REPAProjector``) maps DiT features to the teacher width; the teacher
    features are aligned to the token grid (``align_teacher_features``) and detached, so no
    gradient reaches the teacher. The relation terms are ``ops.latent_3d_repa_loss``: spatial
    anchors per frame (all views of the frame), temporal anchors over the clip. When the
    projected features are 16-bit (bf16 autocast), the aligned teacher features are rounded to
    that dtype too, as autocast rounds the inputs of the relation matmuls in PyTorch's form:
    both sides then take the 16-bit kernels (a float32 side would put the relation loss on
    its slower float32 tiles).

    Args:
        model_dim: DiT feature width.
        teacher_dim: teacher feature width.
        spatial_anchors: anchors per frame.
        temporal_anchors: anchors per clip.
        weight: the loss weight (0.5 in PAIWorld: ``L = L_flow + 0.5 (L_s + L_t)``).
        beta: SmoothL1 threshold.
        hidden_dim: projector hidden width (default ``model_dim``).
        backend: ``ops.latent_3d_repa_loss`` backend.
    """

    def __init__(self, model_dim: int, teacher_dim: int, spatial_anchors: int = 256,
                 temporal_anchors: int = 1024, weight: float = 0.5, *, beta: float = 1.0,
                 hidden_dim: int | None = None, backend: str = "auto"):
        super().__init__()
        # The arguments of ops.latent_3d_repa_loss, checked here as that op checks them.
        self.spatial_anchors = check_int("spatial_anchors", spatial_anchors, 1)
        self.temporal_anchors = check_int("temporal_anchors", temporal_anchors, 1)
        check_beta(beta)
        check_backend("relation_loss", backend)
        self.weight = _check_weight(weight)
        self.beta = beta
        self.backend = backend
        self.projector = REPAProjector(model_dim, teacher_dim, hidden_dim=hidden_dim)

    def forward(self, features: torch.Tensor, teacher_features: torch.Tensor, *,
                num_frames: int, grid_hw: Sequence[int],
                generator: torch.Generator | None = None):
        """Compute the weighted loss.

        Args:
            features: ``(B, T*N, model_dim)`` DiT features (``MultiViewDiT`` with
                ``return_features=True``), ``N = V*h*w``.
            teacher_features: ``(B, V, T', h', w', teacher_dim)`` frozen teacher features.
            num_frames: ``T``.
            grid_hw: ``(h, w)`` token grid.
            generator: draws the anchors (see ``ops.latent_3d_repa_loss``).

        Returns:
            ``(weight * (spatial + temporal), {"spatial": l_s, "temporal": l_t})``, the parts
            unweighted, 0-d float32.
        """
        if not isinstance(teacher_features, torch.Tensor) or teacher_features.dim() != 6:
            raise ValueError("teacher_features must have shape (B, V, T', h', w', C)")
        _grid_tokens(features, num_frames, grid_hw, num_views=teacher_features.shape[1])
        with torch.no_grad():
            teacher = align_teacher_features(teacher_features.detach(), num_frames, grid_hw)
        projected = self.projector(features, num_frames=num_frames, grid_hw=grid_hw)
        if projected.dtype in (torch.float16, torch.bfloat16):
            teacher = teacher.to(projected.dtype)
        loss, parts = ops.latent_3d_repa_loss(projected, teacher, num_frames=num_frames,
                                              spatial_anchors=self.spatial_anchors,
                                              temporal_anchors=self.temporal_anchors,
                                              beta=self.beta, generator=generator,
                                              backend=self.backend)
        return self.weight * loss, parts

    def extra_repr(self) -> str:
        return (f"spatial_anchors={self.spatial_anchors}, temporal_anchors="
                f"{self.temporal_anchors}, weight={self.weight}, beta={self.beta}, "
                f"backend={self.backend!r}")
