"""Public cross-view attention op: validate, pick a backend, run it."""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ._backends import attention_auto_backend, check_backend, check_kernel_dtype, get_impl
from ._validation import check_bool, check_like, check_num_views, check_tokens, resolve_geometry
from ._double_backward import guard_inputs
from ._geometry_grad import geometry_requires_grad, rotate_with_geometry_grad
from .geo_rope import geo_rope_qk

__all__ = ["cross_view_attention"]


def _rope_then_sdpa(q, k, v, num_views, rays, pose, ray_freqs, pose_freqs, interleaved,
                    softmax_scale, rope_backend, backend):
    q, k, v = guard_inputs("cross_view_attention", backend, q, k, v)
    if rays is not None:
        q, k = geo_rope_qk(q, k, rays, pose, ray_freqs, pose_freqs, num_views=num_views,
                           interleaved=interleaved, backend=rope_backend)
    out = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2),
                                         v.transpose(1, 2), scale=softmax_scale).transpose(1, 2)
    if out.device.type == "cpu":
        # PyTorch's CPU kernel returns zeros for a query row holding NaN or inf, where the
        # definition gives NaN: 0 * (a non-finite row sum) is NaN exactly there, and adds
        # nothing to the gradients.
        out = out + q.sum(dim=-1, keepdim=True).to(out.dtype) * 0
    return out


def _check_softmax_scale(softmax_scale) -> float | None:
    if softmax_scale is None:
        return None
    if not isinstance(softmax_scale, (int, float)) or isinstance(softmax_scale, bool):
        raise TypeError(f"softmax_scale must be a float or None, got "
                        f"{type(softmax_scale).__name__}")
    if not -math.inf < softmax_scale < math.inf:  # traceable, as check_beta
        raise ValueError(f"softmax_scale must be finite, got {softmax_scale}")
    return float(softmax_scale)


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
    backend: str = "auto",
):
    """Joint (non-causal) attention of every view of a frame, with Geo-RoPE on q and k.

    ``out = softmax(scale * GeoRoPE(q) GeoRoPE(k)^T) v`` over all ``S = V * L`` tokens.

    Args:
        q, k, v: ``(B, S, H, D)``, one shape and dtype (float16/bfloat16/float32/float64),
            ``B`` = batch x frames, ``S`` view-major. Any ``S``; ``D % 4 == 0``, ``D <= 256``.
        num_views: ``V``, dividing ``S``.
        rays: ``(B, S, 3)`` and pose: ``(B, V, 12)`` (float32/float64; a batch of 1 is
            broadcast), given together; both None is plain attention.
        ray_freqs, pose_freqs: ``(D/4,)``; default ``paiworld.geo_rope_frequencies(D)`` when
            rays and pose are given.
        interleaved: the Geo-RoPE pair layout (see ``geo_rope``).
        softmax_scale: defaults to ``1/sqrt(D)``.
        return_lse: also return the log-sum-exp (not offered by ``"sdpa"``/``"cpp"``).
        backend: ``"auto"`` (CUDA: fused Triton kernel or Triton Geo-RoPE + SDPA, chosen per
            shape; CPU: Geo-RoPE + SDPA, or the reference when ``return_lse``), ``"triton"``,
            ``"sdpa"`` (fastest Geo-RoPE backend, then PyTorch SDPA), ``"cpp"`` (cpp Geo-RoPE,
            then SDPA) or ``"reference"``.

    Returns:
        ``out (B, S, H, D)`` in the input dtype; with ``return_lse`` also ``lse (B, H, S)``,
        natural log, float32 (float64 for float64 inputs). Differentiable in q, k and v and in
        whichever of rays, pose and the frequencies require grad, on every backend.
    """
    check_tokens("q", q)
    check_like("k", k, "q", q)
    check_like("v", v, "q", q)
    check_num_views(num_views, q.shape[1])
    check_bool("interleaved", interleaved)
    check_bool("return_lse", return_lse)
    geometry = resolve_geometry("q", q, rays, pose, ray_freqs, pose_freqs, num_views)
    rays, pose, ray_freqs, pose_freqs = (None,) * 4 if geometry is None else geometry
    softmax_scale = _check_softmax_scale(softmax_scale)
    check_backend("cross_view_attention", backend)
    if backend == "auto":
        backend = attention_auto_backend(q.device, q.dtype, q.shape[-1], return_lse=return_lse)
    if backend in ("sdpa", "cpp"):
        if return_lse:
            raise ValueError(f"return_lse=True is not supported by backend {backend!r}; use "
                             "'triton' (CUDA) or 'reference'")
        if backend == "cpp":
            get_impl("geo_rope_qk", "cpp", q.device)
        return _rope_then_sdpa(q, k, v, num_views, rays, pose, ray_freqs, pose_freqs,
                               interleaved, softmax_scale,
                               "cpp" if backend == "cpp" else "auto", backend)
    impl = get_impl("cross_view_attention", backend, q.device)
    check_kernel_dtype("cross_view_attention", backend, "q", q)
    if backend == "triton" and geometry_requires_grad(rays, pose, ray_freqs, pose_freqs):
        # The fused kernel differentiates q, k and v only: rotate first (with the geometry's
        # gradient), then attend without geometry.
        q, k = rotate_with_geometry_grad(get_impl("geo_rope_qk", "triton", q.device), (q, k),
                                         rays, pose, ray_freqs, pose_freqs,
                                         num_views=num_views, interleaved=interleaved)
        rays = pose = ray_freqs = pose_freqs = None
    return impl(q, k, v, num_views=num_views, rays=rays, pose=pose, ray_freqs=ray_freqs,
                pose_freqs=pose_freqs, interleaved=interleaved, softmax_scale=softmax_scale,
                return_lse=return_lse)
