"""Gradients of the geometry (rays, pose, frequency ladders, or precomputed angles) for the
kernel backends.

The Triton and C++ Geo-RoPE kernels differentiate the tokens only. When a geometry tensor
requires grad, the kernel still rotates the tokens (and its backward still rotates their
gradient), and the geometry's gradient is assembled here in PyTorch: the angles are built by
the reference's ``geo_rope_angles`` (so autograd carries their gradient to rays, pose and the
frequencies), and ``_AngleGradient``, an identity on the rotated tokens, gives the angles
``dL/d theta = sum_h (g2 y1 - g1 y2)`` in the backward. Every backend thus returns the
reference's gradients; the extra cost (the angles, one rotation of the saved inputs in the
backward) is paid only on this path.
"""
from __future__ import annotations

from typing import Callable

import torch

from paiworld._dtypes import compute_dtype
from paiworld.reference.geo_rope import geo_rope_angles, rotation_angle_grad
from paiworld.reference.rope import rope_angle_grad

__all__ = ["geometry_requires_grad", "rotate_with_geometry_grad", "rotate_with_angle_grad"]


def geometry_requires_grad(*geometry: torch.Tensor | None) -> bool:
    """Whether autograd records and any of the geometry tensors requires grad."""
    return torch.is_grad_enabled() and any(g is not None and g.requires_grad for g in geometry)


class _AngleGradient(torch.autograd.Function):
    """``(angles, interleaved, rotary_dim, x_1..x_n, y_1..y_n) -> (y_1..y_n)`` unchanged,
    where ``y_i`` is ``x_i`` rotated by ``angles``; the backward passes each ``dL/dy_i``
    through to ``y_i`` (whose own backward, the kernel's, gives ``dL/dx_i``) and adds up the
    angles' gradient. ``rotary_dim`` None is Geo-RoPE's pair layout, an int the angle RoPE's
    (``paiworld.reference.rope``). The angle gradient is recomputed from the saved inputs in
    the compute dtype rather than from the rounded outputs, so 16-bit tokens get the
    reference's accuracy."""

    @staticmethod
    def forward(ctx, angles, interleaved, rotary_dim, *tokens_and_rotated):
        n = len(tokens_and_rotated) // 2
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(angles, *tokens_and_rotated[:n])
        ctx.interleaved, ctx.rotary_dim = interleaved, rotary_dim
        return tuple(y.view_as(y) for y in tokens_and_rotated[n:])

    @staticmethod
    def backward(ctx, *grads):
        angles, *tokens = ctx.saved_tensors
        d_angles = None
        for x, g in zip(tokens, grads):
            if g is None:
                continue
            d = (rotation_angle_grad(x, angles, g, ctx.interleaved) if ctx.rotary_dim is None
                 else rope_angle_grad(x, angles, g, ctx.interleaved, ctx.rotary_dim))
            d_angles = d if d_angles is None else d_angles + d
        return (d_angles, None, None, *(None for _ in tokens), *grads)


def rotate_with_geometry_grad(
    impl: Callable,
    tokens: tuple[torch.Tensor, ...],
    rays: torch.Tensor,
    pose: torch.Tensor,
    ray_freqs: torch.Tensor,
    pose_freqs: torch.Tensor,
    *,
    num_views: int,
    interleaved: bool,
) -> tuple[torch.Tensor, ...]:
    """``impl(*tokens, rays, pose, ray_freqs, pose_freqs, ...)`` (a kernel backend's
    ``geo_rope`` or ``geo_rope_qk``, differentiable in the tokens) with gradients to whichever
    of rays ``(B, S, 3)``, pose ``(B, V, 12)`` and the frequencies ``(D/4,)`` require grad.
    Returns the rotated tokens as a tuple, each ``(B, S, H, D)`` in the tokens' dtype."""
    detached = (rays.detach(), pose.detach(), ray_freqs.detach(), pose_freqs.detach())
    rotated = impl(*tokens, *detached, num_views=num_views, interleaved=interleaved)
    rotated = rotated if isinstance(rotated, tuple) else (rotated,)
    angles = geo_rope_angles(rays, pose, ray_freqs, pose_freqs, num_views,
                             compute_dtype(tokens[0].dtype))
    return _AngleGradient.apply(angles, interleaved, None, *tokens, *rotated)


def rotate_with_angle_grad(
    impl: Callable,
    tokens: tuple[torch.Tensor, ...],
    angles: torch.Tensor,
    *,
    interleaved: bool,
    rotary_dim: int,
) -> tuple[torch.Tensor, ...]:
    """``impl(*tokens, angles, ...)`` (a kernel backend's ``rope`` or ``rope_qk``,
    differentiable in the tokens) with the gradient of ``angles (B, S, R/2)``, which requires
    grad. Returns the rotated tokens as a tuple, each ``(B, S, H, D)`` in the tokens' dtype."""
    rotated = impl(*tokens, angles.detach(), interleaved=interleaved, rotary_dim=rotary_dim)
    rotated = rotated if isinstance(rotated, tuple) else (rotated,)
    angles = angles.to(compute_dtype(tokens[0].dtype))
    return _AngleGradient.apply(angles, interleaved, rotary_dim, *tokens, *rotated)
