"""Pure-PyTorch definitions of every ``paiworld`` op: the math all backends are tested against.

Written for clarity, computing in float32 (float64 when given float64). Inputs are not
validated here; ``paiworld.ops`` validates and dispatches to these with ``backend="reference"``.
"""
from .cross_view_attention import cross_view_attention
from .geo_rope import geo_rope, geo_rope_qk
from .qk_norm_rope import qk_norm_rope
from .rope import rope, rope_qk
from .relation_loss import draw_anchors, latent_3d_repa_loss, relation_loss, repa_groups

__all__ = [
    "geo_rope",
    "geo_rope_qk",
    "rope",
    "rope_qk",
    "qk_norm_rope",
    "cross_view_attention",
    "relation_loss",
    "latent_3d_repa_loss",
    "draw_anchors",
    "repa_groups",
]
