"""Attention layers of the multi-view DiT.

- ``SpatialConcatAttention``: joint self-attention over all views of a frame (their token
  grids concatenated, ``S = V * L``) with Geo-RoPE, through ``ops.cross_view_attention``.
- ``TemporalAttention``: per-view self-attention over the ``T * L`` tokens of a view's clip
  with a 3D ``(t, h, w)`` RoPE; its ``attend`` method is the swappable attention core.
- ``CrossViewAttention``: the gated (AdaLN-Zero) residual cross-view layer around the joint
  attention: an exact identity at init, so it can be added to a pretrained single-view model.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from paiworld import ops
from paiworld.ops._validation import check_bool

from .cameras import Cameras
from .layers import (AdaLNModulation, QKVProjection, check_backend, check_channels, check_cond,
                     check_heads, check_positive_real, check_rope_backend, modulate)
from .rope import GeoRoPE, Rope3D

__all__ = ["SpatialConcatAttention", "TemporalAttention", "CrossViewAttention"]


def _check_tokens(x: torch.Tensor, ndim: int, layout: str, dim: int) -> None:
    check_channels("x", x, ndim, layout, dim, "the module's dim")


def _check_cameras(cameras, B: int, T: int, V: int, L: int) -> None:
    if not isinstance(cameras, Cameras):
        raise TypeError(f"cameras must be paiworld.nn.Cameras, got {type(cameras).__name__}")
    if (cameras.B, cameras.T, cameras.V) != (B, T, V) or cameras.num_tokens != L:
        raise ValueError(f"cameras (B={cameras.B}, T={cameras.T}, V={cameras.V}, h*w="
                         f"{cameras.num_tokens}) do not match x (B={B}, T={T}, V={V}, L={L})")


def _frame_view_mask(view_mask, B: int, T: int, V: int) -> torch.Tensor | None:
    """A per-sample view mask ``(V, V)`` / ``(B, V, V)`` as the op's group mask of the ``B*T``
    frames: ``(V, V)`` as given, ``(B, V, V)`` repeated over each sample's frames."""
    if view_mask is None:
        return None
    if not isinstance(view_mask, torch.Tensor):
        raise TypeError(f"view_mask must be a torch.Tensor, got {type(view_mask).__name__}")
    if view_mask.dtype != torch.bool or tuple(view_mask.shape) not in ((V, V), (B, V, V)):
        raise ValueError(f"view_mask must be bool of shape (V, V) = {(V, V)} or (B, V, V) = "
                         f"{(B, V, V)}, got {view_mask.dtype} {tuple(view_mask.shape)}")
    return view_mask if view_mask.dim() == 2 else view_mask.repeat_interleave(T, dim=0)


class SpatialConcatAttention(nn.Module):
    """Joint self-attention over the ``V * L`` tokens of each frame, with Geo-RoPE.

    ``qkv -> RMSNorm(q), RMSNorm(k) -> ops.cross_view_attention(Geo-RoPE from the cameras)
    -> output projection``; no norm, gate or residual (the caller adds them). With ``qk_norm``
    the head norms and Geo-RoPE run as one op (``ops.qk_norm_rope``, on the rotation's
    backend; not with learnable frequencies), then the tokens attend without geometry. Else,
    with a fixed frequency ladder and no ``rope_backend``, the rotation runs inside the
    attention op (fused on the triton backend); else q and k are rotated first by
    ``GeoRoPE``.

    Args:
        dim: model width ``C``; ``num_heads`` must divide it, ``D = C / H`` a multiple of 4.
        num_heads: ``H``.
        qk_norm: per-head RMSNorm of q and k.
        learnable_rope_scale: see ``GeoRoPE``.
        backend: ``ops.cross_view_attention`` backend (``"auto"``, ``"triton"``, ``"cpp"``,
            ``"sdpa"``, ``"reference"``).
        rope_backend: an ``ops.geo_rope_qk`` backend to rotate q and k with before the
            attention (e.g. ``"reference"`` with ``backend="sdpa"``: plain PyTorch Geo-RoPE,
            then SDPA); None lets the attention op rotate them.
        num_kv_heads, fused_qkv, qkv_bias: the projections (``QKVProjection``'s
            ``num_kv_heads``, ``fused``, ``bias``): GQA, and the layouts of pretrained weights.
    """

    def __init__(self, dim: int, num_heads: int, *, qk_norm: bool = True,
                 learnable_rope_scale: bool = False, backend: str = "auto",
                 rope_backend: str | None = None, num_kv_heads: int | None = None,
                 fused_qkv: bool = True, qkv_bias: bool = True):
        super().__init__()
        self.backend = check_backend(backend)
        check_heads(dim, num_heads)
        self.dim = dim
        self.qkv = QKVProjection(dim, num_heads, num_kv_heads=num_kv_heads, qk_norm=qk_norm,
                                 fused=fused_qkv, bias=qkv_bias)
        self.rotate_first = learnable_rope_scale or rope_backend is not None
        self.rope = GeoRoPE(self.qkv.head_dim, learnable_rope_scale,
                            backend=check_rope_backend(rope_backend, backend))
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, cameras: Cameras,
                view_mask: torch.Tensor | None = None) -> torch.Tensor:
        """``x (B, T, V, L, C)``, ``cameras`` with the same ``B, T, V`` and ``h*w = L``
        -> ``(B, T, V, L, C)``.

        ``view_mask``: None (every view attends to every view), or bool ``(V, V)`` / ``(B, V,
        V)``, True where view ``i`` attends to view ``j`` (neighbours only; an absent view's
        column False, and its row too: its tokens then come out zero).
        """
        _check_tokens(x, 5, "(B, T, V, L, C)", self.dim)
        B, T, V, L, C = x.shape
        _check_cameras(cameras, B, T, V, L)
        mask = _frame_view_mask(view_mask, B, T, V)
        q, k, v = self.qkv.project(x.reshape(B * T, V * L, C))
        groups = dict(group_size=L, group_mask=mask) if mask is not None else {}
        norms = self.qkv.norms()
        if self.rotate_first or (norms is not None and self.rope.fuses_norms()):
            q, k = self.rope(q, k, cameras, norms=norms)
            out = ops.cross_view_attention(q, k, v, num_views=V, backend=self.backend, **groups)
        else:
            q, k = self.qkv.q_norm(q), self.qkv.k_norm(k)  # Identity without qk_norm
            ray_freqs, pose_freqs = self.rope.frequencies()
            out = ops.cross_view_attention(q, k, v, num_views=V, rays=cameras.rays(),
                                           pose=cameras.pose(), ray_freqs=ray_freqs,
                                           pose_freqs=pose_freqs,
                                           interleaved=self.rope.interleaved,
                                           backend=self.backend, **groups)
        return self.proj(out.reshape(B, T, V, L, C))


class TemporalAttention(nn.Module):
    """Per-view self-attention over the ``T * L`` tokens of each view's clip, with 3D RoPE.

    Input is ``(B*V, T, L, C)``: one row per (sample, view), the frame dim explicit. The
    pipeline is ``qkv -> RMSNorm(q), RMSNorm(k) -> Rope3D -> attend -> output projection``.
    ``attend(q, k, v, frame_tokens)`` is softmax attention over the ``T * L`` tokens (the op
    ``ops.cross_view_attention`` with one view and no geometry), with ``causal`` over frames
    (each frame's tokens attend to their own and earlier frames, as an autoregressive world
    model does); a sequence-parallel variant overrides it (e.g. all-to-all over heads, or ring
    attention over frame shards) and passes ``frame_offset`` so the 3D RoPE positions stay
    global.

    Args:
        dim, num_heads, qk_norm, backend: as ``SpatialConcatAttention``.
        rope_theta: base of the 3D RoPE.
        rope_backend: the ``ops.rope_qk`` backend of the 3D RoPE (None: the one matching
            ``backend``).
        causal: block-causal attention over frames.
        num_kv_heads, fused_qkv, qkv_bias: as ``SpatialConcatAttention``.
    """

    def __init__(self, dim: int, num_heads: int, *, qk_norm: bool = True,
                 rope_theta: float = 10000.0, backend: str = "auto",
                 rope_backend: str | None = None, causal: bool = False,
                 num_kv_heads: int | None = None, fused_qkv: bool = True,
                 qkv_bias: bool = True):
        super().__init__()
        self.backend = check_backend(backend)
        # Rope3D's default axes need d_h = d_w = 2 * (D // 6) >= 2, so D >= 8.
        check_heads(dim, num_heads, min_head_dim=8)
        check_bool("causal", causal)
        self.dim, self.causal = dim, causal
        self.qkv = QKVProjection(dim, num_heads, num_kv_heads=num_kv_heads, qk_norm=qk_norm,
                                 fused=fused_qkv, bias=qkv_bias)
        self.rope = Rope3D(self.qkv.head_dim, theta=check_positive_real("rope_theta", rope_theta),
                           backend=check_rope_backend(rope_backend, backend))
        self.proj = nn.Linear(dim, dim)

    def attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
               frame_tokens: int) -> torch.Tensor:
        """Softmax attention of ``q (B*V, T*L, H, D)`` and ``k, v (B*V, T*L, H_kv, D)``
        -> ``(B*V, T*L, H, D)``; ``frame_tokens`` is ``L`` (the causal groups)."""
        groups = dict(group_size=frame_tokens, causal_groups=True) if self.causal else {}
        return ops.cross_view_attention(q, k, v, num_views=1, backend=self.backend, **groups)

    def forward(self, x: torch.Tensor, grid_hw: Sequence[int], *, frame_offset: int = 0,
                num_views: int = 1) -> torch.Tensor:
        """``x (B*V, T, L, C)`` with ``L = h*w`` of ``grid_hw`` -> ``(B*V, T, L, C)``.

        ``frame_offset``: global index of the first frame of ``x`` (0 unless frames are
        sharded), used for the temporal RoPE positions. ``num_views``: with ``V > 1`` a row
        holds the ``L = V*h*w`` tokens of all views of each frame (view-major: flat multi-view
        concatenation), every view at the same ``(t, row, col)`` positions.
        """
        _check_tokens(x, 4, "(B*V, T, L, C)", self.dim)
        N, T, L, C = x.shape
        expected = num_views * grid_hw[0] * grid_hw[1]
        if L != expected:
            raise ValueError(f"x has L={L} tokens per frame, num_views={num_views} views of "
                             f"grid_hw={tuple(grid_hw)} have {expected}")
        q, k, v = self.qkv.project(x.reshape(N, T * L, C))
        q, k = self.rope(q, k, T, grid_hw, frame_offset=frame_offset, num_views=num_views,
                         norms=self.qkv.norms())
        out = self.attend(q, k, v, L)
        return self.proj(out.reshape(N, T, L, C))


class CrossViewAttention(nn.Module):
    """Geometry-aware cross-view attention as a gated residual layer (AdaLN-Zero).

    ``x + gate * SpatialConcatAttention(LayerNorm(x) * (1 + scale) + shift, cameras)`` with
    ``(shift, scale, gate) = Linear(SiLU(cond))``; the linear is zero at init, so the layer is
    exactly the identity at step 0 and a pretrained single-view model is unchanged.

    Args:
        dim: model width ``C``; ``num_heads`` must divide it, ``D = C / H`` a multiple of 4.
        num_heads: ``H``.
        cond_dim: width of the conditioning vector ``cond (B, cond_dim)`` (or per frame
            ``(B, T, cond_dim)``).
        qk_norm, learnable_rope_scale, backend, rope_backend, num_kv_heads, fused_qkv,
            qkv_bias: as ``SpatialConcatAttention``.
    """

    def __init__(self, dim: int, num_heads: int, cond_dim: int, *, qk_norm: bool = True,
                 learnable_rope_scale: bool = False, backend: str = "auto",
                 rope_backend: str | None = None, num_kv_heads: int | None = None,
                 fused_qkv: bool = True, qkv_bias: bool = True):
        super().__init__()
        check_heads(dim, num_heads)
        self.dim, self.cond_dim = dim, cond_dim
        self.norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.modulation = AdaLNModulation(cond_dim, dim, 3)
        self.attn = SpatialConcatAttention(dim, num_heads, qk_norm=qk_norm,
                                           learnable_rope_scale=learnable_rope_scale,
                                           backend=backend, rope_backend=rope_backend,
                                           num_kv_heads=num_kv_heads, fused_qkv=fused_qkv,
                                           qkv_bias=qkv_bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor, cameras: Cameras,
                view_mask: torch.Tensor | None = None) -> torch.Tensor:
        """``x (B, T, V, L, C)``, ``cond (B, cond_dim)`` or ``(B, T, cond_dim)``, ``cameras``
        (``B, T, V``, ``h*w = L``), ``view_mask`` (see ``SpatialConcatAttention.forward``)
        -> ``(B, T, V, L, C)``."""
        _check_tokens(x, 5, "(B, T, V, L, C)", self.dim)
        check_cond(cond, x.shape[0], self.cond_dim, frames=x.shape[1])
        shift, scale, gate = self.modulation(cond, 5)
        return x + gate * self.attn(modulate(self.norm(x), shift, scale), cameras, view_mask)
