"""Camera geometry for Geo-RoPE: per-token rays, per-view pose features, intrinsics.

Conventions (``docs/conventions.md``): OpenCV camera axes, world-to-camera extrinsics
``x_cam = R @ x_world + t``, intrinsics ``K`` in pixels of the grid they are used on.
Every function is batched over any leading dims, differentiable, and keeps the dtype of its
float32/float64 inputs.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch

__all__ = ["camera_rays", "pose_features", "scale_intrinsics", "geo_rope_frequencies"]

_FLOAT_DTYPES = (torch.float32, torch.float64)


def _check_matrix(name: str, m: torch.Tensor) -> None:
    if not isinstance(m, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(m).__name__}")
    if m.dtype not in _FLOAT_DTYPES:
        raise TypeError(f"{name} must be float32 or float64, got {m.dtype}")
    if m.dim() < 2 or m.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must have shape (..., 3, 3), got {tuple(m.shape)}")


def _check_hw(name: str, hw: Sequence[int]) -> tuple[int, int]:
    if len(hw) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) for v in hw):
        raise TypeError(f"{name} must be a pair of ints (h, w), got {hw!r}")
    if hw[0] < 1 or hw[1] < 1:
        raise ValueError(f"{name} must be positive, got {tuple(hw)}")
    return int(hw[0]), int(hw[1])


def camera_rays(K: torch.Tensor, R: torch.Tensor, grid_hw: Sequence[int]) -> torch.Tensor:
    """Unit world-space viewing ray of every token of a ``(h, w)`` grid.

    ``d = normalize(R^T K^-1 [w + 0.5, h + 0.5, 1]^T)`` for the token in row ``h``,
    column ``w`` (pixel centres; the first pixel coordinate is the column).

    Args:
        K: ``(..., 3, 3)`` float32/float64 intrinsics in pixels of the token grid.
        R: ``(..., 3, 3)`` world-to-camera rotation, same dtype; broadcast against ``K``.
        grid_hw: ``(h, w)`` token grid size.

    Returns:
        ``(..., h*w, 3)`` unit rays, row-major over the grid, dtype of ``K``.
    """
    _check_matrix("K", K)
    _check_matrix("R", R)
    if K.dtype != R.dtype:
        raise TypeError(f"K and R must share a dtype, got {K.dtype} and {R.dtype}")
    if K.device != R.device:
        raise ValueError(f"K and R must be on one device, got {K.device} and {R.device}")
    h, w = _check_hw("grid_hw", grid_hw)
    ys = torch.arange(h, dtype=K.dtype, device=K.device) + 0.5
    xs = torch.arange(w, dtype=K.dtype, device=K.device) + 0.5
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    pix = torch.stack([gx, gy, torch.ones_like(gx)], dim=-1).reshape(h * w, 3)
    # Row-vector form: (R^T K^-1 p)^T = p^T K^-T R.
    dirs = pix @ torch.linalg.inv(K).transpose(-1, -2) @ R
    return dirs / torch.linalg.vector_norm(dirs, dim=-1, keepdim=True)


def pose_features(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """12-d pose vector ``[yaw, pitch, roll, t, -R^T t, R^T e_z]`` of a camera.

    ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``: ``yaw = atan2(R10, R00)``,
    ``pitch = asin(-R20)`` (argument clamped to [-1, 1]), ``roll = atan2(R21, R22)``.
    ``-R^T t`` is the camera centre and ``R^T e_z`` the optical axis, in world coordinates.

    Args:
        R: ``(..., 3, 3)`` float32/float64 world-to-camera rotation.
        t: ``(..., 3)`` translation, same dtype; broadcast against ``R``.

    Returns:
        ``(..., 12)`` pose features, dtype of ``R``.
    """
    _check_matrix("R", R)
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"t must be a torch.Tensor, got {type(t).__name__}")
    if t.dtype != R.dtype:
        raise TypeError(f"t must have R's dtype {R.dtype}, got {t.dtype}")
    if t.dim() < 1 or t.shape[-1] != 3:
        raise ValueError(f"t must have shape (..., 3), got {tuple(t.shape)}")
    if t.device != R.device:
        raise ValueError(f"R and t must be on one device, got {R.device} and {t.device}")
    batch = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    R = R.expand(*batch, 3, 3)
    t = t.expand(*batch, 3)
    yaw = torch.atan2(R[..., 1, 0], R[..., 0, 0])
    pitch = torch.asin((-R[..., 2, 0]).clamp(-1.0, 1.0))
    roll = torch.atan2(R[..., 2, 1], R[..., 2, 2])
    centre = -(t.unsqueeze(-2) @ R).squeeze(-2)
    axis = R[..., 2, :]
    return torch.cat([torch.stack([yaw, pitch, roll], dim=-1), t, centre, axis], dim=-1)


def scale_intrinsics(
    K: torch.Tensor, from_hw: Sequence[int], to_hw: Sequence[int]
) -> torch.Tensor:
    """Intrinsics of the same camera on a resized grid (image pixels -> latent tokens).

    A continuous pixel coordinate ``u`` (pixel centres at ``i + 0.5``) maps to
    ``u * to_w / from_w``, so the first row of ``K`` scales by ``to_w / from_w`` and the
    second by ``to_h / from_h``; the pixel-centre rays of ``camera_rays`` stay consistent.

    Args:
        K: ``(..., 3, 3)`` float32/float64 intrinsics on a ``from_hw`` grid.
        from_hw: ``(h, w)`` of the grid ``K`` is given on.
        to_hw: ``(h, w)`` of the target grid.

    Returns:
        ``(..., 3, 3)`` intrinsics on the ``to_hw`` grid.
    """
    _check_matrix("K", K)
    fh, fw = _check_hw("from_hw", from_hw)
    th, tw = _check_hw("to_hw", to_hw)
    scale = torch.tensor([tw / fw, th / fh, 1.0], dtype=K.dtype, device=K.device)
    return K * scale.unsqueeze(-1)


def geo_rope_frequencies(
    head_dim: int,
    *,
    ray_max_freq: float = 64.0,
    ray_min_freq: float = 1.0,
    pose_max_freq: float = 8.0,
    pose_min_freq: float = 0.125,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Default Geo-RoPE frequency ladders ``(ray_freqs, pose_freqs)``, each ``(head_dim/4,)``.

    Ray pair ``j`` rotates by ``rays[j % 3] * ray_freqs[j]``, so pairs ``3l, 3l+1, 3l+2`` form
    level ``l`` for the three ray components; likewise pose pair ``j`` uses component
    ``j % 12`` and levels of 12. Levels are geometric from the max to the min frequency.
    Unit rays of neighbouring tokens differ by about 1/40 rad at a 40-token-wide grid, so
    the ray ladder tops out at 64 rad per unit and ends at 1 (the whole sphere is about one
    turn); poses are radians and metres, so their ladder spans 8 down to 1/8 (a turn per
    ~6 m at the slow end, ~0.8 m at the fast end).

    Args:
        head_dim: ``D``, a multiple of 4 in ``[4, 256]``.
        dtype: float32 (default) or float64.

    Returns:
        ``(ray_freqs, pose_freqs)``, each ``(head_dim // 4,)`` of ``dtype``.
    """
    if not isinstance(head_dim, int) or isinstance(head_dim, bool):
        raise TypeError(f"head_dim must be an int, got {type(head_dim).__name__}")
    if head_dim % 4 != 0 or not 4 <= head_dim <= 256:
        raise ValueError(f"head_dim must be a multiple of 4 in [4, 256], got {head_dim}")
    if dtype not in _FLOAT_DTYPES:
        raise TypeError(f"dtype must be float32 or float64, got {dtype}")
    for name, value in (("ray_max_freq", ray_max_freq), ("ray_min_freq", ray_min_freq),
                        ("pose_max_freq", pose_max_freq), ("pose_min_freq", pose_min_freq)):
        # Comparisons, not math.isfinite: traceable by torch.compile (NaN fails them).
        if not (isinstance(value, (int, float)) and 0 < value < math.inf):
            raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    n = head_dim // 4

    def ladder(period: int, hi: float, lo: float) -> torch.Tensor:
        levels = torch.arange(n, dtype=torch.float64) // period
        num_levels = (n + period - 1) // period
        frac = levels / max(num_levels - 1, 1)
        return (hi * (lo / hi) ** frac).to(dtype=dtype, device=device)

    return ladder(3, ray_max_freq, ray_min_freq), ladder(12, pose_max_freq, pose_min_freq)
