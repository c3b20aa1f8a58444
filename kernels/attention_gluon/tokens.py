"""Host side the Gluon attention launchers share: which token tensors the kernels can read, and
their TMA descriptors."""
from __future__ import annotations

import torch
from triton.experimental.gluon import language as gl
from triton.experimental.gluon.nvidia.hopper import TensorDescriptor

from .._launch import tma_addressable

__all__ = ["GL_DTYPES", "supported", "token_descriptor"]

GL_DTYPES = {torch.bfloat16: gl.bfloat16, torch.float16: gl.float16}


def supported(q: torch.Tensor) -> bool:
    """Whether tokens like ``q`` (``(B, S, H, D)``) can take the Gluon kernels: a CUDA tensor on
    a compute capability 9.0 device, bfloat16 or float16, D 64 or 128, TMA-addressable."""
    return (q.dim() == 4 and q.device.type == "cuda" and q.dtype in GL_DTYPES
            and q.shape[-1] in (64, 128) and torch.version.hip is None
            and torch.cuda.get_device_capability(q.device) == (9, 0)
            and (q.numel() == 0 or tma_addressable(q)))


def token_descriptor(x: torch.Tensor, rows: int) -> TensorDescriptor:
    """4-D descriptor of a ``(B, S, H, D)`` tensor with boxes ``[1, rows, 1, D]``."""
    box = [1, rows, 1, x.shape[-1]]
    layout = gl.NVMMASharedLayout.get_default_for(box, GL_DTYPES[x.dtype])
    return TensorDescriptor(x, list(x.shape), list(x.stride()), box, layout)
