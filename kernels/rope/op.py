"""The Triton angle-RoPE as ``torch.library`` custom ops (opaque to ``torch.compile``) with
their fake and autograd, and the backend's entry points ``rope`` / ``rope_qk`` (the signatures
of ``paiworld.reference.rope``; inputs validated by ``paiworld.ops``).

``paiworld::rope_triton`` and ``paiworld::rope_qk_triton`` take ``inverse``: the backward of
either is the same op with the opposite rotation, so it is differentiable again. Where no
higher-order graph is recorded and nothing is traced (``direct_backward``), the backward calls
the launcher itself, with the same result; where nothing is traced, the entry points skip the
custom op's dispatch (``call_op``).
"""
from __future__ import annotations

import torch

from .._launch import autograd_function, call_op, direct_backward
from .launch import rope_forward

__all__ = ["rope", "rope_qk"]


@torch.library.custom_op("paiworld::rope_triton", mutates_args=())
def _rope_op(x: torch.Tensor, angles: torch.Tensor, rotary_dim: int, interleaved: bool,
             inverse: bool) -> torch.Tensor:
    return _launch(x, angles, rotary_dim, interleaved, inverse)


def _launch(x, angles, rotary_dim, interleaved, inverse):
    return rope_forward(x, None, angles, rotary_dim, interleaved, inverse)[0]


@_rope_op.register_fake
def _rope_fake(x, angles, rotary_dim, interleaved, inverse):
    return torch.empty(x.shape, dtype=x.dtype, device=x.device)


@torch.library.custom_op("paiworld::rope_qk_triton", mutates_args=())
def _rope_qk_op(q: torch.Tensor, k: torch.Tensor, angles: torch.Tensor, rotary_dim: int,
                interleaved: bool, inverse: bool) -> tuple[torch.Tensor, torch.Tensor]:
    return rope_forward(q, k, angles, rotary_dim, interleaved, inverse)


@_rope_qk_op.register_fake
def _rope_qk_fake(q, k, angles, rotary_dim, interleaved, inverse):
    return (torch.empty(q.shape, dtype=q.dtype, device=q.device),
            torch.empty(k.shape, dtype=k.dtype, device=k.device))


def _setup_context(ctx, inputs, output):
    *_, angles, rotary_dim, interleaved, inverse = inputs
    # An output that takes no part in the loss gets grad None, and its rotation is skipped.
    ctx.set_materialize_grads(False)
    ctx.save_for_backward(angles)
    ctx.rotary_dim, ctx.interleaved, ctx.inverse = rotary_dim, interleaved, inverse


def _transposed(ctx, grad: torch.Tensor | None) -> torch.Tensor | None:
    """``R(a)^T grad``: the same op with the opposite rotation (itself differentiable)."""
    if grad is None:
        return None
    args = (*ctx.saved_tensors, ctx.rotary_dim, ctx.interleaved, not ctx.inverse)
    if direct_backward(grad):
        return _launch(grad, *args)
    return _rope_op(grad, *args)


def _rope_backward(ctx, grad_out):
    return _transposed(ctx, grad_out), None, None, None, None


def _rope_qk_backward(ctx, grad_q, grad_k):
    if grad_q is not None and grad_k is not None:
        args = (*ctx.saved_tensors, ctx.rotary_dim, ctx.interleaved, not ctx.inverse)
        run = rope_forward if direct_backward(grad_q, grad_k) else _rope_qk_op
        dq, dk = run(grad_q, grad_k, *args)
    else:
        dq, dk = _transposed(ctx, grad_q), _transposed(ctx, grad_k)
    return dq, dk, None, None, None, None


_rope_op.register_autograd(_rope_backward, setup_context=_setup_context)
_rope_qk_op.register_autograd(_rope_qk_backward, setup_context=_setup_context)
_Rope = autograd_function("_Rope", _launch, _setup_context, _rope_backward)
_RopeQK = autograd_function("_RopeQK", rope_forward, _setup_context, _rope_qk_backward)


def rope(x: torch.Tensor, angles: torch.Tensor, *, interleaved: bool = True,
         rotary_dim: int | None = None) -> torch.Tensor:
    """Rotary embedding of one token tensor by precomputed angles (one launch).

    Args:
        x: ``(B, S, H, D)`` float16/bfloat16/float32, any strides.
        angles: ``(B, S, R/2)`` float32/float64, any strides (expand a batch of 1).
        interleaved: pairs ``(2p, 2p+1)`` if True, else ``(p, p + R/2)``.
        rotary_dim: ``R`` (default D), even, ``<= D``; channels ``R ..`` are copied.

    Returns:
        ``(B, S, H, D)`` contiguous, in ``x.dtype``; math in float32. Differentiable in ``x``
        (the transposed rotation, by the same kernel); the angles get no gradient here
        (``paiworld.ops`` adds theirs where they need one).
    """
    R = x.shape[-1] if rotary_dim is None else rotary_dim
    return call_op(_rope_op, _Rope, _launch, (x, angles, R, interleaved, False))


def rope_qk(q: torch.Tensor, k: torch.Tensor, angles: torch.Tensor, *, interleaved: bool = True,
            rotary_dim: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``rope`` of q and k with one set of angles, in one launch: ``(q_rot, k_rot)``, each
    contiguous ``(B, S, H, D)`` in the input dtype; q and k of one shape and dtype, each with
    any strides. Differentiable as ``rope``; when only one output is used, the backward rotates
    just that gradient."""
    R = q.shape[-1] if rotary_dim is None else rotary_dim
    return call_op(_rope_qk_op, _RopeQK, rope_forward, (q, k, angles, R, interleaved, False))
