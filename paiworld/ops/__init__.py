"""The public ops of ``paiworld``: drop-in, differentiable, validated, backend-dispatched.

Each op takes ``backend="auto"``; see ``paiworld.ops.available_backends``.
"""
from paiworld.errors import BackendUnavailableError

from ._backends import available_backends
from .cross_view_attention import cross_view_attention
from .geo_rope import geo_rope, geo_rope_qk
from .qk_norm_rope import qk_norm_rope
from .relation_loss import latent_3d_repa_loss, relation_loss
from .rope import rope, rope_qk

__all__ = [
    "geo_rope",
    "geo_rope_qk",
    "rope",
    "rope_qk",
    "qk_norm_rope",
    "cross_view_attention",
    "relation_loss",
    "latent_3d_repa_loss",
    "available_backends",
    "BackendUnavailableError",
]
