"""The C++ CPU kernels as ``torch.library`` custom ops with fake kernels and autograd, and the
``"cpp"`` backend's entry points (the signatures of ``paiworld.reference``).

``paiworld::geo_rope_cpp`` and ``paiworld::geo_rope_qk_cpp`` with their backward ops
``paiworld::geo_rope_backward_cpp`` / ``paiworld::geo_rope_qk_backward_cpp`` (the rotation by
``-theta``, whose own backward is the rotation by ``+theta``: differentiable again);
``paiworld::rope_cpp`` / ``paiworld::rope_qk_cpp`` (rotary embedding from precomputed angles)
with ``paiworld::rope_backward_cpp`` / ``paiworld::rope_qk_backward_cpp``, built the same way;
and ``paiworld::relation_loss_cpp``, which returns the loss and, when asked, its gradient with
respect to ``f_model`` computed in the same pass (the backward formula scales it by the
upstream gradient). float16, bfloat16, float32 and float64 tokens are supported (math in
float32, float64 for float64).
"""
from __future__ import annotations

import torch

from paiworld._dtypes import compute_dtype
from paiworld.errors import double_backward_error

from .build import extension
from .qk_norm_rope import qk_norm_rope

__all__ = ["geo_rope", "geo_rope_qk", "rope", "rope_qk", "relation_loss", "qk_norm_rope"]


@torch.library.custom_op("paiworld::geo_rope_cpp", mutates_args=(), device_types="cpu")
def _geo_rope_op(x: torch.Tensor, rays: torch.Tensor, pose: torch.Tensor,
                 ray_freqs: torch.Tensor, pose_freqs: torch.Tensor, num_views: int,
                 interleaved: bool) -> torch.Tensor:
    return extension().geo_rope(x, rays, pose, ray_freqs, pose_freqs, num_views, interleaved, False)


@torch.library.custom_op("paiworld::geo_rope_backward_cpp", mutates_args=(), device_types="cpu")
def _geo_rope_backward_op(grad: torch.Tensor, rays: torch.Tensor, pose: torch.Tensor,
                          ray_freqs: torch.Tensor, pose_freqs: torch.Tensor, num_views: int,
                          interleaved: bool) -> torch.Tensor:
    return extension().geo_rope(grad, rays, pose, ray_freqs, pose_freqs, num_views, interleaved,
                                True)


@_geo_rope_op.register_fake
@_geo_rope_backward_op.register_fake
def _geo_rope_fake(x, rays, pose, ray_freqs, pose_freqs, num_views, interleaved):
    return torch.empty_like(x, memory_format=torch.contiguous_format)


def _geo_rope_setup(ctx, inputs, output):
    _, rays, pose, ray_freqs, pose_freqs, num_views, interleaved = inputs
    ctx.save_for_backward(rays, pose, ray_freqs, pose_freqs)
    ctx.num_views, ctx.interleaved = num_views, interleaved


def _geo_rope_grad(ctx, grad):
    # d/dx R(theta) x = R(theta)^T = R(-theta): the backward op; its backward is R(+theta).
    g = _geo_rope_backward_op(grad, *ctx.saved_tensors, ctx.num_views, ctx.interleaved)
    return g, None, None, None, None, None, None


def _geo_rope_backward_grad(ctx, grad):
    g = _geo_rope_op(grad, *ctx.saved_tensors, ctx.num_views, ctx.interleaved)
    return g, None, None, None, None, None, None


_geo_rope_op.register_autograd(_geo_rope_grad, setup_context=_geo_rope_setup)
_geo_rope_backward_op.register_autograd(_geo_rope_backward_grad, setup_context=_geo_rope_setup)


@torch.library.custom_op("paiworld::geo_rope_qk_cpp", mutates_args=(), device_types="cpu")
def _geo_rope_qk_op(q: torch.Tensor, k: torch.Tensor, rays: torch.Tensor, pose: torch.Tensor,
                    ray_freqs: torch.Tensor, pose_freqs: torch.Tensor, num_views: int,
                    interleaved: bool) -> tuple[torch.Tensor, torch.Tensor]:
    return extension().geo_rope_qk(q, k, rays, pose, ray_freqs, pose_freqs, num_views, interleaved,
                              False)


@torch.library.custom_op("paiworld::geo_rope_qk_backward_cpp", mutates_args=(),
                         device_types="cpu")
def _geo_rope_qk_backward_op(grad_q: torch.Tensor, grad_k: torch.Tensor, rays: torch.Tensor,
                             pose: torch.Tensor, ray_freqs: torch.Tensor,
                             pose_freqs: torch.Tensor, num_views: int,
                             interleaved: bool) -> tuple[torch.Tensor, torch.Tensor]:
    return extension().geo_rope_qk(grad_q, grad_k, rays, pose, ray_freqs, pose_freqs, num_views,
                              interleaved, True)


@_geo_rope_qk_op.register_fake
@_geo_rope_qk_backward_op.register_fake
def _geo_rope_qk_fake(q, k, rays, pose, ray_freqs, pose_freqs, num_views, interleaved):
    return (torch.empty_like(q, memory_format=torch.contiguous_format),
            torch.empty_like(k, memory_format=torch.contiguous_format))


def _geo_rope_qk_setup(ctx, inputs, output):
    _, _, rays, pose, ray_freqs, pose_freqs, num_views, interleaved = inputs
    # An output that takes no part in the loss gets grad None (as the reference gives), so
    # only the used one is rotated back.
    ctx.set_materialize_grads(False)
    ctx.save_for_backward(rays, pose, ray_freqs, pose_freqs)
    ctx.num_views, ctx.interleaved = num_views, interleaved


def _rotate_pair(pair_op, single_op, grad_q, grad_k, args):
    """``(grad_q, grad_k)`` rotated by ``pair_op(grad_q, grad_k, *args)`` in one pass, or by
    ``single_op(grad, *args)`` where only one of them is given (the other stays None)."""
    if grad_q is not None and grad_k is not None:
        return tuple(pair_op(grad_q, grad_k, *args))
    return (None if grad_q is None else single_op(grad_q, *args),
            None if grad_k is None else single_op(grad_k, *args))


def _geo_args(ctx):
    return (*ctx.saved_tensors, ctx.num_views, ctx.interleaved)


def _geo_rope_qk_grad(ctx, grad_q, grad_k):
    grads = _rotate_pair(_geo_rope_qk_backward_op, _geo_rope_backward_op, grad_q, grad_k,
                         _geo_args(ctx))
    return (*grads, None, None, None, None, None, None)


def _geo_rope_qk_backward_grad(ctx, grad_q, grad_k):
    grads = _rotate_pair(_geo_rope_qk_op, _geo_rope_op, grad_q, grad_k, _geo_args(ctx))
    return (*grads, None, None, None, None, None, None)


_geo_rope_qk_op.register_autograd(_geo_rope_qk_grad, setup_context=_geo_rope_qk_setup)
_geo_rope_qk_backward_op.register_autograd(_geo_rope_qk_backward_grad,
                                           setup_context=_geo_rope_qk_setup)


# Rotary embedding from precomputed angles: the rotation's derivative in the tokens is the
# rotation by -angle (the backward op), whose own derivative is the rotation by +angle. The
# angles are a constant here (their gradient, sum_h g2 y1 - g1 y2, is not computed).


@torch.library.custom_op("paiworld::rope_cpp", mutates_args=(), device_types="cpu")
def _rope_op(x: torch.Tensor, angles: torch.Tensor, interleaved: bool,
             rotary_dim: int) -> torch.Tensor:
    return extension().rope(x, angles, interleaved, rotary_dim, False)


@torch.library.custom_op("paiworld::rope_backward_cpp", mutates_args=(), device_types="cpu")
def _rope_backward_op(grad: torch.Tensor, angles: torch.Tensor, interleaved: bool,
                      rotary_dim: int) -> torch.Tensor:
    return extension().rope(grad, angles, interleaved, rotary_dim, True)


@_rope_op.register_fake
@_rope_backward_op.register_fake
def _rope_fake(x, angles, interleaved, rotary_dim):
    return torch.empty_like(x, memory_format=torch.contiguous_format)


def _rope_setup(ctx, inputs, output):
    angles, interleaved, rotary_dim = inputs[-3:]
    ctx.save_for_backward(angles)
    ctx.interleaved, ctx.rotary_dim = interleaved, rotary_dim


def _rope_args(ctx):
    return (*ctx.saved_tensors, ctx.interleaved, ctx.rotary_dim)


def _rope_grad(ctx, grad):
    return _rope_backward_op(grad, *_rope_args(ctx)), None, None, None


def _rope_backward_grad(ctx, grad):
    return _rope_op(grad, *_rope_args(ctx)), None, None, None


_rope_op.register_autograd(_rope_grad, setup_context=_rope_setup)
_rope_backward_op.register_autograd(_rope_backward_grad, setup_context=_rope_setup)


@torch.library.custom_op("paiworld::rope_qk_cpp", mutates_args=(), device_types="cpu")
def _rope_qk_op(q: torch.Tensor, k: torch.Tensor, angles: torch.Tensor, interleaved: bool,
                rotary_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    return extension().rope_qk(q, k, angles, interleaved, rotary_dim, False)


@torch.library.custom_op("paiworld::rope_qk_backward_cpp", mutates_args=(), device_types="cpu")
def _rope_qk_backward_op(grad_q: torch.Tensor, grad_k: torch.Tensor, angles: torch.Tensor,
                         interleaved: bool, rotary_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    return extension().rope_qk(grad_q, grad_k, angles, interleaved, rotary_dim, True)


@_rope_qk_op.register_fake
@_rope_qk_backward_op.register_fake
def _rope_qk_fake(q, k, angles, interleaved, rotary_dim):
    return (torch.empty_like(q, memory_format=torch.contiguous_format),
            torch.empty_like(k, memory_format=torch.contiguous_format))


def _rope_qk_setup(ctx, inputs, output):
    # An output that takes no part in the loss gets grad None, so only the used one is
    # rotated back and the other input gets None.
    ctx.set_materialize_grads(False)
    _rope_setup(ctx, inputs, output)


def _rope_qk_grad(ctx, grad_q, grad_k):
    grads = _rotate_pair(_rope_qk_backward_op, _rope_backward_op, grad_q, grad_k,
                         _rope_args(ctx))
    return (*grads, None, None, None)


def _rope_qk_backward_grad(ctx, grad_q, grad_k):
    return (*_rotate_pair(_rope_qk_op, _rope_op, grad_q, grad_k, _rope_args(ctx)), None, None,
            None)


_rope_qk_op.register_autograd(_rope_qk_grad, setup_context=_rope_qk_setup)
_rope_qk_backward_op.register_autograd(_rope_qk_backward_grad, setup_context=_rope_qk_setup)


@torch.library.custom_op("paiworld::relation_loss_cpp", mutates_args=(), device_types="cpu")
def _relation_loss_op(f_model: torch.Tensor, f_teacher: torch.Tensor, anchors: torch.Tensor,
                      beta: float, compute_grad: bool) -> tuple[torch.Tensor, torch.Tensor]:
    return extension().relation_loss(f_model, f_teacher, anchors, beta, compute_grad)


@_relation_loss_op.register_fake
def _relation_loss_fake(f_model, f_teacher, anchors, beta, compute_grad):
    dtype = compute_dtype(f_model.dtype)
    grad_shape = f_model.shape if compute_grad else (0,)
    return f_model.new_empty((), dtype=dtype), f_model.new_empty(grad_shape, dtype=dtype)


def _relation_loss_setup(ctx, inputs, output):
    f_model, _, _, _, compute_grad = inputs
    ctx.save_for_backward(output[1])
    ctx.dtype, ctx.has_grad = f_model.dtype, compute_grad


def _relation_loss_grad(ctx, grad_loss, _grad_of_grad):
    # The kernel computed d loss / d f_model in the forward pass (no M x K matrix is kept, no
    # tile is recomputed); the chain rule only scales it by the upstream gradient.
    if not ctx.has_grad:
        raise RuntimeError("paiworld::relation_loss_cpp ran with compute_grad=False, so it has "
                           "no gradient; call paiworld._cpp.relation_loss with grad enabled")
    if torch.is_grad_enabled():  # the saved gradient is a constant: its own would be zero
        raise double_backward_error("relation_loss", "cpp")
    (grad_unit,) = ctx.saved_tensors
    return (grad_unit * grad_loss).to(ctx.dtype), None, None, None, None


_relation_loss_op.register_autograd(_relation_loss_grad, setup_context=_relation_loss_setup)


def geo_rope(x: torch.Tensor, rays: torch.Tensor, pose: torch.Tensor, ray_freqs: torch.Tensor,
             pose_freqs: torch.Tensor, *, num_views: int, interleaved: bool = True) -> torch.Tensor:
    """Geo-RoPE of ``x`` on the CPU (``paiworld::geo_rope_cpp``); gradients flow to ``x`` only.

    Args:
        x: ``(B, S, H, D)`` float16/bfloat16/float32/float64 CPU tensor, any strides.
        rays: ``(B, S, 3)``, pose: ``(B, num_views, 12)``, ray_freqs / pose_freqs: ``(D/4,)``,
            float32/float64 (converted to the compute dtype).
        num_views: ``V``; interleaved: pair layout, as ``paiworld.reference.geo_rope``.

    Returns:
        ``(B, S, H, D)`` contiguous, ``x.dtype``.
    """
    return _geo_rope_op(x, rays, pose, ray_freqs, pose_freqs, num_views, interleaved)


def geo_rope_qk(q: torch.Tensor, k: torch.Tensor, rays: torch.Tensor, pose: torch.Tensor,
                ray_freqs: torch.Tensor, pose_freqs: torch.Tensor, *, num_views: int,
                interleaved: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Geo-RoPE of q and k in one pass (``paiworld::geo_rope_qk_cpp``).

    Args:
        q, k: ``(B, S, H, D)``, same shape and dtype, any strides (e.g. slices of a packed
            qkv tensor). Other arguments as ``geo_rope``.

    Returns:
        ``(q_rot, k_rot)``, contiguous, in the input dtype.
    """
    return _geo_rope_qk_op(q, k, rays, pose, ray_freqs, pose_freqs, num_views, interleaved)


def _rotary_dim(x: torch.Tensor, rotary_dim: int | None) -> int:
    """``rotary_dim``, defaulting to the head dim (0 for a tensor of no dims: the kernel's
    shape check then names the problem)."""
    if rotary_dim is not None:
        return int(rotary_dim)
    return x.shape[-1] if x.dim() else 0


def rope(x: torch.Tensor, angles: torch.Tensor, *, interleaved: bool = True,
         rotary_dim: int | None = None) -> torch.Tensor:
    """Rotary embedding of ``x`` by precomputed angles on the CPU (``paiworld::rope_cpp``);
    gradients flow to ``x`` only (the angles get none).

    Args:
        x: ``(B, S, H, D)`` float16/bfloat16/float32/float64 CPU tensor, any strides.
        angles: ``(B or 1, S, R/2)`` float32/float64, any strides (a batch of 1 or a stride-0
            ``.expand`` broadcasts over B); converted to the compute dtype (float32, float64
            for float64 ``x``) before cos/sin.
        interleaved: pair ``p`` is channels ``(2p, 2p+1)``; else ``(p, p + R/2)`` (NeoX).
        rotary_dim: ``R``, even, ``2 <= R <= D`` (default D); channels ``R..D-1`` are copied.

    Returns:
        ``(B, S, H, D)`` contiguous, ``x.dtype``, as ``paiworld.reference.rope``.
    """
    return _rope_op(x, angles, interleaved, _rotary_dim(x, rotary_dim))


def rope_qk(q: torch.Tensor, k: torch.Tensor, angles: torch.Tensor, *,
            interleaved: bool = True,
            rotary_dim: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotary embedding of q and k in one pass (``paiworld::rope_qk_cpp``): each token's
    cos/sin are computed once for both. Gradients flow to q and k only; an output that takes
    no part in the loss gives its input a None gradient.

    Args:
        q, k: ``(B, S, H, D)``, same shape and dtype, any strides (e.g. slices of a packed
            qkv tensor). Other arguments as ``rope``.

    Returns:
        ``(q_rot, k_rot)``, contiguous, in the input dtype.
    """
    return _rope_qk_op(q, k, angles, interleaved, _rotary_dim(q, rotary_dim))


def relation_loss(f_model: torch.Tensor, f_teacher: torch.Tensor, anchors: torch.Tensor, *,
                  beta: float = 1.0) -> torch.Tensor:
    """Relation loss on the CPU (``paiworld::relation_loss_cpp``), blocked over rows.

    When ``f_model`` requires grad (and grad mode is on), the kernel computes the gradient in
    the same pass and keeps it, ``(G, M, C1)`` in the compute dtype (float32, float64 for
    float64 ``f_model``), until the backward.

    Args:
        f_model: ``(G, M, C1)`` float16/bfloat16/float32/float64, any strides; gets the
            gradient, anchor rows included.
        f_teacher: ``(G, M, C2)``, a constant. anchors: ``(G, K)`` int64 in ``[0, M)``.
        beta: SmoothL1 threshold (0 is L1).

    Returns:
        0-d float32 loss (float64 for float64 ``f_model``).
    """
    compute_grad = torch.is_grad_enabled() and f_model.requires_grad
    loss, _ = _relation_loss_op(f_model, f_teacher, anchors, float(beta), compute_grad)
    return loss
