"""A small configurable multi-view flow-matching DiT: patchify, AdaLN time/text conditioning,
temporal / spatial-concat / cross-view attention blocks, unpatchify."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from paiworld.ops._validation import MAX_HEAD_DIM, check_bool

from .attention import (CrossViewAttention, SpatialConcatAttention, TemporalAttention,
                        _check_cameras)
from .cameras import Cameras
from .layers import (AdaLNModulation, FeedForward, check_backend, check_channels, check_cond,
                     check_heads, check_hidden_width, check_kv_heads, check_positive_real,
                     check_rope_backend, modulate)

__all__ = ["MultiViewDiTConfig", "MultiViewDiTBlock", "MultiViewDiT", "timestep_embedding"]


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def timestep_embedding(s: torch.Tensor, dim: int, *, scale: float = 1000.0,
                       max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding ``[cos(scale s w_i), sin(scale s w_i)]`` of flow time.

    ``w_i = max_period ** (-i / (dim/2))``; ``scale`` maps ``s in [0, 1]`` to the usual
    ``[0, 1000]`` diffusion-step range.

    Args:
        s: ``(B,)`` flow time (any shape: ``(B, T)`` per frame).
        dim: even embedding width.

    Returns:
        ``(*s.shape, dim)`` float32.
    """
    if not _is_int(dim):
        raise TypeError(f"dim must be an int, got {type(dim).__name__}")
    if dim < 2 or dim % 2 != 0:
        raise ValueError(f"dim must be even and >= 2, got {dim}")
    half = dim // 2
    freqs = torch.exp(-math.log(max_period)
                      * torch.arange(half, device=s.device, dtype=torch.float32) / half)
    args = (s.float() * scale)[..., None] * freqs
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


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

    def __post_init__(self):
        for name in ("latent_channels", "patch_size", "dim", "depth", "num_heads", "text_dim",
                     "time_embed_dim"):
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
        for name in ("fused_qkv", "qkv_bias", "causal_frames"):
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


class MultiViewDiTBlock(nn.Module):
    """One multi-view DiT block on tokens ``(B, T, V, L, C)``.

    ``x += g1 * attn(modulate(LN(x)))`` where ``attn`` is per-view ``TemporalAttention``
    (tokens regrouped to ``(B*V, T, L, C)``) or, with ``spatial_concat``, the joint
    ``SpatialConcatAttention`` over the views of each frame; then, with ``cross_view``, a
    ``CrossViewAttention`` layer; then ``x += g2 * MLP(modulate(LN(x)))``. All
    shift/scale/gate vectors come from zero-initialised linears of ``cond``: the block is the
    identity at init.

    Args:
        dim, num_heads: width and heads.
        cond_dim: width of ``cond (B, cond_dim)``, or ``(B, T, cond_dim)`` per frame.
        mlp_ratio: MLP hidden width over ``dim``.
        spatial_concat: spatial-concat attention instead of temporal attention.
        cross_view: add a ``CrossViewAttention`` layer.
        qk_norm, learnable_rope_scale, backend, rope_backend: as ``SpatialConcatAttention``.
        rope_theta: base of the temporal 3D RoPE.
        causal_frames: block-causal temporal attention (``TemporalAttention(causal=True)``).
        projections: ``num_kv_heads``/``fused_qkv``/``qkv_bias`` of every attention layer.
    """

    def __init__(self, dim: int, num_heads: int, cond_dim: int, *, mlp_ratio: float = 4.0,
                 spatial_concat: bool = False, cross_view: bool = False, qk_norm: bool = True,
                 learnable_rope_scale: bool = False, rope_theta: float = 10000.0,
                 backend: str = "auto", rope_backend: str | None = None,
                 causal_frames: bool = False, projections: dict | None = None):
        super().__init__()
        check_heads(dim, num_heads, min_head_dim=4 if spatial_concat else 8)
        hidden = check_hidden_width(dim, mlp_ratio)
        self.dim, self.cond_dim = dim, cond_dim
        self.spatial_concat = spatial_concat
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.modulation = AdaLNModulation(cond_dim, dim, 6)
        proj = projections or {}
        if spatial_concat:
            self.attn = SpatialConcatAttention(dim, num_heads, qk_norm=qk_norm,
                                               learnable_rope_scale=learnable_rope_scale,
                                               backend=backend, rope_backend=rope_backend,
                                               **proj)
        else:
            self.attn = TemporalAttention(dim, num_heads, qk_norm=qk_norm,
                                          rope_theta=rope_theta, backend=backend,
                                          rope_backend=rope_backend, causal=causal_frames,
                                          **proj)
        self.cross_view = (CrossViewAttention(dim, num_heads, cond_dim, qk_norm=qk_norm,
                                              learnable_rope_scale=learnable_rope_scale,
                                              backend=backend, rope_backend=rope_backend,
                                              **proj)
                           if cross_view else None)
        self.mlp = FeedForward(dim, hidden)

    def forward(self, x: torch.Tensor, cond: torch.Tensor, cameras: Cameras, *,
                frame_offset: int = 0, view_mask: torch.Tensor | None = None) -> torch.Tensor:
        """``x (B, T, V, L, C)``, ``cond (B, cond_dim)`` or ``(B, T, cond_dim)``, ``cameras`` on
        the token grid (``h*w = L``) -> ``(B, T, V, L, C)``. ``frame_offset``: see
        ``TemporalAttention``; ``view_mask``: see ``SpatialConcatAttention.forward`` (the
        joint attention and the cross-view layer)."""
        check_channels("x", x, 5, "(B, T, V, L, C)", self.dim, "the module's dim")
        B, T, V, L, C = x.shape
        check_cond(cond, B, self.cond_dim, frames=T)
        _check_cameras(cameras, B, T, V, L)
        shift1, scale1, gate1, shift2, scale2, gate2 = self.modulation(cond, 5)
        h = modulate(self.norm1(x), shift1, scale1)
        if self.spatial_concat:
            h = self.attn(h, cameras, view_mask)
        else:
            per_view = h.permute(0, 2, 1, 3, 4).reshape(B * V, T, L, C)
            per_view = self.attn(per_view, cameras.grid_hw, frame_offset=frame_offset)
            h = per_view.reshape(B, V, T, L, C).permute(0, 2, 1, 3, 4)
        x = x + gate1 * h
        if self.cross_view is not None:
            x = self.cross_view(x, cond, cameras, view_mask)
        return x + gate2 * self.mlp(modulate(self.norm2(x), shift2, scale2))


class MultiViewDiT(nn.Module):
    """Multi-view flow-matching DiT: latent ``(B, V, C, T, h, w)`` -> velocity, same shape.

    Pipeline: action maps concatenated to the latent on channels; ``p x p`` patches of every
    frame and view embedded by a linear layer into tokens ``(B, T, V, L, dim)``
    (``L = (h/p)(w/p)``, row-major); ``cond = MLP(timestep_embedding(s)) + MLP(text)``;
    ``depth`` ``MultiViewDiTBlock``s (cross-view layers at ``config.cross_view_layers``,
    spatial-concat every ``config.spatial_concat_period`` blocks); a final AdaLN LayerNorm and
    a zero-initialised linear back to patches; unpatchify.

    Args:
        config: a ``MultiViewDiTConfig``.
    """

    def __init__(self, config: MultiViewDiTConfig):
        super().__init__()
        if not isinstance(config, MultiViewDiTConfig):
            raise TypeError(f"config must be a MultiViewDiTConfig, got {type(config).__name__}")
        self.config = c = config
        p2 = c.patch_size ** 2
        self.patch_embed = nn.Linear(p2 * (c.latent_channels + c.action_channels), c.dim)
        self.time_embed = nn.Sequential(nn.Linear(c.time_embed_dim, c.dim), nn.SiLU(),
                                        nn.Linear(c.dim, c.dim))
        self.text_embed = nn.Sequential(nn.Linear(c.text_dim, c.dim), nn.SiLU(),
                                        nn.Linear(c.dim, c.dim))
        self.blocks = nn.ModuleList(
            MultiViewDiTBlock(c.dim, c.num_heads, c.dim, mlp_ratio=c.mlp_ratio,
                              spatial_concat=c.uses_spatial_concat(i),
                              cross_view=i in c.cross_view_layers, qk_norm=c.qk_norm,
                              learnable_rope_scale=c.learnable_rope_scale,
                              rope_theta=c.rope_theta, backend=c.attention_backend,
                              rope_backend=c.rope_backend, causal_frames=c.causal_frames,
                              projections=c.projections())
            for i in range(c.depth))
        self.final_norm = nn.LayerNorm(c.dim, elementwise_affine=False, eps=1e-6)
        self.final_modulation = AdaLNModulation(c.dim, c.dim, 2)
        self.final_linear = nn.Linear(c.dim, p2 * c.latent_channels)
        nn.init.zeros_(self.final_linear.weight)
        nn.init.zeros_(self.final_linear.bias)

    def patchify(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, V, C, T, h, w)`` -> ``(B, T, V, L, p*p*C)``, patch features ``(py, px, c)``."""
        B, V, C, T, h, w = x.shape
        p = self.config.patch_size
        x = x.reshape(B, V, C, T, h // p, p, w // p, p).permute(0, 3, 1, 4, 6, 5, 7, 2)
        return x.reshape(B, T, V, (h // p) * (w // p), p * p * C)

    def unpatchify(self, tokens: torch.Tensor, grid_hw: tuple[int, int]) -> torch.Tensor:
        """``(B, T, V, L, p*p*C)`` on a ``grid_hw`` token grid -> ``(B, V, C, T, h, w)``."""
        B, T, V, _, width = tokens.shape
        p = self.config.patch_size
        gh, gw = grid_hw
        C = width // (p * p)
        x = tokens.reshape(B, T, V, gh, gw, p, p, C).permute(0, 2, 7, 1, 3, 5, 4, 6)
        return x.reshape(B, V, C, T, gh * p, gw * p)

    def _check_inputs(self, latent, s, text, cameras, action_maps) -> torch.Tensor:
        c = self.config
        if not isinstance(latent, torch.Tensor):
            raise TypeError(f"latent must be a torch.Tensor, got {type(latent).__name__}")
        if latent.dim() != 6:
            raise ValueError(f"latent must have shape (B, V, C, T, h, w) (6 dims), got "
                             f"{tuple(latent.shape)}")
        if latent.shape[2] != c.latent_channels:
            raise ValueError(f"latent must have {c.latent_channels} channels "
                             f"(config.latent_channels), got {latent.shape[2]}")
        B, V, _, T, h, w = latent.shape
        p = c.patch_size
        if h % p or w % p:
            raise ValueError(f"latent grid (h, w)=({h}, {w}) must be divisible by "
                             f"patch_size={p}")
        if not isinstance(cameras, Cameras):
            raise TypeError(f"cameras must be paiworld.nn.Cameras, got {type(cameras).__name__}")
        if (cameras.B, cameras.T, cameras.V) != (B, T, V) or cameras.grid_hw != (h // p, w // p):
            raise ValueError(f"cameras (B={cameras.B}, T={cameras.T}, V={cameras.V}, grid_hw="
                             f"{cameras.grid_hw}) must match the latent (B={B}, T={T}, V={V}) "
                             f"and its token grid {(h // p, w // p)}")
        if not isinstance(s, torch.Tensor):
            raise TypeError(f"s must be a torch.Tensor, got {type(s).__name__}")
        if s.dim() == 0:
            s = s.expand(B)
        if tuple(s.shape) not in ((B,), (B, T)):
            raise ValueError(f"s must have shape (B,) = ({B},) or, per frame, (B, T) = "
                             f"{(B, T)}, got {tuple(s.shape)}")
        if not isinstance(text, torch.Tensor) or tuple(text.shape) != (B, c.text_dim):
            raise ValueError(f"text must have shape (B, text_dim) = {(B, c.text_dim)}, got "
                             f"{tuple(text.shape) if isinstance(text, torch.Tensor) else text!r}")
        if c.action_channels == 0:
            if action_maps is not None:
                raise ValueError("action_maps given but config.action_channels is 0")
        else:
            expected = (B, V, c.action_channels, T, h, w)
            if not isinstance(action_maps, torch.Tensor) or tuple(action_maps.shape) != expected:
                raise ValueError(f"action_maps must have shape (B, V, A, T, h, w) = {expected}, "
                                 f"got {None if action_maps is None else tuple(action_maps.shape)}")
        return s

    def forward(self, latent: torch.Tensor, s: torch.Tensor, text: torch.Tensor,
                cameras: Cameras, *, action_maps: torch.Tensor | None = None,
                return_features: bool = False, frame_offset: int = 0,
                view_mask: torch.Tensor | None = None):
        """Predict the flow velocity.

        Args:
            latent: ``(B, V, C, T, h, w)`` noisy latent ``z_s``.
            s: ``(B,)`` (or 0-d) flow time in ``[0, 1]`` (1 is pure noise), or ``(B, T)``, one
                per frame (the AdaLN conditioning is then per frame).
            text: ``(B, text_dim)`` pooled text embedding.
            cameras: ``Cameras`` with ``B, T, V`` of the latent on the token grid
                ``(h/p, w/p)``.
            action_maps: ``(B, V, A, T, h, w)`` when ``config.action_channels = A > 0``
                (``render_action_maps`` with ``out_hw=(h, w)``), else None.
            return_features: also return block ``config.repa_layer``'s output.
            frame_offset: global index of the first frame (frame sharding; see
                ``TemporalAttention``).
            view_mask: bool ``(V, V)`` or ``(B, V, V)``, which views see which in the joint
                and cross-view attention (None: all; see ``SpatialConcatAttention.forward``).

        Returns:
            velocity ``(B, V, C, T, h, w)`` in the parameters' dtype (the inputs are cast
            to it; ``s`` is embedded in float32 first); with
            ``return_features`` also ``features (B, T*N, dim)``, ``N = V*L``, frames
            contiguous, each frame view-major (the layout of ``ops.latent_3d_repa_loss``).
        """
        c = self.config
        if return_features and c.repa_layer is None:
            raise ValueError("return_features=True needs config.repa_layer")
        s = self._check_inputs(latent, s, text, cameras, action_maps)
        B, V, _, T, h, w = latent.shape
        grid_hw = (h // c.patch_size, w // c.patch_size)
        dtype = self.patch_embed.weight.dtype  # compute dtype: bf16 under FSDP2 mixed precision
        x = latent.to(dtype)
        if action_maps is not None:
            x = torch.cat([x, action_maps.to(dtype)], 2)
        x = self.patch_embed(self.patchify(x))
        text_cond = self.text_embed(text.to(x.dtype))
        cond = self.time_embed(timestep_embedding(s, c.time_embed_dim).to(x.dtype))
        cond = cond + (text_cond if s.dim() == 1 else text_cond.unsqueeze(1))
        features = None
        for i, block in enumerate(self.blocks):
            x = block(x, cond, cameras, frame_offset=frame_offset, view_mask=view_mask)
            if return_features and i == c.repa_layer:
                features = x.reshape(B, -1, c.dim)
        shift, scale = self.final_modulation(cond, 5)
        velocity = self.unpatchify(self.final_linear(modulate(self.final_norm(x), shift, scale)),
                                   grid_hw)
        return (velocity, features) if return_features else velocity
