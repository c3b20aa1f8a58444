"""Small building blocks shared by the attention modules and the DiT: per-head RMSNorm, the
AdaLN-Zero modulation, the qkv projection and the MLP, and the argument checks of their
constructors and forwards (shapes and Python values only: no device sync)."""
from __future__ import annotations

import math
import numbers

import torch
import torch.nn.functional as F
from torch import nn

from paiworld._dtypes import compute_dtype
from paiworld.ops import _backends
from paiworld.ops._validation import MAX_HEAD_DIM, check_bool, check_int

__all__ = ["HeadRMSNorm", "AdaLNModulation", "modulate", "QKVProjection", "FeedForward",
           "check_backend", "check_rope_backend", "check_heads", "check_positive_real",
           "check_hidden_width", "check_channels", "check_cond"]


def check_backend(backend) -> str:
    """Validate an attention backend name (``"auto"`` or one of
    ``paiworld.ops.cross_view_attention``'s in ``ops._backends.BACKENDS``)."""
    _backends.check_backend("cross_view_attention", backend)
    return backend


def check_rope_backend(rope_backend, attention_backend: str) -> str:
    """The ``ops.geo_rope_qk`` backend of a Geo-RoPE layer: ``rope_backend`` if given (checked),
    else the one matching ``attention_backend`` (``"sdpa"`` has none: ``"auto"``)."""
    if rope_backend is None:
        return "auto" if attention_backend == "sdpa" else attention_backend
    _backends.check_backend("geo_rope_qk", rope_backend)
    return rope_backend


def check_heads(dim, num_heads, *, min_head_dim: int = 4) -> int:
    """``dim`` and ``num_heads`` positive ints, ``num_heads`` dividing ``dim``, and the head dim
    ``dim / num_heads`` a multiple of 4 in ``[min_head_dim, MAX_HEAD_DIM]`` (what the attention
    op and Geo-RoPE take); returns the head dim."""
    check_int("dim", dim, 1)
    check_int("num_heads", num_heads, 1)
    if dim % num_heads != 0:
        raise ValueError(f"dim={dim} must be a multiple of num_heads={num_heads}")
    head_dim = dim // num_heads
    if head_dim % 4 != 0 or not min_head_dim <= head_dim <= MAX_HEAD_DIM:
        raise ValueError(f"dim / num_heads = {head_dim} (the head dim, dim={dim}, num_heads="
                         f"{num_heads}) must be a multiple of 4 in [{min_head_dim}, "
                         f"{MAX_HEAD_DIM}]")
    return head_dim


def check_positive_real(name: str, value) -> float:
    """A finite real ``> 0`` (a bool is no number here); returns it as a float."""
    if not isinstance(value, numbers.Real) or isinstance(value, bool):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    if not 0 < value < math.inf:  # NaN fails too
        raise ValueError(f"{name} must be finite and > 0, got {value}")
    return float(value)


def check_hidden_width(dim: int, mlp_ratio) -> int:
    """The MLP hidden width ``int(dim * mlp_ratio)``, at least 1."""
    hidden = int(dim * check_positive_real("mlp_ratio", mlp_ratio))
    if hidden < 1:
        raise ValueError(f"mlp_ratio={mlp_ratio} gives an MLP hidden width "
                         f"int(dim * mlp_ratio) = {hidden} for dim={dim}; it must be >= 1")
    return hidden


def check_channels(name: str, x, ndim: int, layout: str, channels: int, what: str) -> None:
    """``x`` a tensor of ``ndim`` dims whose last dim is ``channels`` (``what`` says where
    that number comes from); shapes only, so no device sync."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() != ndim:
        raise ValueError(f"{name} must have shape {layout} ({ndim} dims), got {tuple(x.shape)}")
    if x.shape[-1] != channels:
        raise ValueError(f"{name} must have {channels} channels ({what}), got {x.shape[-1]}")


def check_cond(cond, batch: int, cond_dim: int, *, frames: int | None = None) -> None:
    """``cond`` is ``(batch, cond_dim)`` or ``(1, cond_dim)`` (broadcast over the batch), or,
    where the activation has ``frames`` frames, per frame ``(batch or 1, frames, cond_dim)``."""
    if not isinstance(cond, torch.Tensor):
        raise TypeError(f"cond must be a torch.Tensor, got {type(cond).__name__}")
    per_sample = cond.dim() == 2 and cond.shape[0] in (1, batch) and cond.shape[1] == cond_dim
    per_frame = (frames is not None and cond.dim() == 3 and cond.shape[0] in (1, batch)
                 and tuple(cond.shape[1:]) == (frames, cond_dim))
    if not (per_sample or per_frame):
        also = f" or (B, T, cond_dim) = {(batch, frames, cond_dim)}" if frames else ""
        raise ValueError(f"cond must have shape (B, cond_dim) = {(batch, cond_dim)} or "
                         f"{(1, cond_dim)}{also}, got {tuple(cond.shape)}")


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
        cond_dim: width of the conditioning vector ``cond (B, cond_dim)`` (or per frame
            ``(B, T, cond_dim)``).
        dim: width of each produced vector.
        num_chunks: how many vectors (e.g. shift, scale, gate).
    """

    def __init__(self, cond_dim: int, dim: int, num_chunks: int):
        super().__init__()
        check_int("cond_dim", cond_dim, 1)
        check_int("dim", dim, 1)
        check_int("num_chunks", num_chunks, 1)
        self.num_chunks = num_chunks
        self.linear = nn.Linear(cond_dim, num_chunks * dim)
        nn.init.zeros_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)

    def forward(self, cond: torch.Tensor, ndim: int) -> tuple[torch.Tensor, ...]:
        """``num_chunks`` tensors of shape ``(B, 1, .., 1, dim)`` (``cond (B, cond_dim)``) or
        ``(B, T, 1, .., 1, dim)`` (``cond (B, T, cond_dim)``) with ``ndim`` dims, to broadcast
        against an ``ndim``-dim activation ``(B, T, .., dim)``."""
        cond_dim = self.linear.in_features
        if cond.dim() not in (2, 3) or cond.shape[-1] != cond_dim or cond.dim() > ndim - 1:
            raise ValueError(f"cond must have shape (B, cond_dim) or (B, T, cond_dim) with "
                             f"cond_dim={cond_dim}, got {tuple(cond.shape)}")
        out = self.linear(F.silu(cond))
        out = out.view(*cond.shape[:-1], *([1] * (ndim - cond.dim())), out.shape[-1])
        return out.chunk(self.num_chunks, dim=-1)


def check_kv_heads(num_heads: int, num_kv_heads) -> int:
    """``num_kv_heads`` (None: ``num_heads``) a positive int dividing ``num_heads``."""
    if num_kv_heads is None:
        return num_heads
    check_int("num_kv_heads", num_kv_heads, 1)
    if num_heads % num_kv_heads != 0:
        raise ValueError(f"num_kv_heads={num_kv_heads} must divide num_heads={num_heads}")
    return num_kv_heads


class QKVProjection(nn.Module):
    """The q, k, v projections, with optional per-head RMSNorm of q and k.

    Maps ``x (N, S, C)`` to ``q (N, S, H, D)`` and ``k, v (N, S, H_kv, D)`` with ``D = C / H``
    (GQA/MQA when ``H_kv < H``). ``fused``: one ``qkv`` linear of ``C + 2 H_kv D`` outputs (q
    rows, then k, then v; q, k, v are strided views of its output); else ``q_proj``,
    ``k_proj``, ``v_proj``, as checkpoints with separate projections store them.

    Args:
        dim: ``C``. num_heads: ``H``. num_kv_heads: ``H_kv`` (None: ``H``).
        qk_norm: per-head RMSNorm of q and k. fused: one linear or three. bias: linear biases.
    """

    def __init__(self, dim: int, num_heads: int, *, num_kv_heads: int | None = None,
                 qk_norm: bool = True, fused: bool = True, bias: bool = True):
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = check_heads(dim, num_heads)
        self.num_kv_heads = check_kv_heads(num_heads, num_kv_heads)
        for name, value in (("qk_norm", qk_norm), ("fused", fused), ("bias", bias)):
            check_bool(name, value)
        self.fused = fused
        kv = self.num_kv_heads * self.head_dim
        self.widths = (dim, kv, kv)
        if fused:
            self.qkv = nn.Linear(dim, dim + 2 * kv, bias=bias)
        else:
            self.q_proj = nn.Linear(dim, dim, bias=bias)
            self.k_proj = nn.Linear(dim, kv, bias=bias)
            self.v_proj = nn.Linear(dim, kv, bias=bias)
        self.q_norm = HeadRMSNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = HeadRMSNorm(self.head_dim) if qk_norm else nn.Identity()

    def project(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(q, k, v)`` before the norms (views of the fused projection's output)."""
        N, S, _ = x.shape
        if self.fused:
            q, k, v = self.qkv(x).split(self.widths, dim=-1)
        else:
            q, k, v = self.q_proj(x), self.k_proj(x), self.v_proj(x)
        D = self.head_dim
        return tuple(t.view(N, S, t.shape[-1] // D, D) for t in (q, k, v))

    def norms(self) -> tuple[HeadRMSNorm, HeadRMSNorm] | None:
        """The q and k norms, for a rotary layer that fuses them (``GeoRoPE``, ``Rope3D``);
        None without ``qk_norm``."""
        return (self.q_norm, self.k_norm) if isinstance(self.q_norm, HeadRMSNorm) else None

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        q, k, v = self.project(x)
        return self.q_norm(q), self.k_norm(k), v


class FeedForward(nn.Module):
    """``Linear -> GELU(tanh) -> Linear`` MLP of hidden width ``hidden_dim``."""

    def __init__(self, dim: int, hidden_dim: int):
        super().__init__()
        check_int("dim", dim, 1)
        check_int("hidden_dim", hidden_dim, 1)
        self.fc1 = nn.Linear(dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))
