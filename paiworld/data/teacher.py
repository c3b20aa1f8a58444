"""Frozen 3D teachers for Latent 3D-REPA, and an offline one built from rendered geometry.

The ``Teacher`` interface
-------------------------
A teacher is any callable

    teacher(images, *, depth=None, K=None, R=None, t=None) -> features

- ``images``: ``(B, V, 3, T, H, W)`` float RGB in ``[0, 1]`` (the clip layout of
  ``paiworld.data``);
- ``depth``: ``(B, V, T, H, W)`` camera-frame ``z`` (0 where there is none), or None;
- ``K``, ``R``: ``(B, T, V, 3, 3)``, ``t``: ``(B, T, V, 3)``: OpenCV world-to-camera cameras,
  ``K`` in pixels of the ``(H, W)`` images, or None;
- returns ``(B, V, T', h', w', C)`` float features, computed without gradient, with
  an attribute ``feature_dim = C``. ``T'``, ``h'``, ``w'`` are the teacher's own grid; they need
  not match the DiT's tokens, since ``paiworld.nn.align_teacher_features`` (called inside
  ``paiworld.nn.Latent3DREPA``) resizes them to the token grid.

A teacher may ignore the geometry arguments (a network teacher sees only pixels), which is
why they are keywords with defaults.

``GeometryTeacher`` (offline, no download) returns features of the rendered geometry: for
each pixel with a depth, the world point ``X = R^T (z K^-1 [u + 0.5, v + 0.5, 1] - t)``
encoded as Fourier features ``sin / cos(2^k pi X / extent)``, ``k < num_frequencies``, plus
the unit surface normal (from the cross product of the point map's image gradients, turned
towards the camera), average-pooled over ``patch_size x patch_size`` pixels (pixels without
depth are left out of the average; a patch with none gets zeros). Before pooling, a surface
point has the same feature in every view and frame: the cross-view, 3D-consistent structure
that Latent 3D-REPA distils. It is deterministic and has no parameters.

Plugging in Depth Anything 3
----------------------------
DA3 weights plug into the same interface unchanged: wrap the model in a callable that takes
``images (B, V, 3, T, H, W)``, folds frames into the batch and passes the views of a frame
as DA3's multi-view input (``(B*T, V, 3, H, W)``, ImageNet-normalised and resized to a multiple
of the ViT patch, 14 px), takes the backbone's token features of the chosen layer
(``(B*T, V, h'*w', C)``), and returns them reshaped to ``(B, V, T, h', w', C)`` under
``torch.no_grad()``, with ``feature_dim = C``. Use it wherever a ``Teacher`` is called: the
demo (``paiworld.demo``) calls its teacher once per clip as
``teacher(rgb, depth=depth, K=K, R=R, t=t)`` and hands the features to ``Latent3DREPA``, so
putting the DA3 wrapper in place of ``GeometryTeacher`` changes nothing else (the
alignment to the token grid happens inside ``Latent3DREPA``).
"""
from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import torch
import torch.nn.functional as F

from .consistency import backproject

__all__ = ["Teacher", "GeometryTeacher"]


@runtime_checkable
class Teacher(Protocol):
    """A frozen feature extractor: ``images (B, V, 3, T, H, W)`` (+ optional depth and
    cameras) -> features ``(B, V, T', h', w', feature_dim)``; see the module docstring."""

    feature_dim: int

    def __call__(self, images: torch.Tensor, *, depth: torch.Tensor | None = None,
                 K: torch.Tensor | None = None, R: torch.Tensor | None = None,
                 t: torch.Tensor | None = None) -> torch.Tensor: ...


class GeometryTeacher:
    """Fourier features of world points plus surface normals from depth and cameras.

    Args:
        patch_size: pooling factor: ``(H, W)`` images give ``(H/p, W/p)`` features.
        num_frequencies: octaves ``F`` of the Fourier encoding; ``feature_dim = 6 F + 3``.
        extent: metres that the slowest octave maps to half a period (``pi``).
    """

    def __init__(self, patch_size: int = 4, num_frequencies: int = 6, extent: float = 1.0):
        for name, value in (("patch_size", patch_size), ("num_frequencies", num_frequencies)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if not (isinstance(extent, (int, float)) and math.isfinite(extent) and extent > 0):
            raise ValueError(f"extent must be a positive finite number, got {extent!r}")
        self.patch_size = patch_size
        self.num_frequencies = num_frequencies
        self.extent = float(extent)
        self.feature_dim = 6 * num_frequencies + 3

    def __repr__(self) -> str:
        return (f"GeometryTeacher(patch_size={self.patch_size}, "
                f"num_frequencies={self.num_frequencies}, extent={self.extent})")

    @torch.no_grad()
    def __call__(self, images: torch.Tensor, *, depth: torch.Tensor | None = None,
                 K: torch.Tensor | None = None, R: torch.Tensor | None = None,
                 t: torch.Tensor | None = None) -> torch.Tensor:
        """Features ``(B, V, T, H/p, W/p, 6 F + 3)`` float32 (``images`` only give the shape:
        this teacher needs ``depth``, ``K``, ``R``, ``t``)."""
        if depth is None or K is None or R is None or t is None:
            raise ValueError("GeometryTeacher needs depth, K, R and t (it encodes geometry)")
        if images.dim() != 6 or images.shape[2] != 3:
            raise ValueError(f"images must have shape (B, V, 3, T, H, W), got "
                             f"{tuple(images.shape)}")
        B, V, _, T, H, W = images.shape
        if tuple(depth.shape) != (B, V, T, H, W):
            raise ValueError(f"depth must have shape (B, V, T, H, W) = {(B, V, T, H, W)}, "
                             f"got {tuple(depth.shape)}")
        for name, x, tail in (("K", K, (3, 3)), ("R", R, (3, 3)), ("t", t, (3,))):
            if tuple(x.shape) != (B, T, V, *tail):
                raise ValueError(f"{name} must have shape {(B, T, V, *tail)}, got "
                                 f"{tuple(x.shape)}")
        p = self.patch_size
        if H % p or W % p:
            raise ValueError(f"image size {(H, W)} must be divisible by patch_size={p}")
        depth = depth.float()
        K, R, t = (x.float().transpose(1, 2) for x in (K, R, t))  # (B, V, T, ...)
        X = backproject(depth, K, R, t)  # (B, V, T, H, W, 3)
        valid = (depth > 0).unsqueeze(-1).float()

        freqs = (2.0 ** torch.arange(self.num_frequencies, dtype=torch.float32,
                                     device=X.device)) * (math.pi / self.extent)
        angles = (X.unsqueeze(-1) * freqs).flatten(-2)  # (..., 3F)
        fourier = torch.cat([angles.sin(), angles.cos()], dim=-1)

        dx = torch.gradient(X, dim=4)[0]
        dy = torch.gradient(X, dim=3)[0]
        normal = F.normalize(torch.linalg.cross(dx, dy, dim=-1), dim=-1)
        centre = -(t.unsqueeze(-2) @ R).squeeze(-2)[..., None, None, :]  # (B, V, T, 1, 1, 3)
        towards = ((centre - X) * normal).sum(-1, keepdim=True)
        normal = torch.where(towards < 0, -normal, normal)

        feats = torch.cat([fourier, normal], dim=-1) * valid
        C = feats.shape[-1]
        pooled = F.avg_pool2d(feats.reshape(B * V * T, H, W, C).permute(0, 3, 1, 2), p)
        weight = F.avg_pool2d(valid.reshape(B * V * T, 1, H, W), p)
        pooled = pooled / weight.clamp_min(1e-6)
        return pooled.permute(0, 2, 3, 1).reshape(B, V, T, H // p, W // p, C)
