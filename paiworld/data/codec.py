"""A fixed, invertible patch encoding of RGB clips into "latents" (the demo's VAE stand-in).

Each ``p x p`` patch of each colour channel goes through the orthonormal 2-D DCT-II, so a
latent channel is one (colour, spatial frequency) coefficient of a patch: channel
``c * p^2 + ky * p + kx`` holds colour ``c`` at vertical frequency ``ky``, horizontal ``kx``
(``ky = kx = 0``: the patch mean times ``p``). Pixels are first mapped from ``[0, 1]`` to
``[-1, 1]``, and the coefficients divided by one global ``scale`` (``PatchCodec.fit`` picks the
std of the data, as latent-diffusion VAEs ship a scaling factor). The map is orthogonal up to
that scale, so squared error in latent space is squared pixel error times
``4 / scale^2``, and ``decode(encode(x)) == x`` up to float rounding.
"""
from __future__ import annotations

import math

import torch

__all__ = ["PatchCodec", "dct_matrix"]


def dct_matrix(n: int, *, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """``(n, n)`` orthonormal DCT-II matrix ``D`` (``D @ D.T = I``), row ``k`` = frequency ``k``."""
    k = torch.arange(n, dtype=torch.float64).unsqueeze(1)
    i = torch.arange(n, dtype=torch.float64).unsqueeze(0)
    D = torch.cos(math.pi * (i + 0.5) * k / n) * math.sqrt(2.0 / n)
    D[0] /= math.sqrt(2.0)
    return D.to(dtype)


class PatchCodec:
    """Space-to-depth by ``patch_size`` plus a per-patch orthonormal DCT, divided by ``scale``.

    Args:
        patch_size: ``p``; images of ``(H, W)`` give latents of ``(H/p, W/p)``.
        scale: positive float dividing the coefficients (``fit`` computes it from data).
    """

    def __init__(self, patch_size: int = 4, scale: float = 1.0):
        if not isinstance(patch_size, int) or isinstance(patch_size, bool) or patch_size < 1:
            raise ValueError(f"patch_size must be a positive int, got {patch_size!r}")
        if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be a positive finite number, got {scale!r}")
        self.patch_size = patch_size
        self.scale = float(scale)

    @classmethod
    def fit(cls, rgb: torch.Tensor, patch_size: int = 4) -> "PatchCodec":
        """A codec whose latents of ``rgb`` (``(..., 3, T, H, W)``) have unit std overall."""
        std = float(cls(patch_size).encode(rgb).std())
        return cls(patch_size, scale=std if std > 0 else 1.0)

    def latent_channels(self, image_channels: int = 3) -> int:
        """``C = image_channels * p^2``."""
        return image_channels * self.patch_size ** 2

    def _basis(self, x: torch.Tensor) -> torch.Tensor:
        return dct_matrix(self.patch_size, dtype=x.dtype).to(x.device)

    def encode(self, rgb: torch.Tensor) -> torch.Tensor:
        """``rgb (..., c, T, H, W)`` in ``[0, 1]`` -> latents ``(..., c * p^2, T, H/p, W/p)``."""
        p = self.patch_size
        if rgb.dim() < 4:
            raise ValueError(f"rgb must have shape (..., c, T, H, W), got {tuple(rgb.shape)}")
        *lead, c, T, H, W = rgb.shape
        if H % p or W % p:
            raise ValueError(f"image size {(H, W)} must be divisible by patch_size={p}")
        x = (rgb * 2 - 1).reshape(*lead, c, T, H // p, p, W // p, p)
        D = self._basis(x)
        # coeff[ky, kx] = sum_{i, j} D[ky, i] x[i, j] D[kx, j]
        coeff = torch.einsum("ai,...cthiwj,bj->...cabthw", D, x, D)
        return coeff.reshape(*lead, c * p * p, T, H // p, W // p) / self.scale

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """Inverse of ``encode``: ``(..., c * p^2, T, h, w)`` -> ``(..., c, T, h*p, w*p)``.

        No clamping: values outside ``[0, 1]`` stay visible (clamp for display).
        """
        p = self.patch_size
        if latents.dim() < 4:
            raise ValueError(f"latents must have shape (..., C, T, h, w), got "
                             f"{tuple(latents.shape)}")
        *lead, C, T, h, w = latents.shape
        if C % (p * p):
            raise ValueError(f"latent channels C={C} must be a multiple of patch_size^2={p * p}")
        coeff = (latents * self.scale).reshape(*lead, C // (p * p), p, p, T, h, w)
        D = self._basis(coeff)
        x = torch.einsum("ai,...cabthw,bj->...cthiwj", D, coeff, D)
        return (x.reshape(*lead, C // (p * p), T, h * p, w * p) + 1) / 2
