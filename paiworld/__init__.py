"""paiworld: kernels for 3D-consistent multi-view world models (Geo-RoPE, cross-view
attention, Latent 3D-REPA), with pure-PyTorch references, Triton and C++ backends, and a
model layer.

``paiworld.ops`` holds the ops, ``paiworld.nn`` the modules, ``paiworld.reference`` the math
they are tested against; ``docs/conventions.md`` is the contract (layouts, cameras, Geo-RoPE).
Importing the package imports neither Triton nor the C++ backend and touches no GPU.
"""
from . import nn, ops, reference
from ._version import __version__
from .geometry import camera_rays, geo_rope_frequencies, pose_features, scale_intrinsics
from .rope_angles import rope_angles_from_complex, rope_angles_from_freqs

__all__ = [
    "ops",
    "nn",
    "reference",
    "camera_rays",
    "pose_features",
    "scale_intrinsics",
    "geo_rope_frequencies",
    "rope_angles_from_complex",
    "rope_angles_from_freqs",
    "__version__",
]
