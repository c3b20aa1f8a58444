"""Launchers of the fused RMSNorm + rotary kernels: no autograd; inputs validated by
``paiworld.ops``. Tiles: ``qk_norm_rope_tiles`` for q's heads (``tiles.py``).
"""
from __future__ import annotations

import torch

from paiworld._dtypes import KERNEL_TOKEN_DTYPES

from .._interpreter import patch_interpreter_loops
from .._launch import LaunchCache, cdiv, device_guard, launch_key, next_power_of_2
from .kernel import qk_norm_rope_bwd_kernel, qk_norm_rope_fwd_kernel
from .tiles import QkNormRopeTiles, qk_norm_rope_tiles

__all__ = ["qk_norm_rope_forward", "qk_norm_rope_backward"]

# Repeat launches skip Triton's argument binding (host time; see ``LaunchCache``).
_FORWARD = LaunchCache(qk_norm_rope_fwd_kernel)
_BACKWARD = LaunchCache(qk_norm_rope_bwd_kernel)


def _rotation_args(angles, geometry, like: torch.Tensor):
    """``(pointers, strides, L, GEO)`` of the rotation: ``angles (B, S, D/2)``, or ``geometry``
    ``(rays, pose, ray_freqs, pose_freqs, num_views)``; ``like`` stands in for the unused."""
    if angles is not None:
        return (angles, like, like, like, like), (*angles.stride(), *(0,) * 8), 1, False
    rays, pose, ray_freqs, pose_freqs, num_views = geometry
    strides = (0, 0, 0, *rays.stride(), *pose.stride(), ray_freqs.stride(0),
               pose_freqs.stride(0))
    return (like, rays, pose, ray_freqs, pose_freqs), strides, rays.shape[1] // num_views, True


def _plan(q: torch.Tensor, tiles: QkNormRopeTiles | None, backward: bool):
    B, S, H, D = q.shape
    if tiles is None and B * S > 0:
        tiles = qk_norm_rope_tiles(max(H, 1), D, q.element_size(), backward)
    return B * S, tiles


def qk_norm_rope_forward(q, k, q_weight, k_weight, eps: float, angles, geometry,
                         interleaved: bool, tiles: QkNormRopeTiles | None = None):
    """Forward launch.

    Args:
        q: ``(B, S, H, D)``, k: ``(B, S, H_k, D)``, float16/bfloat16/float32, one dtype, any
            strides; ``D`` even (a multiple of 4 with geometry).
        q_weight, k_weight: ``(D,)`` contiguous, any float dtype.
        eps: the norm's epsilon.
        angles: ``(B, S, D/2)`` float32/float64 (a stride-0 batch broadcasts), or None.
        geometry: None, or ``(rays (B, S, 3), pose (B, V, 12), ray_freqs (D/4,), pose_freqs
            (D/4,), num_views)`` (float32/float64; stride-0 batches broadcast).
        interleaved: pair layout. tiles: default ``qk_norm_rope_tiles(H, D, ..., False)``.

    Returns:
        ``(q_out, k_out)``, new contiguous tensors of q's and k's shapes in q's dtype.
    """
    assert q.dtype in KERNEL_TOKEN_DTYPES and k.dtype == q.dtype, q.dtype
    q_out, k_out = torch.empty(q.shape, dtype=q.dtype, device=q.device), torch.empty(
        k.shape, dtype=k.dtype, device=k.device)
    n_tokens, tiles = _plan(q, tiles, backward=False)
    if n_tokens == 0:
        return q_out, k_out
    B, S, H, D = q.shape
    ptrs, strides, L, geo = _rotation_args(angles, geometry, q)
    pointers = (q, k, q_weight, k_weight, q_out, k_out, *ptrs)
    sizes = (n_tokens, S, L, H, k.shape[2], *q.stride(), *k.stride(), *strides)
    meta = dict(HEAD_DIM=D, P_POW2=next_power_of_2(D // 2), BLOCK_T=tiles.block_t,
                BLOCK_H=tiles.block_h, INTERLEAVED=interleaved, GEO=geo,
                num_warps=tiles.num_warps)
    key = launch_key(pointers, sizes, D, tiles, interleaved, geo)
    with device_guard(q):
        _FORWARD(key, (cdiv(n_tokens, tiles.block_t),), (*pointers, *sizes, eps), meta)
    return q_out, k_out


def qk_norm_rope_backward(grad_q, grad_k, q, k, q_weight, k_weight, eps: float, angles,
                          geometry, interleaved: bool, tiles: QkNormRopeTiles | None = None):
    """Backward launch: ``(dq, dk, dq_weight, dk_weight)`` given the outputs' gradients
    ``grad_q``, ``grad_k`` (shapes of q and k, q's dtype, any strides) and the forward's
    inputs (tiles: default ``qk_norm_rope_tiles(H, D, ..., True)``). dq, dk: contiguous, q's
    dtype; the weight gradients: ``(D,)`` float32, summed over the programs' rows in a fixed
    order (deterministic)."""
    dq, dk = torch.empty(q.shape, dtype=q.dtype, device=q.device), torch.empty(
        k.shape, dtype=k.dtype, device=k.device)
    n_tokens, tiles = _plan(q, tiles, backward=True)
    B, S, H, D = q.shape
    if n_tokens == 0:
        zeros = torch.zeros(D, dtype=torch.float32, device=q.device)
        return dq, dk, zeros, zeros.clone()
    programs = cdiv(n_tokens, tiles.block_t)
    rows_q = torch.empty((programs, D), dtype=torch.float32, device=q.device)
    rows_k = torch.empty_like(rows_q)
    ptrs, strides, L, geo = _rotation_args(angles, geometry, q)
    pointers = (q, k, q_weight, k_weight, grad_q, grad_k, dq, dk, rows_q, rows_k, *ptrs)
    sizes = (n_tokens, S, L, H, k.shape[2], *q.stride(), *k.stride(), *grad_q.stride(),
             *grad_k.stride(), *strides)
    meta = dict(HEAD_DIM=D, P_POW2=next_power_of_2(D // 2), BLOCK_T=tiles.block_t,
                BLOCK_H=tiles.block_h, INTERLEAVED=interleaved, GEO=geo, STAGES=tiles.stages,
                num_warps=tiles.num_warps)
    if tiles.max_registers is not None:
        meta["maxnreg"] = tiles.max_registers
    key = launch_key(pointers, sizes, D, tiles, interleaved, geo)
    patch_interpreter_loops()
    with device_guard(q):
        _BACKWARD(key, (programs,), (*pointers, *sizes, eps), meta)
    return dq, dk, rows_q.sum(0), rows_k.sum(0)
