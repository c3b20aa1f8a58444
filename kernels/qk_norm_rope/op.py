"""The fused RMSNorm + rotary Triton kernels as ``torch.library`` custom ops (opaque to
``torch.compile``) with their fakes and autograd, and the backend's entry point
``qk_norm_rope`` (the signature of ``paiworld.reference.qk_norm_rope``; inputs validated by
``paiworld.ops``).

``paiworld::qk_norm_rope_triton`` saves its inputs (not the normalized tokens: the backward
recomputes the norm, so the forward writes only its outputs); its backward is the op
``paiworld::qk_norm_rope_triton_backward``, which is not differentiable again; where nothing
is traced (``direct_backward``), the backward calls its launcher instead, with the same result;
where nothing is traced, the entry point skips the custom op's dispatch (``call_op``).
"""
from __future__ import annotations

from typing import Optional

import torch

from .._launch import autograd_function, call_op, direct_backward
from .launch import qk_norm_rope_backward, qk_norm_rope_forward

__all__ = ["qk_norm_rope"]

Tensor = torch.Tensor


def _geometry(rays, pose, ray_freqs, pose_freqs, num_views):
    return None if rays is None else (rays, pose, ray_freqs, pose_freqs, num_views)


@torch.library.custom_op("paiworld::qk_norm_rope_triton", mutates_args=())
def _qk_norm_rope_op(q: Tensor, k: Tensor, q_weight: Tensor, k_weight: Tensor, eps: float,
                     angles: Optional[Tensor], rays: Optional[Tensor], pose: Optional[Tensor],
                     ray_freqs: Optional[Tensor], pose_freqs: Optional[Tensor],
                     num_views: int, interleaved: bool) -> tuple[Tensor, Tensor]:
    return _launch(q, k, q_weight, k_weight, eps, angles, rays, pose, ray_freqs, pose_freqs,
                   num_views, interleaved)


def _launch(q, k, q_weight, k_weight, eps, angles, rays, pose, ray_freqs, pose_freqs,
            num_views, interleaved):
    return qk_norm_rope_forward(q, k, q_weight, k_weight, eps, angles,
                                _geometry(rays, pose, ray_freqs, pose_freqs, num_views),
                                interleaved)


@_qk_norm_rope_op.register_fake
def _qk_norm_rope_fake(q, k, q_weight, k_weight, eps, angles, rays, pose, ray_freqs,
                       pose_freqs, num_views, interleaved):
    return q.new_empty(q.shape), k.new_empty(k.shape)


def _launch_backward(grad_q, grad_k, q, k, q_weight, k_weight, eps, angles, rays, pose,
                     ray_freqs, pose_freqs, num_views, interleaved):
    dq, dk, dq_w, dk_w = qk_norm_rope_backward(
        grad_q, grad_k, q, k, q_weight, k_weight, eps, angles,
        _geometry(rays, pose, ray_freqs, pose_freqs, num_views), interleaved)
    return dq, dk, dq_w.to(q_weight.dtype), dk_w.to(k_weight.dtype)


@torch.library.custom_op("paiworld::qk_norm_rope_triton_backward", mutates_args=())
def _qk_norm_rope_backward_op(grad_q: Tensor, grad_k: Tensor, q: Tensor, k: Tensor,
                              q_weight: Tensor, k_weight: Tensor, eps: float,
                              angles: Optional[Tensor], rays: Optional[Tensor],
                              pose: Optional[Tensor], ray_freqs: Optional[Tensor],
                              pose_freqs: Optional[Tensor], num_views: int,
                              interleaved: bool) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    return _launch_backward(grad_q, grad_k, q, k, q_weight, k_weight, eps, angles, rays, pose,
                            ray_freqs, pose_freqs, num_views, interleaved)


@_qk_norm_rope_backward_op.register_fake
def _qk_norm_rope_backward_fake(grad_q, grad_k, q, k, q_weight, k_weight, eps, angles, rays,
                                pose, ray_freqs, pose_freqs, num_views, interleaved):
    return q.new_empty(q.shape), k.new_empty(k.shape), q_weight.new_empty(
        q_weight.shape), k_weight.new_empty(k_weight.shape)


def _setup_context(ctx, inputs, output):
    q, k, q_weight, k_weight, eps, angles, rays, pose, ray_freqs, pose_freqs, num_views, \
        interleaved = inputs
    ctx.save_for_backward(q, k, q_weight, k_weight, angles, rays, pose, ray_freqs, pose_freqs)
    ctx.eps, ctx.num_views, ctx.interleaved = eps, num_views, interleaved


def _backward(ctx, grad_q, grad_k):
    q, k, q_weight, k_weight, angles, rays, pose, ray_freqs, pose_freqs = ctx.saved_tensors
    run = _launch_backward if direct_backward(grad_q, grad_k) else _qk_norm_rope_backward_op
    dq, dk, dq_w, dk_w = run(grad_q, grad_k, q, k, q_weight, k_weight, ctx.eps, angles, rays,
                             pose, ray_freqs, pose_freqs, ctx.num_views, ctx.interleaved)
    return dq, dk, dq_w, dk_w, None, None, None, None, None, None, None, None


_qk_norm_rope_op.register_autograd(_backward, setup_context=_setup_context)
_QkNormRope = autograd_function("_QkNormRope", _launch, _setup_context, _backward)


def qk_norm_rope(q: Tensor, k: Tensor, q_weight: Tensor, k_weight: Tensor, *, eps: float = 1e-6,
                 angles: Tensor | None = None, rays: Tensor | None = None,
                 pose: Tensor | None = None, ray_freqs: Tensor | None = None,
                 pose_freqs: Tensor | None = None, num_views: int | None = None,
                 interleaved: bool = True) -> tuple[Tensor, Tensor]:
    """RMSNorm of every head of q and k, then their rotation, in one launch each way.

    Args:
        q: ``(B, S, H, D)``, k: ``(B, S, H_k, D)``, float16/bfloat16/float32, one dtype, any
            strides (slices of a packed qkv are read in place).
        q_weight, k_weight: ``(D,)``, any stride. eps: the norm's epsilon.
        angles: ``(B, S, D/2)`` float32/float64 (batch may be a stride-0 broadcast), or None.
        rays ``(B, S, 3)``, pose ``(B, V, 12)``, ray_freqs / pose_freqs ``(D/4,)``, num_views:
            the geometry when ``angles`` is None.
        interleaved: pair layout.

    Returns:
        ``(q_out, k_out)``, contiguous, in q's dtype; differentiable in q, k and the weights
        (float32 accumulation of the weight gradients, deterministic).
    """
    # The kernels read the weights as contiguous (D,) rows; a strided one is copied (D values).
    return call_op(_qk_norm_rope_op, _QkNormRope, _launch,
                   (q, k, q_weight.contiguous(), k_weight.contiguous(), float(eps), angles, rays,
                    pose, ray_freqs, pose_freqs, 1 if num_views is None else num_views,
                    interleaved))
