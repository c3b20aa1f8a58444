"""``paiworld.data``: generated multi-view robot scenes for the demo, with no download.

- ``scenes``: random tabletop scenes (boxes, spheres, cylinders, a two-finger gripper), a
  three-camera rig (egocentric, eye-to-hand, wrist) and a reach-and-close trajectory;
- ``render``: a vectorised analytic ray caster (RGB + depth per view and frame);
- ``dataset``: clips as dicts of tensors (``generate_clips``, ``SceneDataset``);
- ``codec``: ``PatchCodec``, the fixed invertible patch-DCT "latent" encoding (no VAE);
- ``teacher``: the ``Teacher`` interface of Latent 3D-REPA and the offline ``GeometryTeacher``;
- ``consistency``: depth-warping cross-view consistency score (overall and per view pair);
- ``metrics``: PSNR and SSIM against the ground truth.

Layouts: images ``(B, V, 3, T, H, W)``, depth ``(B, V, T, H, W)``, cameras
``K, R (B, T, V, 3, 3)``, ``t (B, T, V, 3)`` (OpenCV, world-to-camera, ``K`` in image pixels),
trajectory ``points (B, T, P, 3)`` and ``gripper (B, T, P)``.
"""
from .codec import PatchCodec, dct_matrix
from .consistency import (
    ConsistencyScore,
    backproject,
    cross_view_consistency,
    pairwise_consistency,
    project,
    smooth_surface_mask,
    warp_view,
)
from .dataset import CLIP_KEYS, SceneDataset, generate_clips
from .metrics import psnr, ssim
from .render import render
from .scenes import (
    TRAJECTORY_POINTS,
    VIEW_NAMES,
    SceneConfig,
    Scenes,
    caption_dim,
    look_at,
    pinhole_intrinsics,
    sample_scenes,
)
from .teacher import GeometryTeacher, Teacher

__all__ = [
    "VIEW_NAMES",
    "TRAJECTORY_POINTS",
    "SceneConfig",
    "Scenes",
    "sample_scenes",
    "look_at",
    "pinhole_intrinsics",
    "caption_dim",
    "render",
    "CLIP_KEYS",
    "generate_clips",
    "SceneDataset",
    "PatchCodec",
    "dct_matrix",
    "Teacher",
    "GeometryTeacher",
    "backproject",
    "project",
    "smooth_surface_mask",
    "warp_view",
    "ConsistencyScore",
    "cross_view_consistency",
    "pairwise_consistency",
    "psnr",
    "ssim",
]
