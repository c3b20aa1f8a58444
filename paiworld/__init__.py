"""paiworld: kernels for 3D-consistent multi-view world models (Geo-RoPE, cross-view
attention, Latent 3D-REPA), with pure-PyTorch references, Triton and C++ backends."""
from . import ops, reference
from .geometry import camera_rays, geo_rope_frequencies, pose_features, scale_intrinsics

__version__ = "0.1.0"

__all__ = [
    "ops",
    "reference",
    "camera_rays",
    "pose_features",
    "scale_intrinsics",
    "geo_rope_frequencies",
    "__version__",
]
