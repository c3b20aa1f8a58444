"""A small configurable multi-view flow-matching DiT: patchify, AdaLN time/text conditioning,
temporal / spatial-concat / cross-view attention blocks (or, with ``flat_views``, attention
over all views' tokens), unpatchify."""
from __future__ import annotations

import math

import torch
from torch import nn

from .attention import (CrossViewAttention, SpatialConcatAttention, TemporalAttention,
                        _check_cameras)
from .cameras import Cameras
from .dit_config import MultiViewDiTConfig, _is_int
from .layers import (AdaLNModulation, FeedForward, check_channels, check_cond, check_heads,
                     check_hidden_width, modulate)

__all__ = ["MultiViewDiTConfig", "MultiViewDiTBlock", "MultiViewDiT", "timestep_embedding"]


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


class MultiViewDiTBlock(nn.Module):
    """One multi-view DiT block on tokens ``(B, T, V, L, C)``.

    ``x += g1 * attn(modulate(LN(x)))`` where ``attn`` is per-view ``TemporalAttention``
    (tokens regrouped to ``(B*V, T, L, C)``) or, with ``spatial_concat``, the joint
    ``SpatialConcatAttention`` over the views of each frame; then, with ``cross_view``, a
    ``CrossViewAttention`` layer; then ``x += g2 * MLP(modulate(LN(x)))``. With
    ``flat_views`` the temporal attention spans all views of the clip (tokens regrouped to
    ``(B, T, V*L, C)``, flat multi-view concatenation) instead of one view at a time. All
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
        flat_views: the temporal attention over all views' tokens at once.
        projections: ``num_kv_heads``/``fused_qkv``/``qkv_bias`` of every attention layer.
    """

    def __init__(self, dim: int, num_heads: int, cond_dim: int, *, mlp_ratio: float = 4.0,
                 spatial_concat: bool = False, cross_view: bool = False, qk_norm: bool = True,
                 learnable_rope_scale: bool = False, rope_theta: float = 10000.0,
                 backend: str = "auto", rope_backend: str | None = None,
                 causal_frames: bool = False, flat_views: bool = False,
                 projections: dict | None = None):
        super().__init__()
        check_heads(dim, num_heads, min_head_dim=4 if spatial_concat else 8)
        hidden = check_hidden_width(dim, mlp_ratio)
        self.dim, self.cond_dim = dim, cond_dim
        self.spatial_concat, self.flat_views = spatial_concat, flat_views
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
        elif self.flat_views:
            flat = self.attn(h.reshape(B, T, V * L, C), cameras.grid_hw,
                             frame_offset=frame_offset, num_views=V)
            h = flat.reshape(B, T, V, L, C)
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
                              flat_views=c.flat_views, projections=c.projections())
            for i in range(c.depth))
        # flat_views: each view's identity, N(0, 0.02) as ViT position embeddings start.
        self.view_embed = (nn.Parameter(torch.randn(c.max_views, c.dim) * 0.02)
                           if c.flat_views else None)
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
        if c.flat_views and V > c.max_views:
            raise ValueError(f"latent has V={V} views, more than config.max_views="
                             f"{c.max_views} (the rows of the flat_views view embedding)")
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
        if self.view_embed is not None:
            x = x + self.view_embed[:V].to(x.dtype)[:, None, :]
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
