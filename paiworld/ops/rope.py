"""Public rotary-embedding ops from precomputed angles: validate, pick a backend, run it."""
from __future__ import annotations

import torch

from paiworld._dtypes import GEOMETRY_DTYPES, TOKEN_DTYPES

from ._backends import check_backend, check_kernel_dtype, default_backend, get_impl
from ._geometry_grad import geometry_requires_grad, rotate_with_angle_grad
from ._validation import (MAX_HEAD_DIM, check_bool, check_int, check_like, check_same_device,
                          check_tensor)

__all__ = ["rope", "rope_qk", "check_angles"]


def _check(name: str, x, angles, interleaved, rotary_dim) -> tuple[int, torch.Tensor]:
    """``(R, angles)`` for tokens ``x (B, S, H, D)``: the rotary width, and the angles with a
    batch of 1 broadcast to ``B`` (a stride-0 view)."""
    check_tensor(name, x, 4, TOKEN_DTYPES, "(B, S, H, D)")
    D = x.shape[-1]
    if not 0 < D <= MAX_HEAD_DIM:
        raise ValueError(f"{name}: head dim D must be in [1, {MAX_HEAD_DIM}], got D={D}")
    check_bool("interleaved", interleaved)
    R = D if rotary_dim is None else check_int("rotary_dim", rotary_dim, 2)
    if R % 2 or R > D:
        raise ValueError(f"rotary_dim must be even and <= D={D}"
                         f"{' (it defaults to D)' if rotary_dim is None else ''}, got {R}")
    return check_angles(name, x, angles, R)


def check_angles(name: str, x, angles, R: int) -> tuple[int, torch.Tensor]:
    """``(R, angles)``: ``angles`` of ``R/2`` pairs for tokens ``x (B, S, H, D)``, float32/64,
    ``(B, S, R/2)`` or ``(1, S, R/2)`` (broadcast to ``B`` as a stride-0 view)."""
    B, S = x.shape[:2]
    check_tensor("angles", angles, 3, GEOMETRY_DTYPES, "(B, S, rotary_dim / 2)")
    if angles.shape[0] not in (1, B) or tuple(angles.shape[1:]) != (S, R // 2):
        raise ValueError(f"angles must have shape (B, S, rotary_dim / 2) = {(B, S, R // 2)} "
                         f"or {(1, S, R // 2)}, got {tuple(angles.shape)}")
    check_same_device(name, x, angles=angles)
    return R, angles.expand(B, -1, -1)


def _run(op: str, tokens: tuple, angles, interleaved, R, backend):
    check_backend(op, backend)
    x = tokens[0]
    if backend == "auto":
        backend = default_backend(op, x.device, x.dtype)
    impl = get_impl(op, backend, x.device)
    check_kernel_dtype(op, backend, "q" if op == "rope_qk" else "x", x)
    if backend != "reference" and geometry_requires_grad(angles):
        out = rotate_with_angle_grad(impl, tokens, angles, interleaved=interleaved,
                                     rotary_dim=R)
        return out if op == "rope_qk" else out[0]
    return impl(*tokens, angles, interleaved=interleaved, rotary_dim=R)


def rope(x: torch.Tensor, angles: torch.Tensor, *, interleaved: bool = True,
         rotary_dim: int | None = None, backend: str = "auto") -> torch.Tensor:
    """Rotary embedding by precomputed angles: pair ``p`` of each head turns by
    ``angles[b, s, p]``.

    Args:
        x: ``(B, S, H, D)`` float16/bfloat16/float32/float64, any strides, ``D <= 256``.
        angles: ``(B, S, R/2)`` or ``(1, S, R/2)`` (broadcast) float32/float64, e.g. from
            ``paiworld.rope_angles_from_complex`` (Wan) or ``rope_angles_from_freqs`` (TE).
        interleaved: pair ``p`` is channels ``(2p, 2p+1)`` (RoFormer, Wan) if True, else
            ``(p, p + R/2)`` (rotate-half: GPT-NeoX, TransformerEngine).
        rotary_dim: ``R`` (default ``D``), even, ``<= D``: the first ``R`` channels rotate,
            the rest pass through unchanged.
        backend: ``"auto"``, ``"triton"``, ``"cpp"`` or ``"reference"``.

    Returns:
        ``(B, S, H, D)`` in ``x.dtype``; math in float32 (float64 for float64). Differentiable
        in ``x`` and, where they require grad, in the angles, on every backend.
    """
    R, angles = _check("x", x, angles, interleaved, rotary_dim)
    return _run("rope", (x,), angles, interleaved, R, backend)


def rope_qk(q: torch.Tensor, k: torch.Tensor, angles: torch.Tensor, *,
            interleaved: bool = True, rotary_dim: int | None = None,
            backend: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
    """``rope`` of q and k with one set of angles (one launch on the triton backend).

    Args:
        q, k: ``(B, S, H, D)``, one shape and dtype, each with any strides (e.g. slices of a
            packed qkv).
        angles, interleaved, rotary_dim, backend: as ``rope``.

    Returns:
        ``(q_rot, k_rot)``, each ``(B, S, H, D)`` in the input dtype, differentiable as ``rope``.
    """
    R, angles = _check("q", q, angles, interleaved, rotary_dim)
    check_like("k", k, "q", q)
    return _run("rope_qk", (q, k), angles, interleaved, R, backend)
