"""Reference Geo-RoPE: split ray/pose rotary embedding, written for clarity.

Pair ``p`` of a head of width ``D`` has angle ``theta[b, s, p]``:
``p < D/4`` (ray half):  ``rays[b, s, p % 3] * ray_freqs[p]``,
``p >= D/4`` (pose half): ``pose[b, s // L, j % 12] * pose_freqs[j]`` with ``j = p - D/4``.
A pair ``(x1, x2)`` becomes ``(x1 cos - x2 sin, x1 sin + x2 cos)``. Its derivative is the
rotation by ``-theta`` (the transpose), applied to the incoming gradient; the angle's
gradient is ``sum_h (g2 y1 - g1 y2)`` (``dy1/dtheta = -y2``, ``dy2/dtheta = y1``).
"""
from __future__ import annotations

import torch

from paiworld._dtypes import compute_dtype

from .rope import pair_angle_grad

__all__ = ["geo_rope", "geo_rope_qk", "geo_rope_angles", "apply_rotation", "rotation_angle_grad"]


def geo_rope_angles(
    rays: torch.Tensor,
    pose: torch.Tensor,
    ray_freqs: torch.Tensor,
    pose_freqs: torch.Tensor,
    num_views: int,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Rotation angle of every pair: ``(B, S, D/2)``, ray pairs first, then pose pairs.

    Args:
        rays: ``(B, S, 3)`` unit rays. pose: ``(B, V, 12)`` with ``V = num_views``.
        ray_freqs, pose_freqs: ``(D/4,)`` each.
        dtype: the dtype the angles are computed in (float32 or float64).

    One product per angle; the pose angles are formed once per view, then repeated over the
    view's ``L = S / V`` tokens.
    """
    n, L = ray_freqs.shape[0], rays.shape[1] // num_views
    j = torch.arange(n, device=rays.device)
    ray_angle = rays.to(dtype).index_select(-1, j % 3) * ray_freqs.to(dtype)
    per_view = pose.to(dtype).index_select(-1, j % 12) * pose_freqs.to(dtype)
    return torch.cat([ray_angle, per_view.repeat_interleave(L, dim=1)], dim=-1)


def _split_pairs(x: torch.Tensor, interleaved: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """``(x1, x2)`` of shape ``(..., D/2)``, ordered like the angles of ``geo_rope_angles``."""
    if interleaved:
        return x[..., 0::2], x[..., 1::2]
    n = x.shape[-1] // 4
    x1 = torch.cat([x[..., 0:n], x[..., 2 * n:3 * n]], dim=-1)
    x2 = torch.cat([x[..., n:2 * n], x[..., 3 * n:4 * n]], dim=-1)
    return x1, x2


def _merge_pairs(y1: torch.Tensor, y2: torch.Tensor, interleaved: bool) -> torch.Tensor:
    if interleaved:
        return torch.stack([y1, y2], dim=-1).flatten(-2)
    n = y1.shape[-1] // 2
    return torch.cat([y1[..., :n], y2[..., :n], y1[..., n:], y2[..., n:]], dim=-1)


def apply_rotation(x: torch.Tensor, angles: torch.Tensor, interleaved: bool) -> torch.Tensor:
    """Rotate ``x (B, S, H, D)`` by ``angles (B, S, D/2)``; computes in ``angles.dtype``."""
    cos = torch.cos(angles).unsqueeze(2)
    sin = torch.sin(angles).unsqueeze(2)
    x1, x2 = _split_pairs(x.to(angles.dtype), interleaved)
    return _merge_pairs(x1 * cos - x2 * sin, x1 * sin + x2 * cos, interleaved)


def rotation_angle_grad(x: torch.Tensor, angles: torch.Tensor, grad: torch.Tensor,
                        interleaved: bool) -> torch.Tensor:
    """``dL/d angles (B, S, D/2)`` in ``angles.dtype`` of ``y = apply_rotation(x, angles)``
    given ``grad = dL/dy (B, S, H, D)`` (``pair_angle_grad`` of the Geo-RoPE pairs)."""
    return pair_angle_grad(*_split_pairs(x, interleaved), *_split_pairs(grad, interleaved),
                           angles)


def geo_rope(
    x: torch.Tensor,
    rays: torch.Tensor,
    pose: torch.Tensor,
    ray_freqs: torch.Tensor,
    pose_freqs: torch.Tensor,
    *,
    num_views: int,
    interleaved: bool = True,
) -> torch.Tensor:
    """Geo-RoPE of one token tensor.

    Args:
        x: ``(B, S, H, D)`` float16/bfloat16/float32/float64, ``S = num_views * L``.
        rays: ``(B, S, 3)`` float32/float64. pose: ``(B, num_views, 12)``.
        ray_freqs, pose_freqs: ``(D/4,)`` float32/float64.
        interleaved: pair ``p`` is channels ``(2p, 2p+1)``; else rotate-half within each half.

    Returns:
        ``(B, S, H, D)`` rotated ``x`` in ``x.dtype`` (computed in float32, float64 for float64).
    """
    cd = compute_dtype(x.dtype)
    angles = geo_rope_angles(rays, pose, ray_freqs, pose_freqs, num_views, cd)
    return apply_rotation(x, angles, interleaved).to(x.dtype)


def geo_rope_qk(
    q: torch.Tensor,
    k: torch.Tensor,
    rays: torch.Tensor,
    pose: torch.Tensor,
    ray_freqs: torch.Tensor,
    pose_freqs: torch.Tensor,
    *,
    num_views: int,
    interleaved: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Geo-RoPE of q and k with the same geometry: ``(q_rot, k_rot)``, shapes as ``geo_rope``."""
    cd = compute_dtype(q.dtype)
    angles = geo_rope_angles(rays, pose, ray_freqs, pose_freqs, num_views, cd)
    return (
        apply_rotation(q, angles, interleaved).to(q.dtype),
        apply_rotation(k, angles, interleaved).to(k.dtype),
    )
