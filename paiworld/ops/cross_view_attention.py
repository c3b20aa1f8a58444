"""Public cross-view attention op: validate, pick a backend, run it."""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from paiworld.reference.cross_view_attention import allowed_groups
from paiworld.reference.cross_view_attention import cross_view_attention as _reference

from ._backends import attention_auto_backend, check_backend, check_kernel_dtype, get_impl
from ._validation import check_bool, check_groups, check_kv, check_num_views, check_tokens, \
    resolve_geometry
from ._double_backward import guard_inputs
from ._flex_mask import flex_group_attention, uses_flex
from ._geometry_grad import geometry_requires_grad, rotate_with_geometry_grad
from .geo_rope import geo_rope, geo_rope_qk

__all__ = ["cross_view_attention"]


def _rope(q, k, rays, pose, ray_freqs, pose_freqs, num_views, interleaved, backend):
    """Geo-RoPE of q and k: one launch when they have the same heads, else one each (GQA)."""
    if rays is None:
        return q, k
    geo = (rays, pose, ray_freqs, pose_freqs)
    if k.shape == q.shape:
        return geo_rope_qk(q, k, *geo, num_views=num_views, interleaved=interleaved,
                           backend=backend)
    return tuple(geo_rope(x, *geo, num_views=num_views, interleaved=interleaved,
                          backend=backend) for x in (q, k))


def _sdpa(q, k, v, groups, softmax_scale):
    """SDPA over ``(B, S, H, D)`` tokens (k, v with ``H_kv`` heads) with the group mask of
    ``groups`` (``(group_size, group_mask, causal_groups)``, or None: none). Where
    ``_flex_mask.uses_flex`` (CUDA) the mask goes to FlexAttention as a block mask, else to
    SDPA as a dense bool ``(B or 1, 1, S, S)``: a query group with no allowed key gets zero
    rows there (SDPA sees it unmasked, a finite softmax, then the rows are replaced, so they
    send no gradient). The tables are built at group level."""
    if q.numel() == 0:
        # no tokens or no batch: the reference's plain tensor ops give the empty output in the
        # autograd graph (SDPA's CUDA kernels can return no tensor for an empty batch)
        return _reference(q, k, v, num_views=1, softmax_scale=softmax_scale)
    qh, kh, vh = (x.transpose(1, 2) for x in (q, k, v))
    gqa = k.shape[2] != q.shape[2]
    if groups is None:
        return F.scaled_dot_product_attention(qh, kh, vh, scale=softmax_scale,
                                              enable_gqa=gqa).transpose(1, 2)
    L = groups[0]
    allowed = allowed_groups(q.shape[1], *groups, q.device)
    if uses_flex(q):
        return flex_group_attention(q, k, v, allowed, L, softmax_scale)
    empty = ~allowed.any(dim=-1, keepdim=True)  # (B or 1, G, 1)
    mask = (allowed | empty).repeat_interleave(L, 1).repeat_interleave(L, 2)
    out = F.scaled_dot_product_attention(qh, kh, vh, attn_mask=mask.unsqueeze(1),
                                         scale=softmax_scale, enable_gqa=gqa)
    return torch.where(empty.repeat_interleave(L, 1).unsqueeze(1), 0.0, out).transpose(1, 2)


def _rope_then_sdpa(q, k, v, num_views, rays, pose, ray_freqs, pose_freqs, interleaved,
                    softmax_scale, groups, rope_backend, backend):
    q, k, v = guard_inputs("cross_view_attention", backend, q, k, v)
    q, k = _rope(q, k, rays, pose, ray_freqs, pose_freqs, num_views, interleaved, rope_backend)
    out = _sdpa(q, k, v, groups, softmax_scale)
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
    group_size: int | None = None,
    group_mask: torch.Tensor | None = None,
    causal_groups: bool = False,
    backend: str = "auto",
):
    """Joint attention of every view of a frame, with Geo-RoPE on q and k.

    ``out = softmax(scale * GeoRoPE(q) GeoRoPE(k)^T + mask) v`` over all ``S = V * L`` tokens;
    no mask by default (every token attends to every token).

    Args:
        q: ``(B, S, H, D)`` float16/bfloat16/float32/float64, ``B`` = batch x frames, ``S``
            view-major. Any ``S``; ``D % 4 == 0``, ``D <= 256``.
        k, v: ``(B, S, H_kv, D)`` in q's dtype, ``H_kv`` dividing ``H`` (GQA/MQA: query head
            ``h`` reads kv head ``h // (H / H_kv)``; ``H_kv = H`` is plain multi-head).
        num_views: ``V``, dividing ``S``.
        rays: ``(B, S, 3)`` and pose: ``(B, V, 12)`` (float32/float64; a batch of 1 is
            broadcast), given together; both None is plain attention.
        ray_freqs, pose_freqs: ``(D/4,)``; default ``paiworld.geo_rope_frequencies(D)`` when
            rays and pose are given.
        interleaved: the Geo-RoPE pair layout (see ``geo_rope``).
        softmax_scale: defaults to ``1/sqrt(D)``.
        return_lse: also return the log-sum-exp (not offered by ``"sdpa"``/``"cpp"``).
        group_size: ``L`` tokens per group (a view of a frame, or a frame of a clip), dividing
            ``S``; ``G = S / L`` groups. Needed by ``group_mask`` and ``causal_groups``.
        group_mask: ``(G, G)`` or ``(B, G, G)`` bool, True where the queries of group ``i``
            may attend to the keys of group ``j``.
        causal_groups: group ``i`` attends to groups ``j <= i`` only (AND ``group_mask``).
            A query whose keys are all masked gets a zero output and ``lse = -inf``, and sends
            no gradient. Every backend takes masks and GQA; the triton kernels skip the
            block pairs the mask forbids (``"auto"`` takes them for 16-bit tokens on CUDA),
            and on CUDA the sdpa backend gives the mask of 16-bit heads up to 128 wide to
            FlexAttention (compiled, with the equivalent block mask), else to SDPA as a
            dense bool mask. A NaN in a masked key stays out of the reference's and the
            triton kernels' output; on the SDPA routes it may reach other queries (SDPA adds
            the mask to the scores; FlexAttention reads every key of a partly allowed
            block).
        backend: ``"auto"`` (CUDA: fused Triton kernel or Triton Geo-RoPE + SDPA, chosen per
            shape, and without gradients on sm_90 the triton backend's Gluon forward; CPU:
            Geo-RoPE + SDPA, or the reference when ``return_lse``), ``"triton"``, ``"sdpa"``
            (fastest Geo-RoPE backend, then PyTorch SDPA), ``"cpp"`` (cpp Geo-RoPE, then SDPA)
            or ``"reference"``.

    Returns:
        ``out (B, S, H, D)`` in the input dtype; with ``return_lse`` also ``lse (B, H, S)``,
        natural log, float32 (float64 for float64 inputs). Differentiable in q, k and v and in
        whichever of rays, pose and the frequencies require grad, on every backend.
    """
    check_tokens("q", q)
    check_kv(k, v, q)
    check_num_views(num_views, q.shape[1])
    masked = check_groups(group_size, group_mask, causal_groups, q)
    check_bool("interleaved", interleaved)
    check_bool("return_lse", return_lse)
    geometry = resolve_geometry("q", q, rays, pose, ray_freqs, pose_freqs, num_views)
    rays, pose, ray_freqs, pose_freqs = (None,) * 4 if geometry is None else geometry
    softmax_scale = _check_softmax_scale(softmax_scale)
    check_backend("cross_view_attention", backend)
    groups = (group_size, group_mask, causal_groups) if masked else None
    return _dispatch(backend, q, k, v, num_views, (rays, pose, ray_freqs, pose_freqs),
                     interleaved, softmax_scale, return_lse, groups)


def _gluon_serves(q, k, v, geometry) -> bool:
    """The triton backend runs this unmasked call on its Gluon kernels
    (``kernels/attention/gluon_route.py``): q on an sm_90 GPU, 16-bit heads of 64 or 128; when
    a gradient is needed, the backward's dQ reduction too (``dq_reducible``: k with q's heads,
    not under ``torch.use_deterministic_algorithms``)."""
    if (q.device.type != "cuda" or torch.version.hip is not None or q.shape[-1] not in (64, 128)
            or q.dtype not in (torch.float16, torch.bfloat16)):
        return False
    # get_device_properties, not get_device_capability: torch.compile folds it to a constant.
    props = torch.cuda.get_device_properties(q.device)
    if (props.major, props.minor) != (9, 0):
        return False
    if not (torch.is_grad_enabled() and any(isinstance(t, torch.Tensor) and t.requires_grad
                                            for t in (q, k, v, *geometry))):
        return True
    from paiworld.kernels.attention_gluon.backward_tiles import dq_reducible  # imports no Triton

    return dq_reducible(q, k, masked=False)


def _dispatch(backend, q, k, v, num_views, geometry, interleaved, softmax_scale, return_lse,
              groups):
    """Run validated inputs on ``backend`` (``"auto"`` resolved here); ``groups`` is
    ``(group_size, group_mask, causal_groups)`` or None when nothing is masked."""
    rays, pose, ray_freqs, pose_freqs = geometry
    if backend == "auto":
        backend = attention_auto_backend(q.device, q.dtype, q.shape[-1], return_lse=return_lse,
                                         masked=groups is not None,
                                         gqa=k.shape[2] != q.shape[2],
                                         gluon=_gluon_serves(q, k, v, geometry))
    if backend in ("sdpa", "cpp"):
        if return_lse:
            raise ValueError(f"return_lse=True is not supported by backend {backend!r}; use "
                             "'triton' (CUDA) or 'reference'")
        if backend == "cpp":
            get_impl("geo_rope_qk", "cpp", q.device)
        return _rope_then_sdpa(q, k, v, num_views, rays, pose, ray_freqs, pose_freqs,
                               interleaved, softmax_scale, groups,
                               "cpp" if backend == "cpp" else "auto", backend)
    impl = get_impl("cross_view_attention", backend, q.device)
    check_kernel_dtype("cross_view_attention", backend, "q", q)
    if backend == "triton" and geometry_requires_grad(rays, pose, ray_freqs, pose_freqs):
        # The fused kernel differentiates q, k and v only: rotate first (with the geometry's
        # gradient), then attend without geometry.
        geo = (rays, pose, ray_freqs, pose_freqs)
        if k.shape == q.shape:
            q, k = rotate_with_geometry_grad(get_impl("geo_rope_qk", "triton", q.device),
                                             (q, k), *geo, num_views=num_views,
                                             interleaved=interleaved)
        else:  # GQA: q and k rotate apart
            (q,), (k,) = (rotate_with_geometry_grad(
                get_impl("geo_rope", "triton", q.device), (x,), *geo, num_views=num_views,
                interleaved=interleaved) for x in (q, k))
        rays = pose = ray_freqs = pose_freqs = None
    group_size, group_mask, causal_groups = groups or (None, None, False)
    return impl(q, k, v, num_views=num_views, rays=rays, pose=pose, ray_freqs=ray_freqs,
                pose_freqs=pose_freqs, interleaved=interleaved, softmax_scale=softmax_scale,
                return_lse=return_lse, group_size=group_size, group_mask=group_mask,
                causal_groups=causal_groups)
