"""Small building blocks shared by the attention modules and the DiT: per-head RMSNorm, the
AdaLN-Zero modulation, the qkv projection and the MLP."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from paiworld._dtypes import compute_dtype

__all__ = ["HeadRMSNorm", "AdaLNModulation", "modulate", "QKVProjection", "FeedForward",
           "check_backend", "rope_backend"]

_ATTENTION_BACKENDS = ("auto", "triton", "cpp", "sdpa", "reference")


def check_backend(backend) -> str:
    """Validate an attention backend name (one of ``paiworld.ops.cross_view_attention``'s)."""
    if not isinstance(backend, str):
        raise TypeError(f"backend must be a str, got {type(backend).__name__}")
    if backend not in _ATTENTION_BACKENDS:
        raise ValueError(f"backend must be one of {_ATTENTION_BACKENDS}, got {backend!r}")
    return backend


def rope_backend(attention_backend: str) -> str:
    """The ``ops.geo_rope_qk`` backend matching an attention backend (``sdpa`` has none)."""
    return "auto" if attention_backend == "sdpa" else attention_backend


class HeadRMSNorm(nn.Module):
    """RMSNorm over the last (head) dim with a learned ``(D,)`` gain; math in float32.

    ``y = x / sqrt(mean(x^2) + eps) * weight``, output in ``x``'s dtype.
    """

    def __init__(self, head_dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(head_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        cd = compute_dtype(x.dtype)
        y = F.rms_norm(x.to(cd), (x.shape[-1],), self.weight.to(cd), self.eps)
        return y.to(x.dtype)


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """AdaLN: ``x * (1 + scale) + shift`` with ``shift, scale`` broadcast from ``(B, 1.., C)``."""
    return x * (1 + scale) + shift


class AdaLNModulation(nn.Module):
    """``num_chunks`` per-sample vectors ``Linear(SiLU(cond))``, zero at init (AdaLN-Zero).

    Args:
        cond_dim: width of the conditioning vector ``cond (B, cond_dim)``.
        dim: width of each produced vector.
        num_chunks: how many vectors (e.g. shift, scale, gate).
    """

    def __init__(self, cond_dim: int, dim: int, num_chunks: int):
        super().__init__()
        self.num_chunks = num_chunks
        self.linear = nn.Linear(cond_dim, num_chunks * dim)
        nn.init.zeros_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)

    def forward(self, cond: torch.Tensor, ndim: int) -> tuple[torch.Tensor, ...]:
        """``num_chunks`` tensors of shape ``(B, 1, .., 1, dim)`` with ``ndim`` dims, to
        broadcast against an ``ndim``-dim activation ``(B, .., dim)``."""
        if cond.dim() != 2:
            raise ValueError(f"cond must have shape (B, cond_dim), got {tuple(cond.shape)}")
        out = self.linear(F.silu(cond))
        out = out.view(cond.shape[0], *([1] * (ndim - 2)), out.shape[-1])
        return out.chunk(self.num_chunks, dim=-1)


class QKVProjection(nn.Module):
    """Fused qkv projection with optional per-head RMSNorm of q and k.

    Maps ``x (N, S, C)`` to ``q, k, v``, each ``(N, S, H, D)`` with ``D = C / H`` (v is a
    strided view of the packed projection).
    """

    def __init__(self, dim: int, num_heads: int, *, qk_norm: bool = True):
        super().__init__()
        if dim % num_heads != 0:
            raise ValueError(f"dim={dim} must be a multiple of num_heads={num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm = HeadRMSNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = HeadRMSNorm(self.head_dim) if qk_norm else nn.Identity()

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        N, S, _ = x.shape
        q, k, v = self.qkv(x).view(N, S, 3, self.num_heads, self.head_dim).unbind(2)
        return self.q_norm(q), self.k_norm(k), v


class FeedForward(nn.Module):
    """``Linear -> GELU(tanh) -> Linear`` MLP of hidden width ``hidden_dim``."""

    def __init__(self, dim: int, hidden_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))
