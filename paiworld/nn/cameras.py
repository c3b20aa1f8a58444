"""Per-(batch, frame, view) pinhole cameras on the token grid: rays, pose features, projection."""
from __future__ import annotations

from typing import Sequence

import torch

from paiworld.geometry import camera_rays, pose_features, scale_intrinsics

__all__ = ["Cameras", "pinhole_project"]

_GEOMETRY_DTYPES = (torch.float32, torch.float64)


def _check_hw(name: str, hw) -> tuple[int, int]:
    if (not isinstance(hw, (tuple, list)) or len(hw) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in hw)):
        raise TypeError(f"{name} must be a pair of ints (h, w), got {hw!r}")
    if hw[0] < 1 or hw[1] < 1:
        raise ValueError(f"{name} must be positive, got {tuple(hw)}")
    return int(hw[0]), int(hw[1])


def _check_float(name: str, x) -> None:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dtype not in _GEOMETRY_DTYPES:
        raise TypeError(f"{name} must be float32 or float64, got {x.dtype}")


def _check_shape(name: str, K: torch.Tensor) -> None:
    if K.dim() != 5 or K.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must have shape (B, T, V, 3, 3), got {tuple(K.shape)}")


def _check_invertible(name: str, K: torch.Tensor) -> None:
    """Every matrix of ``K (B, T, V, 3, 3)`` is invertible."""
    # Only exact singularity (a zero LU pivot, as linalg.inv): NaN K passes, giving NaN rays.
    info = torch.linalg.inv_ex(K.detach()).info
    if bool(info.any()):  # one host sync per Cameras, as torch.linalg.inv's own check
        bad = info.nonzero()
        b, t, v = bad[0].tolist()
        raise ValueError(f"{name} is singular at (b, t, v) = ({b}, {t}, {v}) ({len(bad)} of "
                         f"{info.numel()} matrices singular): intrinsics must be invertible "
                         "to cast the token rays")


def pinhole_project(K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                    points_world: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``uv (B, T, V, P, 2)``, ``depth (B, T, V, P)`` of ``points_world (B, T, P, 3)`` seen by
    cameras ``K, R (B, T, V, 3, 3)``, ``t (B, T, V, 3)``: ``x_cam = R p + t``,
    ``uv = (K x_cam)[:2] / z`` with ``z = (K x_cam)[2]``, the camera depth. Where ``z <= 0``
    (behind the camera) ``uv`` is ``(K x_cam)[:2]``, finite and meaningless; NaN stays NaN."""
    x_cam = points_world.unsqueeze(2) @ R.transpose(-1, -2) + t.unsqueeze(-2)
    hom = x_cam @ K.transpose(-1, -2)
    depth = hom[..., 2]
    safe = torch.where(depth <= 0, torch.ones_like(depth), depth)
    return hom[..., :2] / safe.unsqueeze(-1), depth


class Cameras:
    """The cameras of a multi-view clip: one pinhole camera per (batch, frame, view).

    OpenCV axes, world-to-camera extrinsics ``x_cam = R @ x_world + t``, intrinsics ``K`` in
    pixels of the token grid ``grid_hw``. A fixed rig repeats its cameras over ``T``; a moving
    camera (a wrist camera) changes per frame. Rays and pose features are computed once, at
    construction, so the modules that share a ``Cameras`` reuse them.

    Args:
        K: ``(B, T, V, 3, 3)`` float32/float64 intrinsics on the ``grid_hw`` grid.
        R: ``(B, T, V, 3, 3)`` world-to-camera rotations, dtype of ``K``.
        t: ``(B, T, V, 3)`` translations, dtype of ``K``.
        grid_hw: ``(h, w)`` token grid of each view.
    """

    def __init__(self, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                 grid_hw: Sequence[int]):
        _check_float("K", K)
        _check_float("R", R)
        _check_float("t", t)
        _check_shape("K", K)
        if R.shape != K.shape:
            raise ValueError(f"R must have K's shape {tuple(K.shape)}, got {tuple(R.shape)}")
        if tuple(t.shape) != tuple(K.shape[:3]) + (3,):
            raise ValueError(f"t must have shape (B, T, V, 3) = {tuple(K.shape[:3]) + (3,)}, "
                             f"got {tuple(t.shape)}")
        if R.dtype != K.dtype or t.dtype != K.dtype:
            raise TypeError(f"K, R and t must share a dtype, got {K.dtype}, {R.dtype}, {t.dtype}")
        if R.device != K.device or t.device != K.device:
            raise ValueError(f"K, R and t must be on one device, got {K.device}, {R.device}, "
                             f"{t.device}")
        _check_invertible("K", K)
        self.K, self.R, self.t = K, R, t
        self._grid_hw = _check_hw("grid_hw", grid_hw)
        B, T, V = K.shape[:3]
        self._rays = camera_rays(K, R, self._grid_hw).reshape(B * T, V * self.num_tokens, 3)
        self._pose = pose_features(R, t).reshape(B * T, V, 12)

    @classmethod
    def from_image_intrinsics(cls, K_img: torch.Tensor, image_hw: Sequence[int],
                              R: torch.Tensor, t: torch.Tensor,
                              grid_hw: Sequence[int]) -> "Cameras":
        """Cameras from intrinsics in image pixels, rescaled to the token grid.

        Args:
            K_img: ``(B, T, V, 3, 3)`` intrinsics in pixels of an ``image_hw`` image.
            image_hw: ``(H_img, W_img)`` of the image ``K_img`` refers to.
            R, t, grid_hw: as the constructor.
        """
        _check_float("K_img", K_img)
        _check_shape("K_img", K_img)
        _check_invertible("K_img", K_img)
        return cls(scale_intrinsics(K_img, image_hw, grid_hw), R, t, grid_hw)

    @property
    def B(self) -> int:
        return self.K.shape[0]

    @property
    def T(self) -> int:
        return self.K.shape[1]

    @property
    def V(self) -> int:
        return self.K.shape[2]

    @property
    def grid_hw(self) -> tuple[int, int]:
        return self._grid_hw

    @property
    def num_tokens(self) -> int:
        """``h * w``: tokens per view and frame."""
        return self._grid_hw[0] * self._grid_hw[1]

    @property
    def dtype(self) -> torch.dtype:
        return self.K.dtype

    @property
    def device(self) -> torch.device:
        return self.K.device

    def rays(self) -> torch.Tensor:
        """``(B*T, V*h*w, 3)`` unit world-space ray of every token, view-major, row-major
        over each view's grid (``paiworld.camera_rays``); dtype of ``K``."""
        return self._rays

    def pose(self) -> torch.Tensor:
        """``(B*T, V, 12)`` pose features of every view of every frame
        (``paiworld.pose_features``); dtype of ``K``."""
        return self._pose

    def project(self, points_world: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pinhole projection of world points into every view, in token-grid pixels.

        ``x_cam = R p + t``, ``(u, v) = (K x_cam)[:2] / (K x_cam)[2]``: continuous pixel
        coordinates with pixel centres at ``i + 0.5`` (column first), so a point on the
        optical axis lands at the principal point ``(cx, cy)``.

        Args:
            points_world: ``(B, T, P, 3)`` points, dtype of ``K``.

        Returns:
            ``uv (B, T, V, P, 2)`` and ``depth (B, T, V, P)`` (camera ``z``; ``<= 0`` is behind
            the camera, where ``uv`` is finite but meaningless).
        """
        self.check_points(points_world)
        return pinhole_project(self.K, self.R, self.t, points_world)

    def check_points(self, points_world) -> None:
        """Raise unless ``points_world`` is ``(B, T, P, 3)`` of these cameras' B, T and dtype."""
        _check_float("points_world", points_world)
        if points_world.dim() != 4 or points_world.shape[-1] != 3 \
                or tuple(points_world.shape[:2]) != (self.B, self.T):
            raise ValueError(f"points_world must have shape (B, T, P, 3) with (B, T) = "
                             f"{(self.B, self.T)}, got {tuple(points_world.shape)}")
        if points_world.dtype != self.dtype:
            raise TypeError(f"points_world must have the cameras' dtype {self.dtype}, got "
                            f"{points_world.dtype}")

    def select_frames(self, start: int, stop: int) -> "Cameras":
        """The cameras of frames ``start .. stop-1`` (e.g. one rank's shard of the clip)."""
        if not (isinstance(start, int) and isinstance(stop, int) and 0 <= start < stop <= self.T):
            raise ValueError(f"need 0 <= start < stop <= T={self.T}, got {start}, {stop}")
        return Cameras(self.K[:, start:stop], self.R[:, start:stop], self.t[:, start:stop],
                       self._grid_hw)

    def to(self, device: torch.device | str | None = None,
           dtype: torch.dtype | None = None) -> "Cameras":
        """A copy on ``device`` and/or in ``dtype`` (float32/float64)."""
        if dtype is not None and dtype not in _GEOMETRY_DTYPES:
            raise TypeError(f"dtype must be float32 or float64, got {dtype}")
        return Cameras(self.K.to(device=device, dtype=dtype), self.R.to(device=device, dtype=dtype),
                       self.t.to(device=device, dtype=dtype), self._grid_hw)

    def __repr__(self) -> str:
        return (f"Cameras(B={self.B}, T={self.T}, V={self.V}, grid_hw={self._grid_hw}, "
                f"dtype={self.dtype}, device={self.device})")
