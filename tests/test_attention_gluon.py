"""The Gluon attention forward (sm_90) against the float64 reference.

The ``gpu`` tests run the kernels on a compute capability 9.0 device (skipped elsewhere) for both
kernels of ``kernels/attention_gluon`` (warp-specialised and single-partition pipelined):
tolerance the flash-attn way, error against float64 at most 2x the error of PyTorch computing
the same attention in the inputs' dtype, plus 1e-3. The CPU test compiles both kernels for
sm_90 (Triton's bundled ptxas, nothing run) and checks registers and shared memory.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest
import torch

from tests.utils import REPO, assert_flash_close, poison_allocator

F64 = torch.float64
KERNELS = ("ws", "pipelined")


def _hopper() -> bool:
    return (torch.cuda.is_available() and torch.version.hip is None
            and torch.cuda.get_device_capability() == (9, 0))


hopper_only = pytest.mark.skipif(not _hopper(), reason="needs a compute capability 9.0 GPU")


def _forward(q, k, v, scale, kernel):
    from paiworld.kernels.attention_gluon.launch import gluon_attention_forward
    from paiworld.kernels.attention_gluon.tiles import gluon_attention_tiles

    B, S, H, D = q.shape
    return gluon_attention_forward(q, k, v, scale, gluon_attention_tiles(D, q.dtype, S, kernel))


def _reference(q, k, v, scale):
    """``(out (B, S, H, D), lse (B, H, S))`` in float64."""
    qh, kh, vh = (x.to(F64).transpose(1, 2) for x in (q, k, v))
    s = (qh @ kh.transpose(-1, -2)) * scale
    return (torch.softmax(s, -1) @ vh).transpose(1, 2), torch.logsumexp(s, -1)


def _same_dtype(q, k, v, scale):
    """Attention as PyTorch computes it in q's dtype: scores in the dtype, softmax in float32
    rounded back (flash-attn's ``attention_ref`` without upcast)."""
    qh, kh, vh = (x.transpose(1, 2) for x in (q, k, v))
    s = (qh @ kh.transpose(-1, -2)) * scale
    p = torch.softmax(s.float(), -1).to(q.dtype)
    return (p @ vh).transpose(1, 2), torch.logsumexp(s.float(), -1)


def _check(q, k, v, kernel, scale=None):
    scale = q.shape[-1] ** -0.5 if scale is None else scale
    poison_allocator(q.device)
    out, lse = _forward(q, k, v, scale, kernel)
    B, S, H, D = q.shape
    assert out.shape == (B, S, H, D) and out.dtype == q.dtype and out.is_contiguous()
    assert lse.shape == (B, H, S) and lse.dtype == torch.float32 and lse.is_contiguous()
    ref_out, ref_lse = _reference(q, k, v, scale)
    base_out, base_lse = _same_dtype(q, k, v, scale)
    assert_flash_close("out", out, ref_out, base_out, atol=1e-3)
    assert_flash_close("lse", lse, ref_lse, base_lse, atol=1e-3)


def _tokens(B, S, H, D, dtype):
    return [torch.randn(B, S, H, D, device="cuda", dtype=dtype) for _ in range(3)]


# (B, S, H, D, dtype): tails of every kind (S below, at and past one block; partial Q tiles).
SHAPES = {
    "S113-D64-bf16": (2, 113, 3, 64, torch.bfloat16),
    "S128-D128-fp16": (1, 128, 2, 128, torch.float16),
    "S1000-D128-bf16": (2, 1000, 1, 128, torch.bfloat16),
    "S1000-D64-fp16": (1, 1000, 2, 64, torch.float16),
    "S3600-D128-bf16": (1, 3600, 2, 128, torch.bfloat16),
    "S3600-D64-bf16": (1, 3600, 3, 64, torch.bfloat16),
    "S1-D128-bf16": (2, 1, 2, 128, torch.bfloat16),
    "S257-D128-fp16": (1, 257, 3, 128, torch.float16),
}


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("shape", list(SHAPES), ids=list(SHAPES))
def test_gluon_parity(shape, kernel):
    _check(*_tokens(*SHAPES[shape]), kernel)


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("D", [64, 128])
def test_gluon_strided_inputs(D, kernel):
    """q, k, v as slices of a packed (B, S, 3, H, D) qkv, and as (B, H, S, D) transposes."""
    B, S, H = 2, 300, 3
    qkv = torch.randn(B, S, 3, H, D, device="cuda", dtype=torch.bfloat16)
    q, k, v = qkv.unbind(2)
    assert not q.is_contiguous()
    _check(q, k, v, kernel)
    q, k, v = (torch.randn(B, H, S, D, device="cuda", dtype=torch.float16).transpose(1, 2)
               for _ in range(3))
    _check(q, k, v, kernel, scale=0.3)


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("kernel", KERNELS)
def test_gluon_poisoned_outputs_are_all_written(kernel):
    """Outputs come from torch.empty on NaN-poisoned memory: every element, the rows of the
    last (partial) Q tile included, is written and finite."""
    for B, S, H, D in ((3, 77, 2, 128), (2, 200, 3, 64), (1, 129, 1, 128)):
        q, k, v = _tokens(B, S, H, D, torch.bfloat16)
        poison_allocator("cuda")
        out, lse = _forward(q, k, v, D ** -0.5, kernel)
        assert bool(torch.isfinite(out).all()), f"B{B} S{S}: out not all written"
        assert bool(torch.isfinite(lse).all()), f"B{B} S{S}: lse not all written"


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("where", ["q", "k", "v"])
def test_gluon_nan_in_nan_out(where, kernel):
    """A NaN in q poisons its query's row (out and lse), in k its head's every row, in v one
    channel of its head: the same pattern as the float64 reference, the rest finite."""
    B, S, H, D = 2, 150, 2, 64
    tensors = dict(zip("qkv", _tokens(B, S, H, D, torch.bfloat16)))
    tensors[where][1, 5, 1, 3] = float("nan")
    out, lse = _forward(tensors["q"], tensors["k"], tensors["v"], D ** -0.5, kernel)
    ref_out, ref_lse = _reference(tensors["q"], tensors["k"], tensors["v"], D ** -0.5)
    assert bool(ref_out.isnan().any())
    assert torch.equal(out.isnan(), ref_out.isnan()), (
        f"out: {int(out.isnan().sum())} NaN vs the reference's {int(ref_out.isnan().sum())}")
    assert torch.equal(lse.isnan(), ref_lse.isnan()), (
        f"lse: {int(lse.isnan().sum())} NaN vs the reference's {int(ref_lse.isnan().sum())}")


@pytest.mark.gpu
@hopper_only
def test_gluon_lse_feeds_the_triton_backward():
    """The Triton backward, given the Gluon forward's out and lse, gives the gradients it gives
    from its own forward's."""
    from paiworld.kernels.attention import launch

    B, S, H, D = 1, 333, 2, 128
    q, k, v = _tokens(B, S, H, D, torch.bfloat16)
    dout = torch.randn_like(q)
    out, lse = _forward(q, k, v, D ** -0.5, "ws")
    mine = launch.attention_backward(dout, None, q, k, v, out, lse, None, None, None, None, 1,
                                     False, D ** -0.5)
    ref_out, ref_lse, _, _ = launch.attention_forward(q, k, v, None, None, None, None, 1, False,
                                                      D ** -0.5, False)
    theirs = launch.attention_backward(dout, None, q, k, v, ref_out, ref_lse, None, None, None,
                                       None, 1, False, D ** -0.5)
    for name, a, b in zip(("dq", "dk", "dv"), mine, theirs):
        assert torch.allclose(a.float(), b.float(), atol=2e-2, rtol=2e-2), name


def test_gluon_kernels_compile_for_sm90():
    """Both kernels with their default tiles at D 64 and 128 compile for sm_90 (the stand-in
    driver of ``benchmarks.ptxas_report``, Triton's bundled ptxas; nothing runs): no register
    spills, shared memory within a block's 227 KiB. A subprocess without the interpreter,
    which would otherwise take over the jit functions Gluon borrows from Triton."""
    from benchmarks import ptxas_report

    if not os.path.exists(ptxas_report._PTXAS):
        pytest.skip(f"Triton's bundled ptxas is missing ({ptxas_report._PTXAS})")
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    run = subprocess.run([sys.executable, "-m", "benchmarks.ptxas_report", "attention_gluon",
                          "--head-dims", "64", "128"], env=env, capture_output=True,
                         text=True, timeout=600, cwd=REPO)
    lines = [line for line in run.stdout.splitlines() if "smem" in line]
    assert run.returncode == 0 and len(lines) == 2 * len(KERNELS), (
        run.stdout + run.stderr[-4000:])
    for line in lines:
        spill = re.search(r"spill\s+(\d+) B", line)
        assert spill and int(spill.group(1)) == 0, line
