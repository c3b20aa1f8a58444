"""Launch helpers shared by the kernel modules."""
from __future__ import annotations

import contextlib

import torch

__all__ = ["device_guard"]


def device_guard(t: torch.Tensor) -> contextlib.AbstractContextManager:
    """Make ``t``'s GPU current for a launch (Triton launches on the current device, which may
    be another one); a no-op for CPU tensors (the interpreter)."""
    return torch.cuda.device(t.device) if t.device.type == "cuda" else contextlib.nullcontext()
