"""Reference rotary embedding from precomputed angles, written for clarity.

Pair ``p < R/2`` of a head (``R = rotary_dim <= D``, even) turns by ``angles[b, s, p]``: with
``interleaved`` it is channels ``(2p, 2p+1)`` (RoFormer, Wan, Cosmos' 3D RoPE), otherwise
``(p, p + R/2)`` (rotate-half: GPT-NeoX, TransformerEngine, Liger). A pair ``(x1, x2)``
becomes ``(x1 cos - x2 sin, x1 sin + x2 cos)``; channels ``R .. D-1`` pass through unchanged.
The derivative in ``x`` is the rotation by ``-angle``; in the angle it is
``sum_h (g2 y1 - g1 y2)``.
"""
from __future__ import annotations

import torch

from paiworld._dtypes import compute_dtype

__all__ = ["rope", "rope_qk", "rope_pairs", "pair_angle_grad", "rope_angle_grad"]


def rope_pairs(x: torch.Tensor, rotary_dim: int, interleaved: bool):
    """``(x1, x2, rest)``: the pairs' channels ``(..., R/2)`` each and the pass-through
    channels ``(..., D - R)`` of ``x (..., D)``."""
    rotary, rest = x[..., :rotary_dim], x[..., rotary_dim:]
    if interleaved:
        return rotary[..., 0::2], rotary[..., 1::2], rest
    half = rotary_dim // 2
    return rotary[..., :half], rotary[..., half:], rest


def _merge(y1: torch.Tensor, y2: torch.Tensor, rest: torch.Tensor,
           interleaved: bool) -> torch.Tensor:
    rotary = (torch.stack([y1, y2], dim=-1).flatten(-2) if interleaved
              else torch.cat([y1, y2], dim=-1))
    return torch.cat([rotary, rest.to(rotary.dtype)], dim=-1)


def rope(x: torch.Tensor, angles: torch.Tensor, *, interleaved: bool = True,
         rotary_dim: int | None = None) -> torch.Tensor:
    """Rotary embedding of ``x (B, S, H, D)`` by ``angles (B or 1, S, R/2)`` (float32/float64).

    Returns ``(B, S, H, D)`` in ``x.dtype``, computed in float32 (float64 for float64 ``x``);
    the first ``R = rotary_dim`` (default D) channels rotated, the rest unchanged.
    """
    R = x.shape[-1] if rotary_dim is None else rotary_dim
    cd = compute_dtype(x.dtype)
    a = angles.to(cd).unsqueeze(2)                                    # (B or 1, S, 1, R/2)
    cos, sin = torch.cos(a), torch.sin(a)
    x1, x2, rest = rope_pairs(x.to(cd), R, interleaved)
    return _merge(x1 * cos - x2 * sin, x1 * sin + x2 * cos, rest, interleaved).to(x.dtype)


def rope_qk(q: torch.Tensor, k: torch.Tensor, angles: torch.Tensor, *,
            interleaved: bool = True,
            rotary_dim: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(rope(q, angles), rope(k, angles))``, shapes and dtypes as ``rope``."""
    return (rope(q, angles, interleaved=interleaved, rotary_dim=rotary_dim),
            rope(k, angles, interleaved=interleaved, rotary_dim=rotary_dim))


def pair_angle_grad(x1: torch.Tensor, x2: torch.Tensor, g1: torch.Tensor, g2: torch.Tensor,
                    angles: torch.Tensor) -> torch.Tensor:
    """``dL/d angles (B, S, P)`` in ``angles.dtype`` of pairs ``(x1, x2)`` ``(B, S, H, P)``
    rotated by ``angles``, given the gradients ``(g1, g2)`` of the rotated pairs:
    ``y1 = x1 cos - x2 sin`` and ``y2 = x1 sin + x2 cos`` give ``dy1/da = -y2`` and
    ``dy2/da = y1``, so ``dL/da = sum_h (g2 y1 - g1 y2)``. Built from differentiable ops."""
    a = angles.unsqueeze(2)
    cos, sin = torch.cos(a), torch.sin(a)
    x1, x2, g1, g2 = (t.to(angles.dtype) for t in (x1, x2, g1, g2))
    return (g2 * (x1 * cos - x2 * sin) - g1 * (x1 * sin + x2 * cos)).sum(dim=2)


def rope_angle_grad(x: torch.Tensor, angles: torch.Tensor, grad: torch.Tensor,
                    interleaved: bool, rotary_dim: int) -> torch.Tensor:
    """``dL/d angles (B, S, R/2)`` of ``y = rope(x, angles)`` given ``grad = dL/dy``
    ``(B, S, H, D)`` (``pair_angle_grad`` of the rotated pairs)."""
    x1, x2, _ = rope_pairs(x, rotary_dim, interleaved)
    g1, g2, _ = rope_pairs(grad, rotary_dim, interleaved)
    return pair_angle_grad(x1, x2, g1, g2, angles)
