"""The Triton Geo-RoPE as ``torch.library`` custom ops (opaque to ``torch.compile``) with
their fake and autograd, and the backend's entry points ``geo_rope`` / ``geo_rope_qk`` (the
signatures of ``paiworld.reference``; inputs validated by ``paiworld.ops``).

``paiworld::geo_rope_triton`` and ``paiworld::geo_rope_qk_triton`` take ``inverse``: the
backward of either is the same op with the opposite rotation, so it is differentiable again
(twice and more). Where no higher-order graph is recorded and nothing is traced
(``direct_backward``), the backward calls the launcher itself, with the same result; where
nothing is traced, the entry points skip the custom op's dispatch (``call_op``: an
``autograd.Function`` with the same forward and backward, or the launcher when no gradient
is needed).
"""
from __future__ import annotations

import torch

from .._launch import autograd_function, call_op, direct_backward
from .launch import geo_rope_forward

__all__ = ["geo_rope", "geo_rope_qk"]


@torch.library.custom_op("paiworld::geo_rope_triton", mutates_args=())
def _geo_rope_op(x: torch.Tensor, rays: torch.Tensor, pose: torch.Tensor,
                 ray_freqs: torch.Tensor, pose_freqs: torch.Tensor, num_views: int,
                 interleaved: bool, inverse: bool) -> torch.Tensor:
    return _launch(x, rays, pose, ray_freqs, pose_freqs, num_views, interleaved, inverse)


@_geo_rope_op.register_fake
def _geo_rope_fake(x, rays, pose, ray_freqs, pose_freqs, num_views, interleaved, inverse):
    return torch.empty(x.shape, dtype=x.dtype, device=x.device)


@torch.library.custom_op("paiworld::geo_rope_qk_triton", mutates_args=())
def _geo_rope_qk_op(q: torch.Tensor, k: torch.Tensor, rays: torch.Tensor, pose: torch.Tensor,
                    ray_freqs: torch.Tensor, pose_freqs: torch.Tensor, num_views: int,
                    interleaved: bool, inverse: bool) -> tuple[torch.Tensor, torch.Tensor]:
    return geo_rope_forward(q, k, rays, pose, ray_freqs, pose_freqs, num_views, interleaved,
                            inverse)


@_geo_rope_qk_op.register_fake
def _geo_rope_qk_fake(q, k, rays, pose, ray_freqs, pose_freqs, num_views, interleaved,
                      inverse):
    return (torch.empty(q.shape, dtype=q.dtype, device=q.device),
            torch.empty(k.shape, dtype=k.dtype, device=k.device))


def _setup_context(ctx, inputs, output):
    *_, rays, pose, ray_freqs, pose_freqs, num_views, interleaved, inverse = inputs
    # An output that takes no part in the loss gets grad None (not a zero tensor), so its
    # backward pass is skipped rather than rotating zeros.
    ctx.set_materialize_grads(False)
    ctx.save_for_backward(rays, pose, ray_freqs, pose_freqs)
    ctx.num_views, ctx.interleaved, ctx.inverse = num_views, interleaved, inverse


def _transposed(ctx, grad: torch.Tensor | None) -> torch.Tensor | None:
    """``R(theta)^T grad``: the same op with the opposite rotation (itself differentiable)."""
    if grad is None:
        return None
    args = (*ctx.saved_tensors, ctx.num_views, ctx.interleaved, not ctx.inverse)
    if direct_backward(grad):
        return _launch(grad, *args)
    return _geo_rope_op(grad, *args)


def _geo_rope_backward(ctx, grad_out):
    return _transposed(ctx, grad_out), None, None, None, None, None, None, None


def _geo_rope_qk_backward(ctx, grad_q, grad_k):
    if grad_q is not None and grad_k is not None:
        args = (*ctx.saved_tensors, ctx.num_views, ctx.interleaved, not ctx.inverse)
        run = geo_rope_forward if direct_backward(grad_q, grad_k) else _geo_rope_qk_op
        dq, dk = run(grad_q, grad_k, *args)
    else:
        dq, dk = _transposed(ctx, grad_q), _transposed(ctx, grad_k)
    return dq, dk, None, None, None, None, None, None, None


_geo_rope_op.register_autograd(_geo_rope_backward, setup_context=_setup_context)
_geo_rope_qk_op.register_autograd(_geo_rope_qk_backward, setup_context=_setup_context)


def _launch(x, rays, pose, ray_freqs, pose_freqs, num_views, interleaved, inverse):
    return geo_rope_forward(x, None, rays, pose, ray_freqs, pose_freqs, num_views, interleaved,
                            inverse)[0]


_GeoRope = autograd_function("_GeoRope", _launch, _setup_context, _geo_rope_backward)
_GeoRopeQK = autograd_function("_GeoRopeQK", geo_rope_forward, _setup_context,
                               _geo_rope_qk_backward)


def geo_rope(
    x: torch.Tensor,
    rays: torch.Tensor,
    pose: torch.Tensor,
    ray_freqs: torch.Tensor,
    pose_freqs: torch.Tensor,
    *,
    num_views: int,
    interleaved: bool = True,
) -> torch.Tensor:
    """Geo-RoPE of one token tensor with the Triton kernel (one launch).

    Args:
        x: ``(B, S, H, D)`` float16/bfloat16/float32, any strides, ``S = num_views * L``,
            ``D % 4 == 0``, ``D <= 256`` (``paiworld.ops`` routes float64 elsewhere).
        rays: ``(B, S, 3)`` float32/float64. pose: ``(B, num_views, 12)`` float32/float64.
        ray_freqs, pose_freqs: ``(D/4,)`` float32/float64.
        num_views: ``V``. interleaved: pairs ``(2p, 2p+1)`` if True, else rotate-half.

    Returns:
        ``(B, S, H, D)`` contiguous, in ``x.dtype``; math in float32. Differentiable in ``x``
        only (the backward is the transposed rotation, by the same kernel): rays, pose and the
        frequencies get no gradient here (``paiworld.ops`` adds theirs where they need one).
    """
    return call_op(_geo_rope_op, _GeoRope, _launch,
                   (x, rays, pose, ray_freqs, pose_freqs, num_views, interleaved, False))


def geo_rope_qk(
    q: torch.Tensor,
    k: torch.Tensor,
    rays: torch.Tensor,
    pose: torch.Tensor,
    ray_freqs: torch.Tensor,
    pose_freqs: torch.Tensor,
    *,
    num_views: int,
    interleaved: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Geo-RoPE of q and k with one geometry, in one kernel launch.

    Args:
        q, k: ``(B, S, H, D)`` of one shape and dtype, float16/bfloat16/float32, each with any
            strides (e.g. slices of a packed ``(B, S, 3, H, D)`` qkv, read without a copy).
        rays, pose, ray_freqs, pose_freqs, num_views, interleaved: as ``geo_rope``.

    Returns:
        ``(q_rot, k_rot)``, contiguous ``(B, S, H, D)`` in the input dtype. Differentiable in q
        and k only (``paiworld.ops`` adds the geometry's gradient); when only one output is used,
        the backward rotates just that gradient.
    """
    return call_op(_geo_rope_qk_op, _GeoRopeQK, geo_rope_forward,
                   (q, k, rays, pose, ray_freqs, pose_freqs, num_views, interleaved, False))
