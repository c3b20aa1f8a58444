"""Where the Triton backend's launchers hand a call to the Gluon kernels for sm_90
(``..attention_gluon``), and the calls themselves on tokens already rotated.

Forward: full or group-masked attention, GQA included, bfloat16/float16, D 64 or 128,
TMA-addressable tokens. With Geo-RoPE k is rotated by the Geo-RoPE kernel, and q by the
attention kernel itself (each Q tile after its load) where ``rotates_q`` says so: at a head dim
of ``ROTATING_HEAD_DIMS`` when the rotated q is not kept for a backward; elsewhere q goes
through the Geo-RoPE kernel with k. The in-kernel rotation saves the pass over q and measured
faster than it at D 64 and 128 (``benchmarks/bench_cross_view_attention.py``: "gluon +
Geo-RoPE" against "triton fused + Geo-RoPE"). For a backward the pass stays: the variant that
also stores the rotated Q tiles measured slower than it at D 128 (the same benchmark's two
"gluon fwd+bwd" rows).
Backward: the same tokens and masks at a head dim of ``BACKWARD_HEAD_DIMS``; at one of
``REDUCING_HEAD_DIMS`` only full attention with q's heads, not under
``torch.use_deterministic_algorithms``: the calls whose dQ the dK/dV kernel sums by TMA
reduction, which measured faster than the Triton backward there, while with the dQ kernel the
Triton backward is as fast (``benchmarks/tune_attention_gluon_backward.py``). With Geo-RoPE the
backward takes the rotated tokens; at a head dim of ``EPILOGUE_ROTATION_HEAD_DIMS`` it turns dq
and dk back itself: dq as its float32 sum is cast (the dQ reduction) or in the dQ kernel's
epilogue, dk in the dK/dV kernel's epilogue or, where its tiles leave no room for the angles
(the split reduction at D 128), by a Geo-RoPE pass over dk alone (at D 128 faster on sm_90 in
the same tune tool than the dQ kernel's tiles with both epilogues and than a pass over dq and
dk: "ws + Geo-RoPE, epilogue" against "ws dq kernel + Geo-RoPE, epilogue" and "ws, then
Geo-RoPE kernel"); elsewhere the Geo-RoPE kernel turns them back after it (at D 64 the pass
measured faster in the same tune tool than the kernel's own rotation with the dQ reduction in
column chunks, dk in its epilogue and the dQ sum as it is cast, and than the Triton backward
with Geo-RoPE in
``benchmarks/bench_cross_view_attention.py``: "gluon fwd+bwd, Geo-RoPE kernel on q and k"
against "triton fused + Geo-RoPE"). With a group mask or GQA the Gluon kernels measured
faster than the Triton ones forward and backward at D 128
(``benchmarks/tune_attention_gluon_masks.py``; numbers in ``benchmarks/results/``).
Both return what the Triton launchers return, so either side can pair with the other. Other
devices never import Gluon: the predicates answer False before any import.
"""
from __future__ import annotations

import torch

from .._launch import tma_addressable

__all__ = ["forward_reads", "backward_reads", "rotates_q", "rotates_grads", "forward",
           "backward"]

# The head dims at which the Gluon forward may rotate Q itself, those at which the Gluon
# backward takes every call it reads, and those at which it takes the calls its default tiles'
# dQ reduction serves (module docstring; ``GluonBackwardTiles.reduces_dq``).
ROTATING_HEAD_DIMS = (64, 128)
BACKWARD_HEAD_DIMS = (128,)
REDUCING_HEAD_DIMS = (64,)
# The head dims at which the Gluon backward turns Geo-RoPE's dq and dk back itself.
EPILOGUE_ROTATION_HEAD_DIMS = (128,)


def forward_reads(q, k, v) -> bool:
    """q, k and v are CUDA tensors the Gluon forward reads (``attention_gluon.tokens.supported``
    for q, whose device, dtype and head dim ``paiworld.ops`` made k's and v's; k and v
    TMA-addressable)."""
    if q.device.type != "cuda":
        return False
    from ..attention_gluon.tokens import supported

    return supported(q) and tma_addressable(k) and tma_addressable(v)


def backward_reads(dout, q, k, v, out, masked: bool) -> bool:
    """The Gluon backward takes these tensors: what the forward reads, dout and out
    TMA-addressable too, at a head dim of ``BACKWARD_HEAD_DIMS``, or of ``REDUCING_HEAD_DIMS``
    where its default tiles reduce dQ for the call (``masked``: under a group mask; the
    backward gets the rotated tokens, so Geo-RoPE does not count)."""
    D = q.shape[-1]
    if D not in BACKWARD_HEAD_DIMS + REDUCING_HEAD_DIMS:
        return False
    if not (forward_reads(q, k, v) and tma_addressable(dout) and tma_addressable(out)):
        return False
    if D in BACKWARD_HEAD_DIMS:
        return True
    from ..attention_gluon.backward_tiles import gluon_backward_tiles

    tiles = gluon_backward_tiles(D, q.dtype, q.shape[1])
    return tiles.reduces_dq(q, k, masked=masked)


def rotates_q(q, keep_rotated: bool) -> bool:
    """The Gluon forward rotates q itself (given geometry) for tokens like ``q``, the rotated
    q kept for a backward (``keep_rotated``) or not."""
    return q.shape[-1] in ROTATING_HEAD_DIMS and not keep_rotated


def forward(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, softmax_scale: float,
            geometry=None, groups=None):
    """``(out, lse)`` of attention by the Gluon forward: q ``(B, S, H, D)``, k and v
    ``(B, S, H_kv, D)``, rotated by ``geometry`` (``attention_gluon.launch``; None: q and k
    arrive rotated), under the group mask ``groups`` (as the Triton launcher takes it; None:
    none); out ``(B, S, H, D)`` contiguous in q's dtype, lse ``(B, H, S)`` float32 (natural
    log; -inf where a query has no allowed key, whose out is 0)."""
    from ..attention_gluon.launch import gluon_attention_forward

    return gluon_attention_forward(q, k, v, softmax_scale, geometry=geometry, groups=groups)


def rotates_grads(q) -> bool:
    """The Gluon backward turns Geo-RoPE's dq and dk back in its epilogues (given geometry)
    for tokens like ``q``; else the Geo-RoPE kernel does it after the backward."""
    return q.shape[-1] in EPILOGUE_ROTATION_HEAD_DIMS


def backward(dout, dlse, q, k, v, out, lse, softmax_scale: float, groups=None,
             geometry=None):
    """``(dq, dk, dv)`` of attention by the Gluon backward (q and k as the forward read them,
    rotated; ``groups`` its mask): dq ``(B, S, H, D)``, dk and dv ``(B, S, H_kv, D)``,
    contiguous in q's dtype. dlse ``(B, H, S)`` or None. ``geometry`` (as ``forward`` takes
    it): dq and dk turned back by its rotation, the gradients of the unrotated q and k; None:
    those of the tokens given."""
    from ..attention_gluon.backward_launch import gluon_attention_backward

    return gluon_attention_backward(dout, q, k, v, out, lse, softmax_scale, dlse,
                                    groups=groups, geometry=geometry)
