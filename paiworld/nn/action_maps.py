"""Action conditioning: an end-effector trajectory rendered as per-view maps on a camera grid."""
from __future__ import annotations

import math
from typing import Sequence

import torch

from paiworld.geometry import scale_intrinsics

from .cameras import Cameras, _check_hw, pinhole_project

__all__ = ["render_action_maps"]


def render_action_maps(points_world: torch.Tensor, gripper: torch.Tensor, cameras: Cameras, *,
                       sigma: float = 1.0,
                       out_hw: Sequence[int] | None = None) -> torch.Tensor:
    """Project end-effector points into every camera and splat them as Gaussian maps.

    Point ``p`` at frame ``t`` projects (pinhole, ``K R t`` of that frame and view) to
    ``(u, v)``; its map is ``G_p(row, col) = exp(-((col + 0.5 - u)^2 + (row + 0.5 - v)^2) /
    (2 sigma^2))`` (pixel centres, peak 1 at the projection; a point on the optical axis
    peaks at the principal point), zero when the point is not in front of the camera
    (depth ``<= 0``). The last channel is the gripper state painted on the blobs:
    ``sum_p gripper_p G_p``. NaN inputs give NaN maps.

    Args:
        points_world: ``(B, T, P, 3)`` world points (e.g. gripper tip and fingers), the
            cameras' dtype.
        gripper: ``(B, T, P)`` gripper state per point (e.g. opening in ``[0, 1]``).
        cameras: ``Cameras`` with the same ``B, T``.
        sigma: Gaussian std in pixels of the output grid, ``> 0``.
        out_hw: output grid; default ``cameras.grid_hw``. Intrinsics are rescaled to it with
            ``paiworld.scale_intrinsics`` (pass the latent grid for ``MultiViewDiT``).

    Returns:
        ``(B, V, P + 1, T, h, w)`` maps in the cameras' dtype: ``P`` point heatmaps, then the
        gripper channel.
    """
    if not isinstance(cameras, Cameras):
        raise TypeError(f"cameras must be paiworld.nn.Cameras, got {type(cameras).__name__}")
    cameras.check_points(points_world)
    if not isinstance(gripper, torch.Tensor) or gripper.shape != points_world.shape[:3]:
        raise ValueError(f"gripper must have shape (B, T, P) = {tuple(points_world.shape[:3])}")
    if not (isinstance(sigma, (int, float)) and 0 < sigma < math.inf):  # traceable, NaN fails
        raise ValueError(f"sigma must be a positive finite number, got {sigma!r}")
    h, w = cameras.grid_hw if out_hw is None else _check_hw("out_hw", out_hw)
    K = cameras.K if (h, w) == cameras.grid_hw else scale_intrinsics(cameras.K,
                                                                     cameras.grid_hw, (h, w))
    uv, depth = pinhole_project(K, cameras.R, cameras.t, points_world)    # (B,T,V,P,2), (..)
    dtype, device = cameras.dtype, cameras.device
    cols = torch.arange(w, dtype=dtype, device=device) + 0.5
    rows = torch.arange(h, dtype=dtype, device=device) + 0.5
    inv = 1.0 / (2.0 * sigma * sigma)
    g_col = torch.exp(-(cols - uv[..., 0:1]) ** 2 * inv)                 # (B,T,V,P,w)
    g_row = torch.exp(-(rows - uv[..., 1:2]) ** 2 * inv)                 # (B,T,V,P,h)
    in_front = (depth > 0).to(dtype)
    maps = g_row.unsqueeze(-1) * g_col.unsqueeze(-2) * in_front[..., None, None]
    grip = (maps * gripper.to(dtype)[:, :, None, :, None, None]).sum(3, keepdim=True)
    return torch.cat([maps, grip], dim=3).permute(0, 2, 3, 1, 4, 5).contiguous()
