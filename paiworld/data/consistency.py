"""Cross-view consistency by depth warping: do two views of a frame show the same 3D scene?

For an ordered pair of views ``(a, b)`` of a frame, every pixel of ``a`` with a depth is
back-projected to the world (``X = R_a^T (z K_a^-1 [u + 0.5, v + 0.5, 1]^T - t_a)``),
projected into ``b``, and ``b``'s image is sampled there bilinearly. The pixel counts when it
lands inside ``b`` (all four bilinear neighbours in the image) and is visible there: its depth
in ``b`` matches ``b``'s depth map (bilinearly interpolated inverse depth, which is exact on
planes) within a relative tolerance, which also rejects occlusion edges, where the
interpolation mixes a near and a far surface. The score is the mean absolute photometric
difference ``|I_a - warp(I_b)|`` over all counted pixels, colour channels, view pairs and
frames, in image units (``[0, 1]``): lower is better, and ground-truth renders score near 0.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

__all__ = ["backproject", "project", "smooth_surface_mask", "warp_view", "ConsistencyScore",
           "cross_view_consistency", "pairwise_consistency"]


def _pixel_grid(H: int, W: int, like: torch.Tensor) -> torch.Tensor:
    """``(H, W, 3)`` homogeneous pixel centres ``[u + 0.5, v + 0.5, 1]``."""
    v, u = torch.meshgrid(torch.arange(H, dtype=like.dtype, device=like.device) + 0.5,
                          torch.arange(W, dtype=like.dtype, device=like.device) + 0.5,
                          indexing="ij")
    return torch.stack([u, v, torch.ones_like(u)], dim=-1)


def backproject(depth: torch.Tensor, K: torch.Tensor, R: torch.Tensor,
                t: torch.Tensor) -> torch.Tensor:
    """World points of every pixel centre: ``depth (..., H, W)`` camera ``z`` with cameras
    ``K, R (..., 3, 3)``, ``t (..., 3)`` (world-to-camera) -> ``(..., H, W, 3)``."""
    H, W = depth.shape[-2:]
    pix = _pixel_grid(H, W, depth)
    rays = pix @ torch.linalg.inv(K).transpose(-1, -2).unsqueeze(-3)  # (..., H, W, 3), z = 1
    cam = rays * depth.unsqueeze(-1)
    # x_world = R^T (x_cam - t); row-vector form (x_cam - t) @ R.
    return (cam - t[..., None, None, :]) @ R.unsqueeze(-3)


def project(points: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor):
    """World points ``(..., H, W, 3)`` into a camera: ``(uv (..., H, W, 2), z (..., H, W))``
    with ``uv`` continuous pixel coordinates (pixel ``(v, u)`` has its centre at
    ``(u + 0.5, v + 0.5)``)."""
    cam = points @ R.transpose(-1, -2).unsqueeze(-3) + t[..., None, None, :]
    z = cam[..., 2]
    pix = cam @ K.transpose(-1, -2).unsqueeze(-3)
    uv = pix[..., :2] / torch.where(z.abs() > 1e-9, z, torch.full_like(z, 1e-9)).unsqueeze(-1)
    return uv, z


def smooth_surface_mask(depth: torch.Tensor, *, tol: float = 0.02) -> torch.Tensor:
    """Pixels whose neighbourhood lies on one smooth surface: ``depth (..., H, W)`` -> bool.

    On a plane, inverse depth is affine in pixel coordinates, so its second differences
    vanish; a pixel is smooth when it has a depth, its 4 neighbours too, and the second
    difference of inverse depth along rows and columns stays within ``tol`` times its own
    inverse depth (image borders are checked along the in-image direction only). This drops
    silhouette pixels, whose anti-aliased colour mixes two surfaces.
    """
    valid = depth > 0
    inv = torch.where(valid, 1.0 / depth.clamp_min(1e-9), torch.zeros_like(depth))
    ok = valid.clone()
    for dim in (-1, -2):
        n = inv.shape[dim]
        if n < 3:
            continue
        mid = inv.narrow(dim, 1, n - 2)
        second = inv.narrow(dim, 0, n - 2) - 2 * mid + inv.narrow(dim, 2, n - 2)
        neighbours = valid.narrow(dim, 0, n - 2) & valid.narrow(dim, 2, n - 2)
        inner = ok.narrow(dim, 1, n - 2)
        inner &= neighbours & (second.abs() <= tol * mid)
    return ok


def warp_view(image_b: torch.Tensor, depth_a: torch.Tensor, depth_b: torch.Tensor,
              cam_a: tuple, cam_b: tuple, *, depth_tol: float = 0.02):
    """View ``b``'s image resampled at the pixels of view ``a`` (backward warp by ``a``'s depth).

    Args:
        image_b: ``(N, C, H, W)`` float image of view ``b``.
        depth_a, depth_b: ``(N, H, W)`` camera-frame ``z`` of views ``a`` and ``b`` (0: none).
        cam_a, cam_b: ``(K (N, 3, 3), R (N, 3, 3), t (N, 3))`` of views ``a`` and ``b``.
        depth_tol: relative depth tolerance of the visibility test.

    Returns:
        ``(warped (N, C, H, W), mask (N, H, W) bool)``: ``mask`` marks pixels of ``a`` that
        have a depth, land inside ``b`` and are visible there (``warped`` is 0 elsewhere).
    """
    H, W = depth_a.shape[-2:]
    X = backproject(depth_a, *cam_a)
    uv, z = project(X, *cam_b)
    u, v = uv[..., 0], uv[..., 1]
    inside = (u >= 0.5) & (u <= W - 0.5) & (v >= 0.5) & (v <= H - 0.5)
    grid = torch.stack([2 * u / W - 1, 2 * v / H - 1], dim=-1)
    warped = F.grid_sample(image_b, grid, mode="bilinear", padding_mode="border",
                           align_corners=False)
    inv_b = torch.where(depth_b > 0, 1.0 / depth_b.clamp_min(1e-9), torch.zeros_like(depth_b))
    inv_at = F.grid_sample(inv_b.unsqueeze(1), grid, mode="bilinear", padding_mode="border",
                           align_corners=False).squeeze(1)
    has_b = F.grid_sample((depth_b > 0).to(depth_b.dtype).unsqueeze(1), grid, mode="bilinear",
                          padding_mode="border", align_corners=False).squeeze(1) > 1 - 1e-6
    smooth_b = F.grid_sample(smooth_surface_mask(depth_b, tol=depth_tol).to(depth_b.dtype)
                             .unsqueeze(1), grid, mode="bilinear", padding_mode="border",
                             align_corners=False).squeeze(1) > 1 - 1e-6
    visible = has_b & smooth_b & ((inv_at * z - 1).abs() <= depth_tol)
    mask = smooth_surface_mask(depth_a, tol=depth_tol) & (z > 0) & inside & visible
    return warped * mask.unsqueeze(1).to(warped.dtype), mask


class ConsistencyScore(NamedTuple):
    """``error``: mean abs photometric error over counted pixels (lower is better);
    ``coverage``: fraction of (pair, frame, pixel) triples that were counted."""

    error: float
    coverage: float

    @classmethod
    def from_pairs(cls, error_sum: torch.Tensor, pixels: torch.Tensor,
                   compared: int) -> "ConsistencyScore":
        """The score over all pairs of ``pairwise_consistency``'s ``(error_sum, pixels)``;
        ``compared``: the (pair, frame, pixel) triples there were, ``V (V-1) T' B H W``."""
        total_px = float(pixels.sum())
        error = float(error_sum.sum() / total_px) if total_px else float("nan")
        return cls(error=error, coverage=total_px / compared)


def _check_scored(rgb, depth, K, R, t, frames, depth_tol) -> list[int]:
    """The frames to score, after the shape and argument checks of ``cross_view_consistency``."""
    if rgb.dim() != 6 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must have shape (B, V, 3, T, H, W), got {tuple(rgb.shape)}")
    B, V, _, T, H, W = rgb.shape
    if tuple(depth.shape) != (B, V, T, H, W):
        raise ValueError(f"depth must have shape (B, V, T, H, W) = {(B, V, T, H, W)}, got "
                         f"{tuple(depth.shape)}")
    for name, x, tail in (("K", K, (3, 3)), ("R", R, (3, 3)), ("t", t, (3,))):
        if tuple(x.shape) != (B, T, V, *tail):
            raise ValueError(f"{name} must have shape {(B, T, V, *tail)}, got {tuple(x.shape)}")
    if V < 2:
        raise ValueError("cross-view consistency needs at least two views")
    if not (isinstance(depth_tol, (int, float)) and depth_tol > 0):
        raise ValueError(f"depth_tol must be a positive number, got {depth_tol!r}")
    idx = list(range(T)) if frames is None else [int(f) for f in frames]
    if not idx or any(not 0 <= f < T for f in idx):
        raise ValueError(f"frames must be a non-empty list of indices in [0, {T}), got {frames!r}")
    return idx


def pairwise_consistency(rgb: torch.Tensor, depth: torch.Tensor, K: torch.Tensor,
                         R: torch.Tensor, t: torch.Tensor, *, frames=None,
                         depth_tol: float = 0.02) -> tuple[torch.Tensor, torch.Tensor]:
    """Per ordered view pair: the summed photometric error and the counted pixels.

    Arguments as ``cross_view_consistency``. Returns ``(error_sum, pixels)``, both ``(V, V)``
    float64: entry ``[a, b]`` sums ``|I_a - warp(I_b)|`` (mean over colour channels) over the
    pixels of view ``a`` counted against view ``b``, over the scored frames and the batch;
    the diagonal is 0. ``error_sum / pixels`` is the pair's mean error.
    """
    idx = _check_scored(rgb, depth, K, R, t, frames, depth_tol)
    V = rgb.shape[1]
    f = torch.tensor(idx, device=rgb.device)
    img = rgb.float().index_select(3, f).permute(0, 3, 1, 2, 4, 5)  # (B, T', V, 3, H, W)
    dep = depth.float().index_select(2, f).permute(0, 2, 1, 3, 4)  # (B, T', V, H, W)
    cams = [x.float().index_select(1, f) for x in (K, R, t)]
    error_sum = torch.zeros(V, V, dtype=torch.float64)
    pixels = torch.zeros(V, V, dtype=torch.float64)

    def flat(x, view):
        return x[:, :, view].reshape(-1, *x.shape[3:])

    for a in range(V):
        for b in range(V):
            if a == b:
                continue
            warped, mask = warp_view(flat(img, b), flat(dep, a), flat(dep, b),
                                     tuple(flat(c, a) for c in cams),
                                     tuple(flat(c, b) for c in cams), depth_tol=depth_tol)
            diff = (flat(img, a) - warped).abs().mean(1)
            error_sum[a, b] = float((diff * mask).sum().double())
            pixels[a, b] = float(mask.sum())
    return error_sum, pixels


def cross_view_consistency(rgb: torch.Tensor, depth: torch.Tensor, K: torch.Tensor,
                           R: torch.Tensor, t: torch.Tensor, *, frames=None,
                           depth_tol: float = 0.02) -> ConsistencyScore:
    """Warp every view into every other with known depth and cameras; score the mismatch.

    Args:
        rgb: ``(B, V, 3, T, H, W)`` images to score (generated or ground truth), ``[0, 1]``.
        depth: ``(B, V, T, H, W)`` the scene's depth (ground truth), 0 where none.
        K, R: ``(B, T, V, 3, 3)``; t: ``(B, T, V, 3)`` cameras (image pixels, world-to-camera).
        frames: optional sequence of frame indices to score (default all).
        depth_tol: relative depth tolerance of the visibility test.

    Returns:
        ``ConsistencyScore(error, coverage)`` over all ordered pairs ``a != b``.
    """
    frames = None if frames is None else [int(f) for f in frames]
    error_sum, pixels = pairwise_consistency(rgb, depth, K, R, t, frames=frames,
                                             depth_tol=depth_tol)
    B, V, _, T, H, W = rgb.shape
    scored = T if frames is None else len(frames)
    return ConsistencyScore.from_pairs(error_sum, pixels, V * (V - 1) * scored * B * H * W)
