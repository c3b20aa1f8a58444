"""Backend resolution: which implementation runs an op, with a clear error when none can.

Backends: ``"reference"`` (pure PyTorch, any device), ``"triton"`` (``paiworld.kernels``: CUDA
tensors, or CPU tensors under ``TRITON_INTERPRET=1``), ``"cpp"`` (``paiworld._cpp``: CPU tensors,
built on first use), and for attention ``"sdpa"``. Nothing here touches a GPU at import time.
"""
from __future__ import annotations


import importlib.util
from types import ModuleType
from typing import Callable

import torch

from paiworld.kernels._interpreter import interpreting

__all__ = ["BackendUnavailableError", "available_backends", "get_impl", "check_backend"]

_BACKENDS = {
    "geo_rope": ("auto", "triton", "cpp", "reference"),
    "geo_rope_qk": ("auto", "triton", "cpp", "reference"),
    "cross_view_attention": ("auto", "triton", "cpp", "sdpa", "reference"),
    "relation_loss": ("auto", "triton", "cpp", "reference"),
}


class BackendUnavailableError(RuntimeError):
    """The requested backend is not built, not installed, or not usable for the tensors' device."""


def check_backend(op: str, backend) -> None:
    if not isinstance(backend, str):
        raise TypeError(f"backend must be a str, got {type(backend).__name__}")
    if backend not in _BACKENDS[op]:
        raise ValueError(f"backend must be one of {_BACKENDS[op]} for {op}, got {backend!r}")


_HAS_TRITON = importlib.util.find_spec("triton") is not None  # looks, does not import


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


def _module(backend: str, op: str) -> ModuleType:
    # Plain import statements, not importlib: torch.compile traces them without a graph break.
    if backend == "reference":
        import paiworld.reference as reference

        return reference
    if backend == "triton":
        from paiworld.kernels import op_module

        return op_module(op)
    from paiworld import _cpp

    return _cpp.load()


def _problem(backend: str, device: torch.device) -> str | None:
    if backend == "triton":
        return _triton_problem(device)
    if backend == "cpp":
        return _cpp_problem(device)
    return None


def available_backends(op: str, device: torch.device | str) -> list[str]:
    """Backends (other than ``"auto"``) that can run ``op`` on tensors of ``device``."""
    device = torch.device(device)
    return [b for b in _BACKENDS[op] if b != "auto" and _problem(b, device) is None]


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
    """The fastest correct backend for ``op`` on tensors of ``device`` and ``dtype``
    (attention decides per shape). The Triton kernels take 16/32-bit floats: float64 on CUDA
    runs the reference."""
    if device.type == "cuda" and _triton_problem(device) is None and dtype != torch.float64:
        return "triton"
    if device.type == "cpu" and _cpp_problem(device) is None:
        return "cpp"
    return "reference"
