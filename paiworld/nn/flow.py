"""Rectified-flow training loss and Euler sampler (``s = 0`` data, ``s = 1`` noise).

Path ``z_s = (1 - s) z0 + s eps``; its velocity ``dz/ds = eps - z0`` is the regression target.
Any model called as ``model(z_s, s, **model_kwargs)`` works (``MultiViewDiT`` with
``text=..., cameras=..., action_maps=...``).
"""
from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F

from paiworld._dtypes import compute_dtype

__all__ = ["flow_matching_loss", "euler_sample"]


def flow_matching_loss(model: Callable, z0: torch.Tensor, *, s: torch.Tensor | None = None,
                       noise: torch.Tensor | None = None,
                       generator: torch.Generator | None = None,
                       return_features: bool = False, **model_kwargs):
    """Flow-matching MSE: ``mean((model(z_s, s) - (eps - z0))^2)``.

    Args:
        model: ``model(z_s, s, **model_kwargs) -> velocity`` of ``z0``'s shape; with
            ``return_features`` it is called with ``return_features=True`` and must return
            ``(velocity, features)``.
        z0: ``(B, ...)`` clean latents (e.g. ``(B, V, C, T, h, w)``), floating point.
        s: ``(B,)`` flow times; default uniform in ``[0, 1)``, drawn from ``generator``.
        noise: ``eps`` of ``z0``'s shape; default standard normal from ``generator`` (drawn
            after ``s``).
        generator: source of the default ``s`` and ``noise`` (on the generator's device, then
            moved to ``z0``'s), so a seeded generator reproduces a step.
        return_features: also return the model's features (for REPA).
        **model_kwargs: passed to ``model``.

    Returns:
        ``loss`` (0-d float32, float64 for float64 ``z0``), or ``(loss, features)``.
    """
    if not isinstance(z0, torch.Tensor) or not z0.is_floating_point() or z0.dim() < 1:
        raise TypeError("z0 must be a floating-point tensor of shape (B, ...)")
    B = z0.shape[0]
    gen_device = generator.device if generator is not None else z0.device
    if s is None:
        s = torch.rand(B, generator=generator, device=gen_device, dtype=z0.dtype).to(z0.device)
    elif not isinstance(s, torch.Tensor):
        raise TypeError(f"s must be a torch.Tensor or None, got {type(s).__name__}")
    elif tuple(s.shape) != (B,):
        raise ValueError(f"s must have shape (B,) = ({B},), got {tuple(s.shape)}")
    if noise is None:
        noise = torch.randn(z0.shape, generator=generator, device=gen_device,
                            dtype=z0.dtype).to(z0.device)
    elif not isinstance(noise, torch.Tensor):
        raise TypeError(f"noise must be a torch.Tensor or None, got {type(noise).__name__}")
    elif noise.shape != z0.shape:
        raise ValueError(f"noise must have z0's shape {tuple(z0.shape)}, got {tuple(noise.shape)}")
    s_b = s.to(z0.dtype).reshape(B, *([1] * (z0.dim() - 1)))
    z_s = (1 - s_b) * z0 + s_b * noise
    target = noise - z0
    if return_features:
        velocity, features = model(z_s, s, return_features=True, **model_kwargs)
    else:
        velocity = model(z_s, s, **model_kwargs)
    cd = compute_dtype(z0.dtype)
    loss = F.mse_loss(velocity.to(cd), target.to(cd))
    return (loss, features) if return_features else loss


@torch.no_grad()
def euler_sample(model: Callable, noise: torch.Tensor, num_steps: int,
                 **model_kwargs) -> torch.Tensor:
    """Integrate ``dz/ds = model(z, s)`` from ``s = 1`` (``z = noise``) to ``s = 0``.

    Uniform grid ``s_i = 1 - i / num_steps``; step ``z <- z + (s_{i+1} - s_i) model(z, s_i)``
    with ``s_i`` passed as a ``(B,)`` tensor of ``noise``'s dtype. Runs without autograd.

    Args:
        model: ``model(z, s, **model_kwargs) -> velocity`` of ``z``'s shape.
        noise: ``(B, ...)`` the sample at ``s = 1``.
        num_steps: number of Euler steps, ``>= 1``.

    Returns:
        the sample at ``s = 0``, shape and dtype of ``noise``.
    """
    if not isinstance(num_steps, int) or isinstance(num_steps, bool) or num_steps < 1:
        raise ValueError(f"num_steps must be an int >= 1, got {num_steps!r}")
    z = noise
    B = noise.shape[0]
    for i in range(num_steps):
        s_now = 1.0 - i / num_steps
        s_next = 1.0 - (i + 1) / num_steps
        s = torch.full((B,), s_now, dtype=noise.dtype, device=noise.device)
        z = z + (s_next - s_now) * model(z, s, **model_kwargs).to(z.dtype)
    return z
