"""The Triton cross-view attention as ``torch.library`` custom ops (opaque to
``torch.compile``) with their fake and autograd, and the backend's entry point
``cross_view_attention`` (the signature of ``paiworld.reference``; inputs validated by
``paiworld.ops``).

``paiworld::cross_view_attention_triton`` returns ``(out, lse, q_rot, k_rot)``; its backward
runs ``paiworld::cross_view_attention_triton_backward`` on the rotated q and k it saved. Where
nothing is traced, the entry point skips the custom op's dispatch (``call_op``) and the
backward calls its launcher (``direct_backward``), with the same results.
"""
from __future__ import annotations

import math
from typing import Optional

import torch

from paiworld.errors import double_backward_error
from paiworld.reference.cross_view_attention import allowed_groups

from .._launch import autograd_function, call_op, direct_backward
from .launch import attention_backward, attention_forward

__all__ = ["cross_view_attention"]


@torch.library.custom_op("paiworld::cross_view_attention_triton", mutates_args=())
def _attention_op(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                  rays: Optional[torch.Tensor], pose: Optional[torch.Tensor],
                  ray_freqs: Optional[torch.Tensor], pose_freqs: Optional[torch.Tensor],
                  num_views: int, interleaved: bool, softmax_scale: float,
                  save_rotated: bool, group_table: Optional[torch.Tensor],
                  group_size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor,
                                            torch.Tensor]:
    """``(out, lse, q_rot, k_rot)``; see ``attention_forward`` (``group_table`` None: no
    mask)."""
    return _launch(q, k, v, rays, pose, ray_freqs, pose_freqs, num_views, interleaved,
                   softmax_scale, save_rotated, group_table, group_size)


def _launch(q, k, v, rays, pose, ray_freqs, pose_freqs, num_views, interleaved, softmax_scale,
            save_rotated, group_table, group_size):
    groups = None if group_table is None else (group_table, group_size)
    return attention_forward(q, k, v, rays, pose, ray_freqs, pose_freqs, num_views, interleaved,
                             softmax_scale, save_rotated, None, groups)


@_attention_op.register_fake
def _attention_fake(q, k, v, rays, pose, ray_freqs, pose_freqs, num_views, interleaved,
                    softmax_scale, save_rotated, group_table, group_size):
    B, S, H, D = q.shape
    keep = save_rotated and rays is not None
    return (q.new_empty((B, S, H, D)), q.new_empty((B, H, S), dtype=torch.float32),
            q.new_empty(q.shape if keep else (0,)), q.new_empty(k.shape if keep else (0,)))


@torch.library.custom_op("paiworld::cross_view_attention_triton_backward", mutates_args=())
def _attention_backward_op(dout: torch.Tensor, dlse: Optional[torch.Tensor],
                           q_rot: torch.Tensor, k_rot: torch.Tensor, v: torch.Tensor,
                           out: torch.Tensor, lse: torch.Tensor, rays: Optional[torch.Tensor],
                           pose: Optional[torch.Tensor], ray_freqs: Optional[torch.Tensor],
                           pose_freqs: Optional[torch.Tensor], num_views: int,
                           interleaved: bool, softmax_scale: float,
                           group_table: Optional[torch.Tensor], group_size: int
                           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(dq, dk, dv)``; see ``attention_backward``."""
    return _launch_backward(dout, dlse, q_rot, k_rot, v, out, lse, rays, pose, ray_freqs,
                            pose_freqs, num_views, interleaved, softmax_scale, group_table,
                            group_size)


def _launch_backward(dout, dlse, q_rot, k_rot, v, out, lse, rays, pose, ray_freqs, pose_freqs,
                     num_views, interleaved, softmax_scale, group_table, group_size):
    groups = None if group_table is None else (group_table, group_size)
    return attention_backward(dout, dlse, q_rot, k_rot, v, out, lse, rays, pose, ray_freqs,
                              pose_freqs, num_views, interleaved, softmax_scale, None, groups)


@_attention_backward_op.register_fake
def _attention_backward_fake(dout, dlse, q_rot, k_rot, v, out, lse, rays, pose, ray_freqs,
                             pose_freqs, num_views, interleaved, softmax_scale, group_table,
                             group_size):
    return q_rot.new_empty(q_rot.shape), k_rot.new_empty(k_rot.shape), v.new_empty(v.shape)


def _setup_context(ctx, inputs, output):
    q, k, v, rays, pose, ray_freqs, pose_freqs, num_views, interleaved, softmax_scale, \
        save_rotated, group_table, group_size = inputs
    out, lse, q_rot, k_rot = output
    # Unused outputs (lse, q_rot, k_rot) get grad None rather than materialised zeros.
    ctx.set_materialize_grads(False)
    ctx.has_rotated = rays is None or save_rotated
    if rays is None:
        q_rot, k_rot = q, k
    ctx.save_for_backward(q_rot, k_rot, v, out, lse, rays, pose, ray_freqs, pose_freqs,
                          group_table)
    ctx.num_views, ctx.interleaved, ctx.softmax_scale = num_views, interleaved, softmax_scale
    ctx.group_size = group_size


def _backward(ctx, dout, dlse, _dq_rot, _dk_rot):
    if not ctx.has_rotated:
        raise RuntimeError("paiworld::cross_view_attention_triton: this call kept no rotated q "
                           "and k, so it cannot be differentiated; differentiate through "
                           "paiworld.ops.cross_view_attention instead")
    q_rot, k_rot, v, out, lse, rays, pose, ray_freqs, pose_freqs, table = ctx.saved_tensors
    v_used = dout is not None  # v reaches lse through nothing: its grad is None without dout
    if dout is None:
        dout = torch.zeros_like(out)
    run = _launch_backward if direct_backward(dout, dlse) else _attention_backward_op
    dq, dk, dv = run(dout, dlse, q_rot, k_rot, v, out, lse, rays, pose, ray_freqs, pose_freqs,
                     ctx.num_views, ctx.interleaved, ctx.softmax_scale, table, ctx.group_size)
    return (dq, dk, dv if v_used else None, *[None] * 10)


def _no_double_backward(ctx, *grads):
    raise double_backward_error("cross_view_attention", "triton")


_attention_op.register_autograd(_backward, setup_context=_setup_context)
_attention_backward_op.register_autograd(_no_double_backward,
                                         setup_context=lambda ctx, inputs, output: None)
_Attention = autograd_function("_Attention", _launch, _setup_context, _backward)


def cross_view_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    *,
    num_views: int,
    rays: torch.Tensor | None = None,
    pose: torch.Tensor | None = None,
    ray_freqs: torch.Tensor | None = None,
    pose_freqs: torch.Tensor | None = None,
    interleaved: bool = True,
    softmax_scale: float | None = None,
    return_lse: bool = False,
    group_size: int | None = None,
    group_mask: torch.Tensor | None = None,
    causal_groups: bool = False,
):
    """Joint attention of all views of a frame with Geo-RoPE folded in (fused Triton kernels).

    Args:
        q: ``(B, S, H, D)`` float16/bfloat16/float32, any strides (e.g. slices of a packed
            qkv), ``S = num_views * L`` (any S), ``D % 4 == 0``, ``D <= 256``; any ``B``
            (past the grid's 65535, in chunks), ``H <= 65535``. k, v: ``(B, S, H_kv, D)``,
            q's dtype, ``H_kv`` dividing ``H`` (GQA).
        num_views: ``V``.
        rays ``(B, S, 3)``, pose ``(B, V, 12)``, ray_freqs/pose_freqs ``(D/4,)`` (float32/64),
            or all None for plain attention.
        interleaved: Geo-RoPE pair layout (``(2p, 2p+1)`` if True, else rotate-half).
        softmax_scale: defaults to ``1/sqrt(D)``.
        return_lse: also return the log-sum-exp.
        group_size, group_mask, causal_groups: the group mask of ``paiworld.reference``
            (the kernels skip forbidden block pairs).

    Returns:
        ``out (B, S, H, D)`` in q's dtype; with ``return_lse`` also ``lse (B, H, S)`` float32,
        natural log (differentiable too). Gradients flow to q, k and v (v's is None when only
        lse is used); the geometry gets none (``paiworld.ops`` rotates first when it needs one).
    """
    scale = 1.0 / math.sqrt(q.shape[-1]) if softmax_scale is None else float(softmax_scale)
    save = (rays is not None and torch.is_grad_enabled()
            and any(t is not None and t.requires_grad
                    for t in (q, k, v, rays, pose, ray_freqs, pose_freqs)))
    table = None
    if group_mask is not None or causal_groups:
        table = allowed_groups(q.shape[1], group_size, group_mask, causal_groups,
                               q.device).to(torch.int8).contiguous()
    out, lse, _, _ = call_op(_attention_op, _Attention, _launch,
                             (q, k, v, rays, pose, ray_freqs, pose_freqs, num_views, interleaved,
                              scale, save, table, 0 if group_size is None else group_size))
    return (out, lse) if return_lse else out
