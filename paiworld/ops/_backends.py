"""Backend dispatch: the registry of which backend implements which op, where each runs, the
``"auto"`` rules, and a clear error when a backend cannot run.

Backends: ``"reference"`` (pure PyTorch, any device), ``"triton"`` (``paiworld.kernels``: CUDA
tensors, or CPU tensors under ``TRITON_INTERPRET=1``), ``"cpp"`` (``paiworld._cpp``: CPU
tensors, built on first use), and for attention ``"sdpa"`` (Geo-RoPE, then PyTorch's
``scaled_dot_product_attention``). Nothing here imports a backend or touches a GPU at import
time.
"""
from __future__ import annotations

import importlib.util
from types import ModuleType
from typing import Callable

import torch

from paiworld._dtypes import KERNEL_TOKEN_DTYPES, dtype_names
from paiworld.errors import BackendUnavailableError
from paiworld.kernels._interpreter import interpreting

__all__ = ["BACKENDS", "available_backends", "check_backend", "get_impl", "default_backend",
           "attention_auto_backend", "check_kernel_dtype"]

# op -> the backends that implement it ("auto" picks one of them per call).
BACKENDS: dict[str, tuple[str, ...]] = {
    "geo_rope": ("triton", "cpp", "reference"),
    "geo_rope_qk": ("triton", "cpp", "reference"),
    "rope": ("triton", "cpp", "reference"),
    "rope_qk": ("triton", "cpp", "reference"),
    "cross_view_attention": ("triton", "cpp", "sdpa", "reference"),
    "relation_loss": ("triton", "cpp", "reference"),
    "qk_norm_rope": ("triton", "cpp", "reference"),
}
# backend="auto" takes the fused attention kernels for 16-bit heads up to this width; wider
# heads run Triton Geo-RoPE, then SDPA (cuDNN), which measures faster there
# (``benchmarks/bench_cross_view_attention.py``; numbers in ``benchmarks/results/``).
_FUSED_MAX_HEAD_DIM = 32

_HAS_TRITON = importlib.util.find_spec("triton") is not None  # looks, does not import


def check_backend(op: str, backend) -> None:
    """``backend`` is ``"auto"`` or one of ``BACKENDS[op]`` (TypeError / ValueError)."""
    if not isinstance(backend, str):
        raise TypeError(f"backend must be a str, got {type(backend).__name__}")
    choices = ("auto", *BACKENDS[op])
    if backend not in choices:
        raise ValueError(f"backend must be one of {choices} for {op}, got {backend!r}")


def check_kernel_dtype(op: str, backend: str, name: str, x: torch.Tensor) -> None:
    """The Triton kernels compute in float32 and take 16/32-bit tokens: a TypeError naming
    ``name`` for anything else (float64 runs on the ``"reference"`` and ``"cpp"`` backends)."""
    if backend == "triton" and x.dtype not in KERNEL_TOKEN_DTYPES:
        raise TypeError(f"{name}: the triton backend of {op} takes "
                        f"{dtype_names(KERNEL_TOKEN_DTYPES)} tensors, got {x.dtype}; float64 "
                        "runs on backend='reference' (or 'cpp' for CPU tensors)")


def _triton_problem(device: torch.device) -> str | None:
    if not _HAS_TRITON:
        return "triton is not installed"
    if device.type == "cuda":
        return None
    if device.type == "cpu" and interpreting():
        return None
    return (f"the triton backend needs CUDA tensors (or CPU tensors with TRITON_INTERPRET=1 "
            f"set before triton is imported), got tensors on {device}")


def _cpp_problem(device: torch.device) -> str | None:
    if device.type != "cpu":
        return f"the cpp backend runs on CPU tensors, got tensors on {device}"
    from paiworld import _cpp

    return _cpp.unavailable_reason()


def _problem(backend: str, device: torch.device) -> str | None:
    if backend == "triton":
        return _triton_problem(device)
    if backend == "cpp":
        return _cpp_problem(device)
    return None


def _triton_module(op: str) -> ModuleType:
    # Plain import statements, not importlib: torch.compile traces them without a graph break.
    if op in ("geo_rope", "geo_rope_qk"):
        from paiworld.kernels.geo_rope import op as module
    elif op in ("rope", "rope_qk"):
        from paiworld.kernels.rope import op as module
    elif op == "cross_view_attention":
        from paiworld.kernels.attention import op as module
    elif op == "qk_norm_rope":
        from paiworld.kernels.qk_norm_rope import op as module
    else:
        from paiworld.kernels.relation_loss import op as module
    return module


def _module(backend: str, op: str) -> ModuleType:
    if backend == "reference":
        import paiworld.reference as reference

        return reference
    if backend == "triton":
        return _triton_module(op)
    from paiworld import _cpp

    return _cpp.load()


def available_backends(op: str, device: torch.device | str) -> list[str]:
    """Backends (other than ``"auto"``) that can run ``op`` on tensors of ``device``."""
    device = torch.device(device)
    return [b for b in BACKENDS[op] if _problem(b, device) is None]


def get_impl(op: str, backend: str, device: torch.device) -> Callable:
    """The function implementing ``op`` in ``backend``; raises ``BackendUnavailableError``."""
    problem = _problem(backend, device)
    if problem is not None:
        raise BackendUnavailableError(f"{op}: backend {backend!r} is unavailable: {problem}")
    try:
        fn = getattr(_module(backend, op), op, None)
    except ImportError as err:
        raise BackendUnavailableError(f"{op}: backend {backend!r} failed to import: {err}") from err
    if fn is None:
        raise BackendUnavailableError(f"{op}: backend {backend!r} has no implementation of it "
                                      "in this build")
    return fn


def default_backend(op: str, device: torch.device, dtype: torch.dtype) -> str:
    """What ``"auto"`` runs for a (Geo-)RoPE, RMSNorm + RoPE or relation-loss op on tensors of
    ``device`` and ``dtype``: the Triton kernels on CUDA (float64 runs the reference), the C++
    kernels on CPU where the op has them and they build, else the reference."""
    if device.type == "cuda" and _triton_problem(device) is None and dtype != torch.float64:
        return "triton"
    if device.type == "cpu" and "cpp" in BACKENDS[op] and _cpp_problem(device) is None:
        return "cpp"
    return "reference"


def attention_auto_backend(device: torch.device, dtype: torch.dtype, head_dim: int, *,
                           return_lse: bool, masked: bool = False, gqa: bool = False,
                           gluon: bool = False) -> str:
    """What ``"auto"`` runs for ``cross_view_attention`` of tokens on ``device``.

    CUDA (Triton installed, 16/32-bit tokens): ``"triton"`` (the fused kernels) when
    ``return_lse`` (SDPA offers no lse) or for 16-bit heads of at most 32 channels, where the
    fused kernel's single pass measures faster, with Geo-RoPE and without; else ``"sdpa"``
    (Triton Geo-RoPE of q and k, then ``scaled_dot_product_attention``, which picks cuDNN
    where it can). float32 tokens go to SDPA too: the fused kernel's float32 path uses exact
    FMA dots. Elsewhere: ``"sdpa"``, or ``"reference"`` when ``return_lse`` (neither SDPA nor
    the C++ backend returns lse). ``masked`` (a group mask) with 16-bit tokens on CUDA: the
    fused kernels (the Gluon ones on sm_90), which skip forbidden block pairs where SDPA
    computes every score under a dense mask (they measure faster than it and than
    FlexAttention at the view and causal-frame masks of
    ``benchmarks/bench_attention_masks.py``); float32 masked tokens: the sdpa backend.
    ``gqa`` (k/v with fewer heads, no mask): SDPA
    (``enable_gqa``), which measures faster than the fused kernel there. ``gluon`` (the
    triton backend runs the call on its Gluon kernels: ``cross_view_attention`` asks, for an
    sm_90 GPU and 16-bit heads of 64 or 128; with gradients only where the Gluon backward sums
    dQ in its dK/dV kernel): ``"triton"``. With Geo-RoPE those kernels measure faster than
    Geo-RoPE + cuDNN there, forward and forward+backward (``benchmarks/RESULTS.md``).
    """
    if device.type != "cuda" or _triton_problem(device) is not None or dtype == torch.float64:
        return "reference" if return_lse else "sdpa"
    if return_lse:
        return "triton"
    if masked:
        return "triton" if dtype in (torch.float16, torch.bfloat16) else "sdpa"
    if gqa:
        return "sdpa"
    if gluon:
        return "triton"
    if dtype in (torch.float16, torch.bfloat16) and head_dim <= _FUSED_MAX_HEAD_DIM:
        return "triton"
    return "sdpa"
