"""Public fused per-head RMSNorm + rotary embedding of q and k: validate, pick a backend, run."""
from __future__ import annotations

import math

import torch

from paiworld._dtypes import TOKEN_DTYPES

from ._backends import check_backend, check_kernel_dtype, default_backend, get_impl
from ._geometry_grad import geometry_requires_grad
from ._validation import (MAX_HEAD_DIM, check_bool, check_num_views, check_same_device,
                          check_tensor, resolve_geometry)
from .rope import check_angles

__all__ = ["qk_norm_rope"]


def _check_tokens(q, k) -> None:
    check_tensor("q", q, 4, TOKEN_DTYPES, "(B, S, H, D)")
    check_tensor("k", k, 4, TOKEN_DTYPES, "(B, S, H_k, D)")
    B, S, _, D = q.shape
    if D % 2 or not 0 < D <= MAX_HEAD_DIM:
        raise ValueError(f"q: head dim D must be even and in [2, {MAX_HEAD_DIM}], got D={D}")
    if (k.shape[0], k.shape[1], k.shape[3]) != (B, S, D):
        raise ValueError(f"k must have shape (B, S, H_k, D) with (B, S, D) = {(B, S, D)} of q, "
                         f"got {tuple(k.shape)}")
    if k.dtype != q.dtype:
        raise TypeError(f"k must have q's dtype {q.dtype}, got {k.dtype}")
    check_same_device("q", q, k=k)


def _check_weight(name: str, w, q: torch.Tensor) -> None:
    D = q.shape[-1]
    check_tensor(name, w, 1, (torch.float16, torch.bfloat16, torch.float32, torch.float64),
                 "(D,)")
    if w.shape[0] != D:
        raise ValueError(f"{name} must have shape (D,) = ({D},), got {tuple(w.shape)}")
    check_same_device("q", q, **{name: w})


def _check_eps(eps) -> float:
    if isinstance(eps, bool) or not isinstance(eps, (int, float)):
        raise TypeError(f"eps must be a float, got {type(eps).__name__}")
    if not (math.isfinite(eps) and eps >= 0):
        raise ValueError(f"eps must be a finite number >= 0, got {eps}")
    return float(eps)


def qk_norm_rope(
    q: torch.Tensor,
    k: torch.Tensor,
    q_weight: torch.Tensor,
    k_weight: torch.Tensor,
    *,
    eps: float = 1e-6,
    angles: torch.Tensor | None = None,
    rays: torch.Tensor | None = None,
    pose: torch.Tensor | None = None,
    ray_freqs: torch.Tensor | None = None,
    pose_freqs: torch.Tensor | None = None,
    num_views: int | None = None,
    interleaved: bool = True,
    backend: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-head RMSNorm of q and k followed by their rotary embedding, fused:
    ``q_out = R(q * rsqrt(mean(q^2 over D) + eps) * q_weight)``, the same for k.

    The rotation comes from exactly one of: ``angles`` (as ``paiworld.ops.rope``: pair ``p``
    turns by ``angles[b, s, p]``) or the Geo-RoPE geometry (as ``paiworld.ops.geo_rope``).

    Args:
        q: ``(B, S, H, D)`` float16/bfloat16/float32/float64, ``D`` even (a multiple of 4 with
            geometry), ``D <= 256``, any strides (e.g. slices of a packed qkv projection,
            read in place).
        k: ``(B, S, H_k, D)``, q's dtype (``H_k`` may differ from ``H``: GQA), any strides.
        q_weight, k_weight: ``(D,)`` float weights of the two norms.
        eps: added to the mean square (a finite number >= 0).
        angles: ``(B, S, D/2)`` or ``(1, S, D/2)`` float32/float64, or None.
        rays, pose, ray_freqs, pose_freqs, num_views: the geometry of ``paiworld.ops.geo_rope``
            (frequencies default to ``paiworld.geo_rope_frequencies(D)``), or all None.
        interleaved: pairs ``(2p, 2p+1)`` if True, else the rotation's rotate-half layout
            (``(p, p + D/2)`` with angles, within each half with geometry).
        backend: ``"auto"``, ``"triton"``, ``"cpp"`` or ``"reference"``.

    Returns:
        ``(q_out, k_out)`` in q's dtype, shapes of q and k; computed in float32 (float64 for
        float64) and rounded once. Differentiable in q, k and both weights on every backend;
        in the angles or geometry on the reference backend (the kernel backends raise a
        ValueError asking to detach them).
    """
    _check_tokens(q, k)
    _check_weight("q_weight", q_weight, q)
    _check_weight("k_weight", k_weight, q)
    eps = _check_eps(eps)
    check_bool("interleaved", interleaved)
    check_backend("qk_norm_rope", backend)
    geometry_given = any(g is not None for g in (rays, pose, ray_freqs, pose_freqs))
    if (angles is None) == (not geometry_given):
        raise ValueError("qk_norm_rope takes exactly one rotation: angles, or the geometry "
                         f"(rays and pose); got {'both' if angles is not None else 'neither'}")
    if angles is not None:
        if num_views is not None:
            raise ValueError("num_views is for the geometry; angles carry their own rotation")
        _, angles = check_angles("q", q, angles, q.shape[-1])
        rotation = dict(angles=angles)
    else:
        if q.shape[-1] % 4:
            raise ValueError(f"q: head dim D must be a multiple of 4 for Geo-RoPE, got "
                             f"D={q.shape[-1]}")
        if num_views is None:
            raise ValueError("num_views is needed with the geometry (S = num_views * L)")
        check_num_views(num_views, q.shape[1])
        geometry = resolve_geometry("q", q, rays, pose, ray_freqs, pose_freqs, num_views)
        rotation = dict(zip(("rays", "pose", "ray_freqs", "pose_freqs"), geometry),
                        num_views=num_views)
    if backend == "auto":
        backend = default_backend("qk_norm_rope", q.device, q.dtype)
    impl = get_impl("qk_norm_rope", backend, q.device)
    check_kernel_dtype("qk_norm_rope", backend, "q", q)
    rotation_tensors = [v for v in rotation.values() if isinstance(v, torch.Tensor)]
    if backend != "reference" and geometry_requires_grad(*rotation_tensors):
        raise ValueError(f"qk_norm_rope: the {backend} backend differentiates q, k and the "
                         "weights only; detach the angles / geometry, or use "
                         "backend='reference' for their gradients")
    return impl(q, k, q_weight, k_weight, eps=eps, interleaved=interleaved, **rotation)
