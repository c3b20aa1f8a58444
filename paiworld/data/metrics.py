"""Image quality against the ground truth: PSNR and SSIM per image.

SSIM follows Wang et al. (2004): local means, variances and covariance under an 11 x 11
Gaussian window (sigma 1.5) over the valid region, constants ``C1 = (0.01 L)^2`` and
``C2 = (0.03 L)^2`` for data range ``L``, averaged over the map and the colour channels.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["psnr", "ssim"]


def _check_pair(pred: torch.Tensor, target: torch.Tensor) -> None:
    for name, x in (("pred", pred), ("target", target)):
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
        if x.dim() < 3:
            raise ValueError(f"{name} must have shape (..., C, H, W), got {tuple(x.shape)}")
    if pred.shape != target.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)} must have "
                         "one shape")


def psnr(pred: torch.Tensor, target: torch.Tensor, *, data_range: float = 1.0) -> torch.Tensor:
    """Peak signal-to-noise ratio ``10 log10(L^2 / mean((pred - target)^2))`` per image.

    Args:
        pred, target: ``(..., C, H, W)`` images of one shape, values in ``[0, data_range]``.
        data_range: ``L``, the value range.

    Returns:
        ``(...)`` float64 decibels (``inf`` for identical images).
    """
    _check_pair(pred, target)
    mse = (pred.double() - target.double()).square().mean(dim=(-3, -2, -1))
    return 10.0 * torch.log10(data_range ** 2 / mse)


def _gaussian_window(size: int, sigma: float, like: torch.Tensor) -> torch.Tensor:
    x = torch.arange(size, dtype=like.dtype, device=like.device) - (size - 1) / 2
    g = torch.exp(-x.square() / (2 * sigma ** 2))
    g = g / g.sum()
    return (g[:, None] * g[None, :])[None, None]


def ssim(pred: torch.Tensor, target: torch.Tensor, *, data_range: float = 1.0,
         window: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """Structural similarity per image (1 for identical images, lower is worse).

    Args:
        pred, target: ``(..., C, H, W)`` images of one shape, ``H, W >= window``.
        data_range: the value range ``L``.
        window, sigma: the Gaussian window's side and standard deviation.

    Returns:
        ``(...)`` float64, the mean of the SSIM map over the valid region and the channels.
    """
    _check_pair(pred, target)
    H, W = pred.shape[-2:]
    if H < window or W < window:
        raise ValueError(f"images of {H}x{W} pixels are smaller than the {window}x{window} "
                         "SSIM window")
    lead = pred.shape[:-2]
    x = pred.double().reshape(-1, 1, H, W)
    y = target.double().reshape(-1, 1, H, W)
    g = _gaussian_window(window, sigma, x)
    mu_x, mu_y = F.conv2d(x, g), F.conv2d(y, g)
    var_x = F.conv2d(x * x, g) - mu_x.square()
    var_y = F.conv2d(y * y, g) - mu_y.square()
    cov = F.conv2d(x * y, g) - mu_x * mu_y
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    ssim_map = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)
                / ((mu_x.square() + mu_y.square() + c1) * (var_x + var_y + c2)))
    return ssim_map.mean(dim=(-2, -1)).reshape(lead).mean(-1)
