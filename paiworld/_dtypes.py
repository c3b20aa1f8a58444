"""The dtype rules every backend shares (a leaf module: references, kernels and ops import it)."""
from __future__ import annotations

import torch

__all__ = ["TOKEN_DTYPES", "GEOMETRY_DTYPES", "KERNEL_TOKEN_DTYPES", "compute_dtype", "dtype_names"]

# Token tensors (q, k, v, features) the ops accept.
TOKEN_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)
# Camera geometry and frequency ladders.
GEOMETRY_DTYPES = (torch.float32, torch.float64)
# Tokens the Triton kernels take: they compute in float32, so float64 goes to the reference.
KERNEL_TOKEN_DTYPES = (torch.float16, torch.bfloat16, torch.float32)


def compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype the math runs in for inputs of ``dtype``: float64 for float64, else float32."""
    return torch.float64 if dtype == torch.float64 else torch.float32


def dtype_names(dtypes) -> str:
    """``"float16, bfloat16, ..."``: dtypes as error messages name them."""
    return ", ".join(str(d).replace("torch.", "") for d in dtypes)
