"""Reference cross-view attention: softmax attention of Geo-RoPE(q) against Geo-RoPE(k).

``out = softmax(scale * q_r k_r^T) v`` over all ``S = V * L`` tokens of a group (no mask),
``lse = logsumexp(scale * q_r k_r^T)`` per query, natural log. Materialises ``S x S``: it is
the definition, not a fast path.
"""
from __future__ import annotations

import math

import torch

from paiworld._dtypes import compute_dtype
from paiworld.geometry import geo_rope_frequencies

from .geo_rope import geo_rope_qk

__all__ = ["cross_view_attention"]


def cross_view_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    *,
    num_views: int,
    rays: torch.Tensor | None = None,
    pose: torch.Tensor | None = None,
    ray_freqs: torch.Tensor | None = None,
    pose_freqs: torch.Tensor | None = None,
    interleaved: bool = True,
    softmax_scale: float | None = None,
    return_lse: bool = False,
):
    """Joint attention of all views of a frame, with Geo-RoPE on q and k.

    Args:
        q, k, v: ``(B, S, H, D)`` float16/bfloat16/float32/float64, one dtype.
        num_views: ``V``; ``S % V == 0``.
        rays: ``(B, S, 3)``, pose: ``(B, V, 12)``, ray_freqs/pose_freqs: ``(D/4,)`` (both
            ``None``: ``paiworld.geo_rope_frequencies(D)``), or all ``None`` for plain
            attention.
        softmax_scale: defaults to ``1/sqrt(D)``.
        return_lse: also return the log-sum-exp.

    Returns:
        ``out (B, S, H, D)`` in ``q.dtype``; with ``return_lse`` also ``lse (B, H, S)``,
        float32 (float64 for float64 inputs), natural log.
    """
    cd = compute_dtype(q.dtype)
    out_dtype = q.dtype
    if rays is not None:
        if ray_freqs is None and pose_freqs is None:
            ray_freqs, pose_freqs = geo_rope_frequencies(q.shape[-1], device=q.device)
        q, k = geo_rope_qk(q.to(cd), k.to(cd), rays, pose, ray_freqs, pose_freqs,
                           num_views=num_views, interleaved=interleaved)
    scale = 1.0 / math.sqrt(q.shape[-1]) if softmax_scale is None else softmax_scale
    qh = q.to(cd).transpose(1, 2)
    kh = k.to(cd).transpose(1, 2)
    vh = v.to(cd).transpose(1, 2)
    scores = (qh @ kh.transpose(-1, -2)) * scale
    lse = torch.logsumexp(scores, dim=-1)
    out = (torch.exp(scores - lse.unsqueeze(-1)) @ vh).transpose(1, 2).to(out_dtype)
    return (out, lse) if return_lse else out
