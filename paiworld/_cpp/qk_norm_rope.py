"""The C++ per-head RMSNorm + rotary kernels as ``torch.library`` custom ops with fakes and
autograd, and the ``"cpp"`` backend's ``qk_norm_rope`` (the signature of
``paiworld.reference.qk_norm_rope``; inputs validated by ``paiworld.ops``).

``paiworld::qk_norm_rope_cpp`` rotates by angles; for Geo-RoPE the wrapper builds the angles
from the geometry first (``paiworld.reference.geo_rope_angles``, ``(B, S, D/2)`` in the
compute dtype) and passes Geo-RoPE's pair layout. Its backward,
``paiworld::qk_norm_rope_backward_cpp``, gives dq, dk and both weights' gradients and is not
differentiable again.
"""
from __future__ import annotations

import torch

from paiworld._dtypes import compute_dtype
from paiworld.reference.geo_rope import geo_rope_angles

from .build import extension

__all__ = ["qk_norm_rope"]

Tensor = torch.Tensor
# The kernels' pair layouts: interleaved; rotate-half (p, p + D/2); Geo-RoPE's rotate-half.
_INTERLEAVED, _ROTATE_HALF, _GEO_HALVES = 0, 1, 2


@torch.library.custom_op("paiworld::qk_norm_rope_cpp", mutates_args=(), device_types="cpu")
def _op(q: Tensor, k: Tensor, q_weight: Tensor, k_weight: Tensor, eps: float, angles: Tensor,
        layout: int) -> tuple[Tensor, Tensor]:
    return extension().qk_norm_rope(q, k, q_weight, k_weight, eps, angles, layout)


@_op.register_fake
def _fake(q, k, q_weight, k_weight, eps, angles, layout):
    return (torch.empty_like(q, memory_format=torch.contiguous_format),
            torch.empty_like(k, memory_format=torch.contiguous_format))


@torch.library.custom_op("paiworld::qk_norm_rope_backward_cpp", mutates_args=(),
                         device_types="cpu")
def _backward_op(grad_q: Tensor, grad_k: Tensor, q: Tensor, k: Tensor, q_weight: Tensor,
                 k_weight: Tensor, eps: float, angles: Tensor,
                 layout: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    dq, dk, dq_w, dk_w = extension().qk_norm_rope_backward(
        grad_q.contiguous(), grad_k.contiguous(), q, k, q_weight, k_weight, eps, angles, layout)
    return dq, dk, dq_w.to(q_weight.dtype), dk_w.to(k_weight.dtype)


@_backward_op.register_fake
def _backward_fake(grad_q, grad_k, q, k, q_weight, k_weight, eps, angles, layout):
    return (torch.empty_like(q, memory_format=torch.contiguous_format),
            torch.empty_like(k, memory_format=torch.contiguous_format),
            torch.empty_like(q_weight), torch.empty_like(k_weight))


def _setup(ctx, inputs, output):
    q, k, q_weight, k_weight, eps, angles, layout = inputs
    ctx.save_for_backward(q, k, q_weight, k_weight, angles)
    ctx.eps, ctx.layout = eps, layout


def _grad(ctx, grad_q, grad_k):
    q, k, q_weight, k_weight, angles = ctx.saved_tensors
    dq, dk, dq_w, dk_w = _backward_op(grad_q, grad_k, q, k, q_weight, k_weight, ctx.eps, angles,
                                      ctx.layout)
    return dq, dk, dq_w, dk_w, None, None, None


_op.register_autograd(_grad, setup_context=_setup)


def qk_norm_rope(q: Tensor, k: Tensor, q_weight: Tensor, k_weight: Tensor, *, eps: float = 1e-6,
                 angles: Tensor | None = None, rays: Tensor | None = None,
                 pose: Tensor | None = None, ray_freqs: Tensor | None = None,
                 pose_freqs: Tensor | None = None, num_views: int | None = None,
                 interleaved: bool = True) -> tuple[Tensor, Tensor]:
    """RMSNorm of every head of q and k, then their rotation, on the CPU.

    Args:
        q: ``(B, S, H, D)``, k: ``(B, S, H_k, D)``, float16/bfloat16/float32/float64, one
            dtype, any strides. q_weight, k_weight: ``(D,)``. eps: the norm's epsilon.
        angles: ``(B or 1, S, D/2)`` float32/float64, or None with the geometry: rays
            ``(B, S, 3)``, pose ``(B, V, 12)``, ray_freqs / pose_freqs ``(D/4,)``, num_views.
        interleaved: pair layout.

    Returns:
        ``(q_out, k_out)``, contiguous, in q's dtype; differentiable in q, k and the weights.
    """
    if angles is None:
        angles = geo_rope_angles(rays, pose, ray_freqs, pose_freqs, num_views,
                                 compute_dtype(q.dtype))
        layout = _INTERLEAVED if interleaved else _GEO_HALVES
    else:
        layout = _INTERLEAVED if interleaved else _ROTATE_HALF
    return _op(q, k, q_weight, k_weight, float(eps), angles, layout)
