"""Rotary embeddings of the DiT: Geo-RoPE (camera geometry, through ``ops.geo_rope_qk``) for
the cross-view layers and a standard 3D ``(t, h, w)`` RoPE (its angles through ``ops.rope_qk``)
for temporal attention.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from paiworld._dtypes import compute_dtype

from paiworld import ops
from paiworld.geometry import geo_rope_frequencies
from paiworld.ops._backends import check_backend

from .cameras import Cameras

__all__ = ["GeoRoPE", "Rope3D"]


def _geometry(x: torch.Tensor) -> torch.Tensor:
    """``x`` in a geometry dtype: float32/float64 kept, half types upcast to float32."""
    return x if x.dtype in (torch.float32, torch.float64) else x.float()


def _normalized(q: torch.Tensor, k: torch.Tensor, norms) -> tuple[torch.Tensor, torch.Tensor]:
    return (q, k) if norms is None else (norms[0](q), norms[1](k))


class GeoRoPE(nn.Module):
    """Geo-RoPE of q and k: ray half by each token's world ray, pose half by its view's pose.

    Args:
        head_dim: ``D``, a multiple of 4 in ``[4, 256]``.
        learnable_scale: learn a per-frequency log-scale ``(D/4,)`` of each ladder (zero at
            init, so the ladders start at the defaults); ``ops.geo_rope_qk`` differentiates
            the frequencies on every backend.
        interleaved: Geo-RoPE pair layout (see ``paiworld.ops.geo_rope``).
        backend: backend of ``ops.geo_rope_qk``.
        **frequency_kwargs: ``ray_max_freq``, ``ray_min_freq``, ``pose_max_freq``,
            ``pose_min_freq`` of ``paiworld.geo_rope_frequencies``.

    Buffers ``ray_freqs`` and ``pose_freqs`` are ``(D/4,)`` float32 (non-persistent: they
    follow from the arguments); they are used in float32 even if the module is cast to half
    (``module.half()`` rounds them, so prefer autocast for half-precision training).
    """

    def __init__(self, head_dim: int, learnable_scale: bool = False, *, interleaved: bool = True,
                 backend: str = "auto", **frequency_kwargs):
        super().__init__()
        ray_freqs, pose_freqs = geo_rope_frequencies(head_dim, **frequency_kwargs)
        self.register_buffer("ray_freqs", ray_freqs, persistent=False)
        self.register_buffer("pose_freqs", pose_freqs, persistent=False)
        self.head_dim = head_dim
        self.learnable_scale = bool(learnable_scale)
        self.interleaved = interleaved
        self.backend = backend
        if self.learnable_scale:
            self.ray_log_scale = nn.Parameter(torch.zeros(head_dim // 4))
            self.pose_log_scale = nn.Parameter(torch.zeros(head_dim // 4))

    def frequencies(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(ray_freqs, pose_freqs)`` in use, each ``(D/4,)`` (scaled if learnable); float32,
        or float64 if the module was cast to float64."""
        ray_freqs, pose_freqs = _geometry(self.ray_freqs), _geometry(self.pose_freqs)
        if self.learnable_scale:
            ray_freqs = ray_freqs * _geometry(self.ray_log_scale).exp()
            pose_freqs = pose_freqs * _geometry(self.pose_log_scale).exp()
        return ray_freqs, pose_freqs

    def fuses_norms(self) -> bool:
        """Whether ``forward(norms=...)`` runs the head norms and this rotation as one op
        (``ops.qk_norm_rope``, on this module's backend): yes unless the frequencies are
        learnable, whose gradient ``qk_norm_rope``'s kernels do not give."""
        return not self.learnable_scale

    def forward(self, q: torch.Tensor, k: torch.Tensor, cameras: Cameras | None = None, *,
                rays: torch.Tensor | None = None, pose: torch.Tensor | None = None,
                num_views: int | None = None, norms=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Rotate q and k (normalized first by ``norms`` when given).

        Args:
            q, k: ``(B*T, V*L, H, D)`` token tensors (float16/bfloat16/float32/float64).
            cameras: the clip's ``Cameras`` (gives rays, pose and ``V``); or instead
            rays: ``(B*T, V*L, 3)``, pose: ``(B*T, V, 12)``, num_views: ``V``.
            norms: None, or the ``(q_norm, k_norm)`` ``HeadRMSNorm`` pair to apply first,
                fused with the rotation (``ops.qk_norm_rope``) when ``fuses_norms()``.

        Returns:
            ``(q_rot, k_rot)``, shapes and dtype of q.
        """
        if cameras is not None:
            if rays is not None or pose is not None or num_views is not None:
                raise ValueError("pass either cameras or (rays, pose, num_views), not both")
            rays, pose, num_views = cameras.rays(), cameras.pose(), cameras.V
        elif rays is None or pose is None or num_views is None:
            raise ValueError("GeoRoPE needs cameras, or rays, pose and num_views")
        geometry = (rays, pose, *self.frequencies())
        if norms is not None and self.fuses_norms():
            q_norm, k_norm = norms
            return ops.qk_norm_rope(q, k, q_norm.weight, k_norm.weight, eps=q_norm.eps,
                                    rays=rays, pose=pose, ray_freqs=geometry[2],
                                    pose_freqs=geometry[3], num_views=num_views,
                                    interleaved=self.interleaved, backend=self.backend)
        q, k = _normalized(q, k, norms)
        if k.shape[2] != q.shape[2]:  # GQA: k has heads of its own count
            return tuple(ops.geo_rope(x, *geometry, num_views=num_views,
                                      interleaved=self.interleaved, backend=self.backend)
                         for x in (q, k))
        return ops.geo_rope_qk(q, k, *geometry, num_views=num_views,
                               interleaved=self.interleaved, backend=self.backend)

    def extra_repr(self) -> str:
        return (f"head_dim={self.head_dim}, learnable_scale={self.learnable_scale}, "
                f"interleaved={self.interleaved}, backend={self.backend!r}")


class Rope3D(nn.Module):
    """Standard 3D rotary embedding over ``(t, h, w)`` token positions (interleaved pairs).

    The head dim splits into ``axes_dims = (d_t, d_h, d_w)`` channels; axis ``a`` rotates its
    ``d_a / 2`` pairs by ``pos_a * theta ** (-2i / d_a)``. Positions are integer token indices;
    frame ``i`` of a shard that starts at ``frame_offset`` has temporal position
    ``frame_offset + i``, so frame-sharded ranks agree with the unsharded model.

    Args:
        head_dim: ``D``.
        theta: the RoPE base.
        axes_dims: ``(d_t, d_h, d_w)``, even, summing to ``D``; default
            ``d_h = d_w = 2 * (D // 6)``, ``d_t = D - d_h - d_w``.
        backend: ``ops.rope_qk`` backend.
    """

    def __init__(self, head_dim: int, *, theta: float = 10000.0,
                 axes_dims: Sequence[int] | None = None, backend: str = "auto"):
        super().__init__()
        check_backend("rope_qk", backend)
        self.backend = backend
        if axes_dims is None:
            d_hw = 2 * (head_dim // 6)
            axes_dims = (head_dim - 2 * d_hw, d_hw, d_hw)
        axes_dims = tuple(int(d) for d in axes_dims)
        if (len(axes_dims) != 3 or sum(axes_dims) != head_dim
                or any(d < 2 or d % 2 for d in axes_dims)):
            raise ValueError(f"axes_dims must be three even dims >= 2 summing to head_dim="
                             f"{head_dim}, got {axes_dims}")
        if not theta > 0:
            raise ValueError(f"theta must be positive, got {theta}")
        self.head_dim = head_dim
        self.theta = float(theta)
        self.axes_dims = axes_dims

    def angles(self, num_frames: int, grid_hw: Sequence[int], *, frame_offset: int = 0,
               num_views: int = 1, device: torch.device | str | None = None,
               dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """``(T*V*h*w, D/2)`` angles of ``dtype``, tokens ordered ``(t, view, row, col)``;
        the ``V = num_views`` views of a frame share their positions (``(T*h*w, D/2)``,
        tokens ``(t, row, col)``, for one view)."""
        h, w = grid_hw
        positions = [torch.arange(frame_offset, frame_offset + num_frames, device=device),
                     torch.arange(h, device=device), torch.arange(w, device=device)]
        grid = torch.meshgrid(*positions, indexing="ij")
        parts = []
        for pos, d in zip(grid, self.axes_dims):
            inv_freq = self.theta ** (-torch.arange(0, d, 2, device=device, dtype=dtype) / d)
            parts.append(pos.reshape(-1, 1).to(dtype) * inv_freq)
        angles = torch.cat(parts, dim=-1)
        if num_views == 1:
            return angles
        per_frame = angles.view(num_frames, 1, h * w, -1)
        return per_frame.expand(-1, num_views, -1, -1).reshape(num_frames * num_views * h * w, -1)

    def fuses_norms(self) -> bool:
        """Whether ``forward(norms=...)`` runs the head norms and this rotation as one op
        (``ops.qk_norm_rope``, on this module's backend): always (the angles are fixed)."""
        return True

    def forward(self, q: torch.Tensor, k: torch.Tensor, num_frames: int,
                grid_hw: Sequence[int], *, frame_offset: int = 0, num_views: int = 1,
                norms=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Rotate ``q, k (N, T*V*h*w, H, D)`` (tokens ``(t, view, row, col)``, ``V =
        num_views``) by ``ops.rope_qk``; math in float32 (float64 for float64), output in q's
        dtype. ``norms``: None, or the ``(q_norm, k_norm)`` ``HeadRMSNorm`` pair to apply
        first, fused with the rotation (``ops.qk_norm_rope``) when ``fuses_norms()``."""
        angles = self.angles(num_frames, grid_hw, frame_offset=frame_offset,
                             num_views=num_views, device=q.device, dtype=compute_dtype(q.dtype))
        if q.shape[1] != angles.shape[0]:
            raise ValueError(f"q has {q.shape[1]} tokens, expected T*V*h*w = "
                             f"{angles.shape[0]}")
        if norms is not None and self.fuses_norms():
            q_norm, k_norm = norms
            return ops.qk_norm_rope(q, k, q_norm.weight, k_norm.weight, eps=q_norm.eps,
                                    angles=angles.unsqueeze(0), interleaved=True,
                                    backend=self.backend)
        q, k = _normalized(q, k, norms)
        if k.shape[2] != q.shape[2]:  # GQA: k has heads of its own count
            return tuple(ops.rope(x, angles.unsqueeze(0), interleaved=True, backend=self.backend)
                         for x in (q, k))
        return ops.rope_qk(q, k, angles.unsqueeze(0), interleaved=True, backend=self.backend)

    def extra_repr(self) -> str:
        return (f"head_dim={self.head_dim}, theta={self.theta}, axes_dims={self.axes_dims}, "
                f"backend={self.backend!r}")
