"""Angles for ``paiworld.ops.rope`` from the frequency tensors other libraries build.

``ops.rope`` turns pair ``p`` of token ``s`` by ``angles[b, s, p]``, shape ``(B or 1, S, R/2)``.
Wan builds complex rotations ``exp(i a)`` and rotates interleaved pairs; TransformerEngine
builds ``freqs`` holding every angle twice (``cat([a, a])`` for rotate-half, each angle
repeated for interleaved) in a ``(S, 1, 1, R)`` tensor. These recover ``a``.
"""
from __future__ import annotations

import torch

__all__ = ["rope_angles_from_complex", "rope_angles_from_freqs"]


def rope_angles_from_complex(freqs_cis: torch.Tensor) -> torch.Tensor:
    """Angles of Wan-style complex rotations, for ``ops.rope(..., interleaved=True)``.

    Args:
        freqs_cis: complex64/complex128 ``exp(i a)`` of shape ``(S, R/2)``, ``(S, 1, R/2)``
            (Wan's, with a head axis) or ``(B, S, R/2)``.

    Returns:
        ``(1 or B, S, R/2)`` angles in ``(-pi, pi]``, float32 (float64 for complex128). A turn
        of ``a`` and of ``a + 2 pi`` is the same rotation, so the wrapped angle rotates alike.
    """
    if not isinstance(freqs_cis, torch.Tensor) or not freqs_cis.is_complex():
        raise TypeError(f"freqs_cis must be a complex tensor, got "
                        f"{getattr(freqs_cis, 'dtype', type(freqs_cis).__name__)}")
    if freqs_cis.dim() == 3 and freqs_cis.shape[1] == 1:
        freqs_cis = freqs_cis.squeeze(1)
    if freqs_cis.dim() == 2:
        freqs_cis = freqs_cis.unsqueeze(0)
    if freqs_cis.dim() != 3:
        raise ValueError(f"freqs_cis must have shape (S, R/2), (S, 1, R/2) or (B, S, R/2), "
                         f"got {tuple(freqs_cis.shape)}")
    return torch.angle(freqs_cis)


def rope_angles_from_freqs(freqs: torch.Tensor, *, interleaved: bool = False) -> torch.Tensor:
    """Angles of a TransformerEngine-style ``freqs`` tensor, for ``ops.rope`` with the same
    ``interleaved``.

    Args:
        freqs: float32/float64 ``(S, 1, 1, R)`` (or ``(S, R)``) holding each angle twice: the
            halves ``[a, a]`` (rotate-half, ``interleaved=False``) or adjacent pairs
            ``[a0, a0, a1, a1, ...]`` (``interleaved=True``).
        interleaved: which of the two layouts ``freqs`` has.

    Returns:
        ``(1, S, R/2)`` angles of ``freqs``' dtype. A ValueError if the two copies of an angle
        differ (``freqs`` is not in that layout).
    """
    if not isinstance(freqs, torch.Tensor) or freqs.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"freqs must be a float32/float64 tensor, got "
                        f"{getattr(freqs, 'dtype', type(freqs).__name__)}")
    if freqs.dim() == 4 and freqs.shape[1:3] == (1, 1):
        freqs = freqs.reshape(freqs.shape[0], freqs.shape[3])
    if freqs.dim() != 2 or freqs.shape[1] % 2:
        raise ValueError(f"freqs must have shape (S, 1, 1, R) or (S, R) with R even, got "
                         f"{tuple(freqs.shape)}")
    half = freqs.shape[1] // 2
    first, second = ((freqs[:, 0::2], freqs[:, 1::2]) if interleaved
                     else (freqs[:, :half], freqs[:, half:]))
    same = (first == second) | (first.isnan() & second.isnan())  # NaN in, NaN out
    if not bool(same.all()):
        layout = "adjacent pairs" if interleaved else "halves"
        raise ValueError(f"freqs must hold each angle twice (as {layout}: "
                         f"interleaved={interleaved}); its two copies differ")
    return first.unsqueeze(0)
