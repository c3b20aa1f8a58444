"""Where the Triton backend's launchers hand a call to the Gluon kernels for sm_90
(``..attention_gluon``), and the calls themselves on tokens already rotated.

Forward: full attention (GQA included), bfloat16/float16, D 64 or 128, TMA-addressable tokens.
Backward: the same without GQA and at D 128 only: at D 64 the Triton backward is as fast
(``benchmarks/tune_attention_gluon_backward.py``; numbers in ``benchmarks/results/``). Both
return what the Triton launchers return for plain attention, so either side can pair with
the other. Other devices never import Gluon: the predicates answer False before any import.
"""
from __future__ import annotations

import torch

from .._launch import tma_addressable

__all__ = ["forward_reads", "backward_reads", "forward", "backward"]

# The head dims the Gluon backward takes (module docstring).
BACKWARD_HEAD_DIMS = (128,)


def forward_reads(q, k, v) -> bool:
    """q, k and v are CUDA tensors the Gluon forward reads (``attention_gluon.tokens.supported``
    for q, whose device, dtype and head dim ``paiworld.ops`` made k's and v's; k and v
    TMA-addressable)."""
    if q.device.type != "cuda":
        return False
    from ..attention_gluon.tokens import supported

    return supported(q) and tma_addressable(k) and tma_addressable(v)


def backward_reads(dout, q, k, v, out) -> bool:
    """The Gluon backward takes these tensors: what the forward reads, k and v with q's heads,
    a head dim of ``BACKWARD_HEAD_DIMS``, dout and out TMA-addressable too."""
    return (q.shape[-1] in BACKWARD_HEAD_DIMS and k.shape == q.shape and v.shape == q.shape
            and forward_reads(q, k, v) and tma_addressable(dout) and tma_addressable(out))


def forward(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, softmax_scale: float):
    """``(out, lse)`` of plain attention by the Gluon forward: q ``(B, S, H, D)``, k and v
    ``(B, S, H_kv, D)``; out ``(B, S, H, D)`` contiguous in q's dtype, lse ``(B, H, S)``
    float32 (natural log)."""
    from ..attention_gluon.launch import gluon_attention_forward

    return gluon_attention_forward(q, k, v, softmax_scale)


def backward(dout, dlse, q, k, v, out, lse, softmax_scale: float):
    """``(dq, dk, dv)`` of plain attention by the Gluon backward (q and k as the forward read
    them): ``(B, S, H, D)`` each, contiguous in q's dtype. dlse ``(B, H, S)`` or None."""
    from ..attention_gluon.backward_launch import gluon_attention_backward

    return gluon_attention_backward(dout, q, k, v, out, lse, softmax_scale, dlse)
