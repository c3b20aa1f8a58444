"""Reference per-head RMSNorm followed by rotary embedding of q and k, written for clarity.

For each token and head of ``x`` (q or k), with ``w`` the norm's weight ``(D,)``:

    n = x * rsqrt(mean(x^2 over D) + eps) * w,    y = R n

where ``R`` rotates pairs by precomputed ``angles`` (``paiworld.reference.rope``: pairs
``(2p, 2p+1)`` or ``(p, p + D/2)``) or by Geo-RoPE's angles from camera geometry
(``paiworld.reference.geo_rope``: pairs ``(2p, 2p+1)`` or rotate-half within each half). The
whole chain computes in float32 (float64 for float64 tokens) and rounds once, at the output;
an unfused RMSNorm then RoPE rounds the normalized tokens in between as well.
"""
from __future__ import annotations

import torch

from paiworld._dtypes import compute_dtype

from .geo_rope import apply_rotation, geo_rope_angles
from .rope import rope

__all__ = ["qk_norm_rope", "rms_norm_heads"]


def rms_norm_heads(x: torch.Tensor, weight: torch.Tensor, eps: float) -> torch.Tensor:
    """``x * rsqrt(mean(x^2, -1) + eps) * weight`` of ``x (..., D)`` in its compute dtype
    (float32, float64 for float64), weight ``(D,)`` of any float dtype."""
    cd = compute_dtype(x.dtype)
    x = x.to(cd)
    return x * torch.rsqrt(x.square().mean(-1, keepdim=True) + eps) * weight.to(cd)


def qk_norm_rope(
    q: torch.Tensor,
    k: torch.Tensor,
    q_weight: torch.Tensor,
    k_weight: torch.Tensor,
    *,
    eps: float = 1e-6,
    angles: torch.Tensor | None = None,
    rays: torch.Tensor | None = None,
    pose: torch.Tensor | None = None,
    ray_freqs: torch.Tensor | None = None,
    pose_freqs: torch.Tensor | None = None,
    num_views: int | None = None,
    interleaved: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """RMSNorm of every head of q and k, then their rotation.

    Args:
        q, k: ``(B, S, H, D)`` (k may have its own head count).
        q_weight, k_weight: ``(D,)``.
        angles: ``(B or 1, S, D/2)`` float32/float64, or None when geometry is given.
        rays ``(B, S, 3)``, pose ``(B, V, 12)``, ray_freqs / pose_freqs ``(D/4,)``, num_views
            ``V``: Geo-RoPE's geometry, or all None when ``angles`` is given.
        interleaved: the pair layout of either rotation.

    Returns:
        ``(q_out, k_out)`` in the tokens' dtype, shapes of q and k.
    """
    cd = compute_dtype(q.dtype)
    nq, nk = rms_norm_heads(q, q_weight, eps), rms_norm_heads(k, k_weight, eps)
    if angles is not None:
        a = angles.to(cd)
        yq, yk = (rope(n, a, interleaved=interleaved) for n in (nq, nk))
    else:
        a = geo_rope_angles(rays, pose, ray_freqs, pose_freqs, num_views, cd)
        yq, yk = (apply_rotation(n, a, interleaved) for n in (nq, nk))
    return yq.to(q.dtype), yk.to(k.dtype)
