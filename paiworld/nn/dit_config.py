"""``MultiViewDiTConfig``, the configuration of ``paiworld.nn.MultiViewDiT``, and its checks."""
from __future__ import annotations

from dataclasses import dataclass

from paiworld.ops._validation import MAX_HEAD_DIM, check_bool

from .layers import (check_backend, check_hidden_width, check_kv_heads, check_positive_real,
                     check_rope_backend)

__all__ = ["MultiViewDiTConfig"]


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _positive_int(name: str, value) -> None:
    if not _is_int(value) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")


def _check_block_indices(config: "MultiViewDiTConfig") -> tuple[int, ...]:
    """``cross_view_layers`` as a tuple of distinct block indices; ``repa_layer`` one or None."""
    depth = config.depth
    try:
        layers = tuple(config.cross_view_layers)
    except TypeError:
        raise TypeError(f"cross_view_layers must be a tuple of block indices, got "
                        f"{config.cross_view_layers!r}") from None
    if any(not _is_int(i) or not 0 <= i < depth for i in layers) or len(set(layers)) != len(layers):
        raise ValueError(f"cross_view_layers must be distinct block indices in "
                         f"[0, depth={depth}), got {config.cross_view_layers!r}")
    repa = config.repa_layer
    if repa is not None and not (_is_int(repa) and 0 <= repa < depth):
        raise ValueError(f"repa_layer must be None or a block index in [0, {depth}), "
                         f"got {repa!r}")
    return layers


@dataclass(frozen=True)
class MultiViewDiTConfig:
    """Configuration of ``MultiViewDiT``.

    Attributes:
        latent_channels: ``C`` of the VAE latent ``(B, V, C, T, h, w)``.
        patch_size: spatial patch ``p`` (frames are not patched; ``h, w`` divisible by ``p``).
        dim: model width; ``dim / num_heads`` must be a multiple of 4 and at least 8.
        depth: number of blocks.
        num_heads: attention heads.
        cross_view_layers: indices of the blocks that get a ``CrossViewAttention`` layer.
        spatial_concat_period: block ``i`` uses spatial-concat (joint over views) attention
            instead of per-view temporal attention when ``(i + 1) % period == 0``; 0 never.
        text_dim: width of the pooled text embedding ``(B, text_dim)``.
        action_channels: ``A`` channels of action maps concatenated to the latent (0: none).
        repa_layer: block whose output ``return_features=True`` returns (None: no features).
        mlp_ratio: MLP hidden width over ``dim``.
        attention_backend: ``ops.cross_view_attention`` backend of every attention layer
            (Geo-RoPE uses the matching ``ops.geo_rope_qk`` backend).
        rope_backend: the backend of the rotary embeddings (``ops.geo_rope_qk`` before the
            joint attention instead of inside it, ``ops.rope_qk`` for the 3D RoPE);
            ``"reference"`` with ``attention_backend="sdpa"`` is the model in plain PyTorch.
            None: the attention op applies Geo-RoPE itself, the 3D RoPE the matching backend.
        qk_norm: per-head RMSNorm of q and k.
        learnable_rope_scale: learned Geo-RoPE frequency scales (see ``GeoRoPE``).
        rope_theta: base of the temporal 3D RoPE.
        time_embed_dim: width of the sinusoidal flow-time embedding.
        num_kv_heads, fused_qkv, qkv_bias: every attention layer's projections (GQA; one qkv
            linear or three; biases), as ``SpatialConcatAttention``.
        causal_frames: the temporal attention is block-causal over frames.
        flat_views: the backbone attends over the tokens of all views of the clip at once
            (flat multi-view token concatenation, ``T * V * L`` tokens) instead of per view
            (``T * L``): each view's tokens keep their own 3D RoPE positions ``(t, row,
            col)`` and a learned per-view embedding is added to the patch embeddings. No
            camera geometry enters this attention; cross-view layers and spatial-concat
            blocks (Geo-RoPE) may still be added on top.
        max_views: rows of the per-view embedding table of ``flat_views`` (an input with
            more views is an error); unused without ``flat_views``.
    """

    latent_channels: int = 16
    patch_size: int = 2
    dim: int = 384
    depth: int = 8
    num_heads: int = 6
    cross_view_layers: tuple[int, ...] = (1, 3, 5, 7)
    spatial_concat_period: int = 4
    text_dim: int = 512
    action_channels: int = 0
    repa_layer: int | None = None
    mlp_ratio: float = 4.0
    attention_backend: str = "auto"
    rope_backend: str | None = None
    qk_norm: bool = True
    learnable_rope_scale: bool = False
    rope_theta: float = 10000.0
    time_embed_dim: int = 256
    num_kv_heads: int | None = None
    fused_qkv: bool = True
    qkv_bias: bool = True
    causal_frames: bool = False
    flat_views: bool = False
    max_views: int = 8

    def __post_init__(self):
        for name in ("latent_channels", "patch_size", "dim", "depth", "num_heads", "text_dim",
                     "time_embed_dim", "max_views"):
            _positive_int(name, getattr(self, name))
        if self.dim % self.num_heads != 0:
            raise ValueError(f"dim={self.dim} must be a multiple of num_heads={self.num_heads}")
        if self.head_dim % 4 != 0 or not 8 <= self.head_dim <= MAX_HEAD_DIM:
            raise ValueError(f"head dim dim/num_heads={self.head_dim} must be a multiple of 4 "
                             f"in [8, {MAX_HEAD_DIM}] (Geo-RoPE halves, 3D RoPE axes, the "
                             "attention op's widest head)")
        if self.time_embed_dim % 2 != 0:
            raise ValueError(f"time_embed_dim must be even, got {self.time_embed_dim}")
        object.__setattr__(self, "cross_view_layers", _check_block_indices(self))
        for name in ("spatial_concat_period", "action_channels"):
            value = getattr(self, name)
            if not _is_int(value) or value < 0:
                raise ValueError(f"{name} must be an int >= 0, got {value!r}")
        check_hidden_width(self.dim, self.mlp_ratio)
        check_positive_real("rope_theta", self.rope_theta)
        check_backend(self.attention_backend)
        check_rope_backend(self.rope_backend, self.attention_backend)
        check_kv_heads(self.num_heads, self.num_kv_heads)
        for name in ("fused_qkv", "qkv_bias", "causal_frames", "flat_views"):
            check_bool(name, getattr(self, name))

    def projections(self) -> dict:
        """The keyword arguments every attention layer's projections take."""
        return dict(num_kv_heads=self.num_kv_heads, fused_qkv=self.fused_qkv,
                    qkv_bias=self.qkv_bias)

    @property
    def head_dim(self) -> int:
        return self.dim // self.num_heads

    def uses_spatial_concat(self, block: int) -> bool:
        """Whether block ``block`` runs spatial-concat instead of temporal attention."""
        period = self.spatial_concat_period
        return period > 0 and (block + 1) % period == 0
