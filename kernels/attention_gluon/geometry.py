"""The Geo-RoPE geometry arguments of the Gluon attention kernels (``rotation.py`` reads them):
the launchers' asserts and the kernels' pointer, size and stride arguments.

``geometry`` is ``(rays, pose, ray_freqs, pose_freqs, num_views, interleaved)``: rays
``(B, S, 3)``, pose ``(B, V, 12)`` (``V = num_views`` dividing S), ray_freqs and pose_freqs
``(D/4,)``, float32/float64 on the tokens' device, any strides; ``interleaved`` (bool) the pair
layout; or None.
"""
from __future__ import annotations

import torch

from paiworld._dtypes import GEOMETRY_DTYPES

__all__ = ["check_geometry", "geometry_args"]


def check_geometry(q: torch.Tensor, geometry) -> None:
    """Asserts that ``geometry`` (or None) fits tokens like ``q`` ``(B, S, H, D)``."""
    if geometry is None:
        return
    B, S, _, D = q.shape
    rays, pose, ray_freqs, pose_freqs, num_views, interleaved = geometry
    assert isinstance(num_views, int) and num_views > 0 and S % num_views == 0, (S, num_views)
    assert isinstance(interleaved, bool), interleaved
    assert rays.shape == (B, S, 3) and pose.shape == (B, num_views, 12), (rays.shape, pose.shape)
    assert ray_freqs.shape == pose_freqs.shape == (D // 4,), (ray_freqs.shape, pose_freqs.shape)
    for g in (rays, pose, ray_freqs, pose_freqs):
        assert g.dtype in GEOMETRY_DTYPES and g.device == q.device, (g.dtype, g.device)


def geometry_args(geometry, S: int, like: torch.Tensor):
    """``(pointers, L, strides, INTERLEAVED)`` of a kernel's Geo-RoPE arguments (``like``
    and zeros stand in, never read, without geometry)."""
    if geometry is None:
        return (like,) * 4, 1, (0,) * 8, True
    rays, pose, ray_freqs, pose_freqs, num_views, interleaved = geometry
    return ((rays, pose, ray_freqs, pose_freqs), S // num_views,
            (*rays.stride(), *pose.stride(), ray_freqs.stride(0), pose_freqs.stride(0)),
            interleaved)
