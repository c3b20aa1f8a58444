"""A clear error for second-order gradients through a kernel that has none.

PyTorch's fused SDPA kernels have no derivative of their backward, so a double backward
through them fails deep in autograd with a message naming an ATen kernel. ``guard_inputs``
wraps an op's inputs in an identity whose backward, when it is itself recorded
(``create_graph=True``), marks each input gradient with a node that raises the package's
error if a second-order pass reaches it; a first-order backward costs nothing extra and a
second-order pass that never reaches these gradients is unaffected.
"""
from __future__ import annotations

import torch

from paiworld.errors import double_backward_error

__all__ = ["guard_inputs"]


class _RaiseOnBackward(torch.autograd.Function):
    """Identity whose backward raises: it sits on a first-order gradient."""

    @staticmethod
    def forward(ctx, grad, op, backend):
        ctx.op, ctx.backend = op, backend
        return grad.view_as(grad)

    @staticmethod
    def backward(ctx, _):
        raise double_backward_error(ctx.op, ctx.backend)


class _Guard(torch.autograd.Function):
    """Identity on the inputs; under ``create_graph`` their gradients get ``_RaiseOnBackward``."""

    @staticmethod
    def forward(ctx, op, backend, *inputs):
        ctx.op, ctx.backend = op, backend
        return tuple(x.view_as(x) for x in inputs)

    @staticmethod
    def backward(ctx, *grads):
        if torch.is_grad_enabled():
            grads = tuple(None if g is None else _RaiseOnBackward.apply(g, ctx.op, ctx.backend)
                          for g in grads)
        return (None, None, *grads)


def guard_inputs(op: str, backend: str, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """``inputs`` unchanged (views); a double backward through them raises
    ``double_backward_error(op, backend)``. A no-op when autograd does not record."""
    if not (torch.is_grad_enabled() and any(x.requires_grad for x in inputs)):
        return inputs
    return _Guard.apply(op, backend, *inputs)
