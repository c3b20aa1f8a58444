"""The Geo-RoPE geometry arguments of the Gluon attention kernels: the launchers' asserts, the
cosine and sine tables ``rotation.py`` reads, and the kernels' table arguments (pointers for
the forward, TMA descriptors for the backward).

``geometry`` is ``(rays, pose, ray_freqs, pose_freqs, num_views, interleaved)``: rays
``(B, S, 3)``, pose ``(B, V, 12)`` (``V = num_views`` dividing S), ray_freqs and pose_freqs
``(D/4,)``, float32/float64 on the tokens' device, any strides; ``interleaved`` (bool) the pair
layout; or None.
"""
from __future__ import annotations

import torch
from triton.experimental.gluon import language as gl
from triton.experimental.gluon.nvidia.hopper import TensorDescriptor

from paiworld._dtypes import GEOMETRY_DTYPES

from ..geo_rope.launch import geo_rope_table

__all__ = ["check_geometry", "rotation_table", "geometry_args", "table_descriptors"]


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


def rotation_table(geometry) -> tuple[torch.Tensor, torch.Tensor]:
    """``(cos, sin)`` of every token's pair angles: ``(B, S, D/2)`` float32 contiguous each, ray
    pairs then pose pairs (``paiworld.reference.geo_rope_angles`` in float32: one product of
    float32 factors per angle, as the Geo-RoPE kernel forms them), by one launch of the
    Geo-RoPE table kernel."""
    rays, pose, ray_freqs, pose_freqs, num_views, _ = geometry
    return geo_rope_table(rays, pose, ray_freqs, pose_freqs, num_views)


def geometry_args(geometry, like: torch.Tensor):
    """``(cos, sin, stride_tb, stride_ts, INTERLEAVED)``: a kernel's Geo-RoPE arguments, the
    tables of ``rotation_table`` (``like`` and zeros stand in, never read, without geometry)."""
    if geometry is None:
        return like, like, 0, 0, True
    cos, sin = rotation_table(geometry)
    return cos, sin, cos.stride(0), cos.stride(1), geometry[5]


def table_descriptors(tables, rows: int):
    """``(cos, sin)`` TMA descriptors over the ``(B, S, 1, D/2)`` views of ``rotation_table``'s
    ``tables`` with boxes ``[1, rows, 1, D/4]`` (one half's pairs of ``rows`` tokens:
    ``rotation.load_angles``); ``(None, None)`` for no tables."""
    if tables is None:
        return None, None
    box = [1, rows, 1, tables[0].shape[-1] // 2]
    layout = gl.NVMMASharedLayout.get_default_for(box, gl.float32)
    views = (t.unsqueeze(2) for t in tables)
    return tuple(TensorDescriptor(t, list(t.shape), list(t.stride()), box, layout)
                 for t in views)
