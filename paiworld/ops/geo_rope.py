"""Public Geo-RoPE ops: validate, pick a backend, run it."""
from __future__ import annotations

import torch

from ._backends import check_backend, check_kernel_dtype, default_backend, get_impl
from ._geometry_grad import geometry_requires_grad, rotate_with_geometry_grad
from ._validation import check_bool, check_like, check_num_views, check_tokens, resolve_geometry

__all__ = ["geo_rope", "geo_rope_qk"]


def _resolve(op: str, backend: str, x: torch.Tensor) -> str:
    check_backend(op, backend)
    return default_backend(op, x.device, x.dtype) if backend == "auto" else backend


def geo_rope(
    x: torch.Tensor,
    rays: torch.Tensor | None,
    pose: torch.Tensor | None,
    ray_freqs: torch.Tensor | None = None,
    pose_freqs: torch.Tensor | None = None,
    *,
    num_views: int,
    interleaved: bool = True,
    backend: str = "auto",
) -> torch.Tensor:
    """Rotate ``x`` by Geo-RoPE: the ray half by each token's ray, the pose half by its view's pose.

    Args:
        x: ``(B, S, H, D)`` float16/bfloat16/float32/float64, ``S = num_views * L``, any strides.
        rays: ``(B, S, 3)`` float32/float64 unit rays (``paiworld.camera_rays``); a batch of 1
            is broadcast (e.g. one rig for every frame).
        pose: ``(B, num_views, 12)`` float32/float64 (``paiworld.pose_features``), or
            ``(1, num_views, 12)``, broadcast.
        ray_freqs, pose_freqs: ``(D/4,)`` float32/float64; both None (the default) for
            ``paiworld.geo_rope_frequencies(D)``.
        num_views: ``V``.
        interleaved: pairs ``(2p, 2p+1)`` (RoFormer/Wan) if True, else rotate-half within each
            half (NeoX/Cosmos).
        backend: ``"auto"``, ``"triton"``, ``"cpp"`` or ``"reference"``.

    Returns:
        ``(B, S, H, D)`` rotated tensor in ``x.dtype``; math in float32 (float64 for float64).
        With ``rays`` and ``pose`` both None (and no frequencies), ``x`` itself is returned.
        Differentiable in ``x`` and in whichever of rays, pose and the frequencies require
        grad, on every backend (the kernel backends then build the angles in PyTorch too and
        keep ``x`` for the backward; see ``paiworld.ops._geometry_grad``).
    """
    check_tokens("x", x)
    check_num_views(num_views, x.shape[1])
    check_bool("interleaved", interleaved)
    backend = _resolve("geo_rope", backend, x)
    geometry = resolve_geometry("x", x, rays, pose, ray_freqs, pose_freqs, num_views)
    if geometry is None:
        return x
    rays, pose, ray_freqs, pose_freqs = geometry
    impl = get_impl("geo_rope", backend, x.device)
    check_kernel_dtype("geo_rope", backend, "x", x)
    if backend != "reference" and geometry_requires_grad(rays, pose, ray_freqs, pose_freqs):
        return rotate_with_geometry_grad(impl, (x,), rays, pose, ray_freqs, pose_freqs,
                                         num_views=num_views, interleaved=interleaved)[0]
    return impl(x, rays, pose, ray_freqs, pose_freqs, num_views=num_views,
                interleaved=interleaved)


def geo_rope_qk(
    q: torch.Tensor,
    k: torch.Tensor,
    rays: torch.Tensor | None,
    pose: torch.Tensor | None,
    ray_freqs: torch.Tensor | None = None,
    pose_freqs: torch.Tensor | None = None,
    *,
    num_views: int,
    interleaved: bool = True,
    backend: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Geo-RoPE of q and k with one geometry, in one launch on the triton backend.

    Args:
        q, k: ``(B, S, H, D)``, same shape and dtype (float16/bfloat16/float32/float64); any
            strides, e.g. slices of a packed ``(B, S, 3, H, D)`` qkv tensor.
        rays, pose, ray_freqs, pose_freqs, num_views, interleaved, backend: as ``geo_rope``.

    Returns:
        ``(q_rot, k_rot)``, each ``(B, S, H, D)`` in the input dtype, differentiable as
        ``geo_rope``. With no geometry, ``(q, k)`` themselves are returned.
    """
    check_tokens("q", q)
    check_like("k", k, "q", q)
    check_num_views(num_views, q.shape[1])
    check_bool("interleaved", interleaved)
    backend = _resolve("geo_rope_qk", backend, q)
    geometry = resolve_geometry("q", q, rays, pose, ray_freqs, pose_freqs, num_views)
    if geometry is None:
        return q, k
    rays, pose, ray_freqs, pose_freqs = geometry
    impl = get_impl("geo_rope_qk", backend, q.device)
    check_kernel_dtype("geo_rope_qk", backend, "q", q)
    if backend != "reference" and geometry_requires_grad(rays, pose, ray_freqs, pose_freqs):
        return rotate_with_geometry_grad(impl, (q, k), rays, pose, ray_freqs, pose_freqs,
                                         num_views=num_views, interleaved=interleaved)
    return impl(q, k, rays, pose, ray_freqs, pose_freqs, num_views=num_views,
                interleaved=interleaved)
