"""Reference cross-view attention: softmax attention of Geo-RoPE(q) against Geo-RoPE(k).

``out = softmax(scale * q_r k_r^T + mask) v`` over all ``S = V * L`` tokens of a batch entry,
``lse = logsumexp(scale * q_r k_r^T + mask)`` per query, natural log. The optional mask works
on groups of ``group_size`` consecutive tokens (the tokens of a view, or of a frame):
``group_mask[..., i, j]`` lets group ``i`` attend to group ``j``, ``causal_groups`` keeps
``j <= i``; a query whose keys are all masked gets ``out = 0`` and ``lse = -inf``, and sends no
gradient. k and v may have fewer heads than q (GQA): query head ``h`` reads kv head
``h // (H / H_kv)``. Materialises ``S x S``: it is the definition, not a fast path.
"""
from __future__ import annotations

import math

import torch

from paiworld._dtypes import compute_dtype
from paiworld.geometry import geo_rope_frequencies

from .geo_rope import geo_rope_qk

__all__ = ["cross_view_attention", "token_mask", "allowed_groups"]


def allowed_groups(S: int, group_size: int, group_mask: torch.Tensor | None,
                   causal_groups: bool, device) -> torch.Tensor:
    """Which group may attend to which: bool ``(B or 1, G, G)``, ``G = S / group_size``,
    from ``group_mask`` (``(G, G)`` or ``(B, G, G)``, or None: all) and ``causal_groups``
    (``j <= i``)."""
    G = S // group_size
    allowed = torch.ones(1, G, G, dtype=torch.bool, device=device)
    if group_mask is not None:
        allowed = allowed & (group_mask if group_mask.dim() == 3 else group_mask.unsqueeze(0))
    if causal_groups:
        allowed = allowed & torch.ones(G, G, dtype=torch.bool, device=device).tril()
    return allowed


def token_mask(S: int, group_size: int | None, group_mask: torch.Tensor | None,
               causal_groups: bool, device) -> torch.Tensor | None:
    """Which query token may attend to which key token: bool ``(B or 1, S, S)``, or None
    when nothing is masked (see ``allowed_groups``)."""
    if group_mask is None and not causal_groups:
        return None
    allowed = allowed_groups(S, group_size, group_mask, causal_groups, device)
    return allowed.repeat_interleave(group_size, 1).repeat_interleave(group_size, 2)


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
    group_size: int | None = None,
    group_mask: torch.Tensor | None = None,
    causal_groups: bool = False,
):
    """Joint attention of all views of a frame, with Geo-RoPE on q and k.

    Args:
        q: ``(B, S, H, D)`` float16/bfloat16/float32/float64. k, v: ``(B, S, H_kv, D)``,
            ``H % H_kv == 0``, q's dtype.
        num_views: ``V``; ``S % V == 0``.
        rays: ``(B, S, 3)``, pose: ``(B, V, 12)``, ray_freqs/pose_freqs: ``(D/4,)`` (both
            ``None``: ``paiworld.geo_rope_frequencies(D)``), or all ``None`` for plain
            attention.
        softmax_scale: defaults to ``1/sqrt(D)``.
        return_lse: also return the log-sum-exp.
        group_size, group_mask, causal_groups: the group mask (see the module docstring);
            ``group_mask`` ``(G, G)`` or ``(B, G, G)`` bool with ``G = S / group_size``.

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
    per_kv = q.shape[2] // k.shape[2]
    qh = q.to(cd).transpose(1, 2)
    kh = k.to(cd).transpose(1, 2).repeat_interleave(per_kv, dim=1)
    vh = v.to(cd).transpose(1, 2).repeat_interleave(per_kv, dim=1)
    scores = (qh @ kh.transpose(-1, -2)) * scale
    allowed = token_mask(q.shape[1], group_size, group_mask, causal_groups, q.device)
    if allowed is None:
        lse = torch.logsumexp(scores, dim=-1)
        out = torch.exp(scores - lse.unsqueeze(-1)) @ vh
    else:
        allowed = allowed.unsqueeze(1)  # (B or 1, 1, S, S): every head alike
        empty = ~allowed.any(dim=-1, keepdim=True)
        # Masked scores are -inf; a row with no key at all is computed on zeros instead (a
        # finite softmax), then its probabilities, lse and so its gradients are zeroed.
        scores = scores.masked_fill(~allowed, -math.inf).masked_fill(empty, 0.0)
        lse = torch.logsumexp(scores, dim=-1, keepdim=True)
        out = torch.exp(scores - lse).masked_fill(empty, 0.0) @ vh
        lse = lse.masked_fill(empty, -math.inf).squeeze(-1)
    out = out.transpose(1, 2).to(out_dtype)
    return (out, lse) if return_lse else out
