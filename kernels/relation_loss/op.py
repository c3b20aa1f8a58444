"""The Triton relation loss as ``torch.library`` custom ops (opaque to ``torch.compile``) with
their fake and autograd, an eager ``autograd.Function`` over the same launchers, and the
backend's entry point ``relation_loss`` (the signature of ``paiworld.reference``; inputs
validated by ``paiworld.ops``).

The forward forms the gradient per unit upstream gradient and the backward scales it in
place, so one forward supports one backward (a second, through ``retain_graph``, raises).
"""
from __future__ import annotations

import torch

from paiworld.errors import double_backward_error

from .launch import relation_loss_forward, scale_gradient
from .tiles import RelationLossTiles

__all__ = ["relation_loss"]


@torch.library.custom_op("paiworld::relation_loss_fwd", mutates_args=())
def _relation_loss_fwd(f_model: torch.Tensor, f_teacher: torch.Tensor, anchors: torch.Tensor,
                       beta: float, with_grad: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """``(loss, grad)``: the 0-d fp32 loss and, ``with_grad``, the gradient w.r.t. ``f_model``
    per unit upstream gradient, ``(G, M, C1)`` in ``f_model``'s dtype (else an empty
    tensor)."""
    loss, grad = relation_loss_forward(f_model, f_teacher, anchors, beta, with_grad)
    return loss, f_model.new_empty(0) if grad is None else grad


@_relation_loss_fwd.register_fake
def _(f_model, f_teacher, anchors, beta, with_grad):
    loss = f_model.new_empty((), dtype=torch.float32)
    return loss, f_model.new_empty(f_model.shape if with_grad else 0)


@torch.library.custom_op("paiworld::relation_loss_bwd", mutates_args=("grad",))
def _relation_loss_bwd(grad_loss: torch.Tensor, grad: torch.Tensor) -> None:
    """Scales the forward's gradient ``grad`` by ``grad_loss`` in place."""
    scale_gradient(grad_loss, grad)


def _consume(ctx) -> None:
    """The backward scales the forward's gradient in place: allow it once per forward, and not
    under ``create_graph`` (the formed gradient is a constant: its own would be zero)."""
    if torch.is_grad_enabled():
        raise double_backward_error("relation_loss", "triton")
    if ctx.consumed:
        raise RuntimeError("the triton relation_loss backward scales the gradient its forward "
                           "formed in place, so it runs once per forward; for a second "
                           "backward (retain_graph) use backend='reference' or 'cpp'")
    ctx.consumed = True


def _setup_context(ctx, inputs, output):
    _f_model, _f_teacher, _anchors, _beta, with_grad = inputs
    _, grad = output
    ctx.mark_non_differentiable(grad)
    # Only the loss is differentiable: no zero gradient materialised for the gradient output
    # (it would be f_model's size).
    ctx.set_materialize_grads(False)
    ctx.with_grad = with_grad
    ctx.consumed = False
    ctx.save_for_backward(grad)


def _backward_rule(ctx, grad_loss, _grad_grad):
    if grad_loss is None or not ctx.needs_input_grad[0]:
        return None, None, None, None, None
    if not ctx.with_grad:
        raise RuntimeError("paiworld::relation_loss_fwd ran with with_grad=False, so it formed "
                           "no gradient; call it with with_grad=True (relation_loss does when "
                           "f_model requires grad)")
    _consume(ctx)
    (grad,) = ctx.saved_tensors
    _relation_loss_bwd(grad_loss, grad)
    return grad, None, None, None, None


_relation_loss_fwd.register_autograd(_backward_rule, setup_context=_setup_context)


class _RelationLossEager(torch.autograd.Function):
    """The eager path: the same launchers as the custom ops, without their dispatch, whose host
    time per call is of the order of the kernels' GPU time at the benchmark shapes; under
    ``torch.compile`` the custom ops are used."""

    @staticmethod
    def forward(ctx, f_model, f_teacher, anchors, beta, tiles):
        loss, grad = relation_loss_forward(f_model, f_teacher, anchors, beta, True, tiles)
        ctx.consumed = False
        ctx.save_for_backward(grad)
        return loss

    @staticmethod
    def backward(ctx, grad_loss):
        _consume(ctx)
        (grad,) = ctx.saved_tensors
        return scale_gradient(grad_loss, grad), None, None, None, None


def relation_loss(
    f_model: torch.Tensor,
    f_teacher: torch.Tensor,
    anchors: torch.Tensor,
    *,
    beta: float = 1.0,
    tiles: RelationLossTiles | None = None,
) -> torch.Tensor:
    """Anchor-sampled cosine-relation SmoothL1 loss, fused (Triton).

    Args:
        f_model: ``(G, M, C1)`` float32/float16/bfloat16, any strides; receives the gradient
            (anchor rows included). ``M`` up to 65535 of the smallest row block of the tiles
            (about a million rows; more is a ValueError naming f_model).
        f_teacher: ``(G, M, C2)`` float32/float16/bfloat16 (``C2`` may differ from ``C1``);
            treated as a constant, gets no gradient.
        anchors: ``(G, K)`` int64 in ``[0, M)``, ``K >= 1``, repeats allowed.
        beta: SmoothL1 threshold, ``>= 0``.
        tiles: the kernels' tiles (default ``relation_loss_tiles`` for the inputs), for tools
            and tests that time or check other tiles; eager calls only (the custom ops that
            ``torch.compile`` sees take the default).

    Returns:
        0-d float32 loss: ``mean_{g,i,a} smooth_l1(S(f_model) - S(f_teacher), beta)`` with
        ``S(f)[g,i,a] = cos(f[g,i], f[g,anchors[g,a]])`` (norms clamped at 1e-12 as in
        ``F.normalize``: zero rows give zero cosines, no NaN; a NaN feature gives a NaN loss).
        Bitwise reproducible (fixed-order reductions).  Math in fp32; the gradient, of
        ``f_model``'s dtype and contiguous, rounds anchor rows twice (the anchor share is
        stored in that dtype before it is added), and every entry once more where the upstream
        gradient is not 1.  When ``f_model`` requires grad, the forward forms the gradient per
        unit upstream gradient (the backward's kernels run in it) and the backward scales it
        in place, so one backward per forward (a second one raises).
    """
    with_grad = torch.is_grad_enabled() and f_model.requires_grad
    if torch.compiler.is_compiling():
        if tiles is not None:
            raise ValueError("tiles: the compiled relation loss runs the default tiles; pass "
                             "tiles=None under torch.compile")
        return _relation_loss_fwd(f_model, f_teacher, anchors, float(beta), with_grad)[0]
    if with_grad:
        return _RelationLossEager.apply(f_model, f_teacher, anchors, float(beta), tiles)
    return relation_loss_forward(f_model, f_teacher, anchors, float(beta), False, tiles)[0]
