"""The Gluon attention backward (sm_90) against the float64 reference.

The ``gpu`` tests run both modes of ``kernels/attention_gluon/backward.py`` (warp-specialised and
single-partition) on a compute capability 9.0 device (skipped elsewhere). Tolerance the
flash-attn way: each gradient's error against float64 autograd at most 3x the error of PyTorch's
own autograd through the same attention computed in the inputs' dtype, plus 1e-3. The backward
takes out and lse from the float64 reference (rounded as a forward would store them), so these
tests do not depend on a forward kernel; one test chains the Gluon forward. With Geo-RoPE the
kernel takes q and k rotated (the float64 rotation, rounded) and returns the gradients with
respect to the unrotated q and k, compared with autograd through the rotation and the attention.
The CPU test compiles every kernel for sm_90 (Triton's ptxas, nothing run) and checks
registers, spills, wgmma serialisation and shared memory.
"""
from __future__ import annotations

import dataclasses
import re

import pytest
import torch

from paiworld import reference
from paiworld.kernels.attention_gluon.backward_tiles import dq_reducible, gluon_backward_tiles
from paiworld.kernels.attention_gluon.geometry import table_descriptors
from paiworld.reference.cross_view_attention import token_mask
from tests.utils import (assert_flash_close, deterministic_algorithms, hopper_only,
                         poison_allocator, random_geometry, sm90_compile_lines)

F64 = torch.float64
KERNELS = ("ws", "pipelined")


def _backward(dout, q, k, v, out, lse, scale, dlse=None, kernel="ws", geometry=None,
              groups=None, **tiles):
    from paiworld.kernels.attention_gluon.backward_launch import gluon_attention_backward

    B, S, H, D = q.shape
    reducible = dq_reducible(q, k, groups is not None)
    policy = dataclasses.replace(gluon_backward_tiles(D, q.dtype, S, kernel, reducible),
                                 **tiles)
    return gluon_attention_backward(dout, q, k, v, out, lse, scale, dlse, policy, geometry,
                                    groups)


def _allowed(groups, S):
    """Bool ``(B or 1, 1, S, S)``: query i may attend to key j under ``groups``, or None."""
    if groups is None:
        return None
    table, group_size = groups
    return token_mask(S, group_size, table != 0, False, table.device)[:, None]


def _attention(q, k, v, scale, upcast: bool, allowed=None):
    """``(out (B, S, H, D), lse (B, H, S))``: in float64 (``upcast``), or as PyTorch computes
    it in q's dtype (scores in the dtype, softmax in float32 rounded back: flash-attn's
    ``attention_ref`` without upcast). k, v with fewer heads serve ``H / H_kv`` query heads
    each; ``allowed`` (``_allowed``): a query with no key gets out 0, lse -inf, no gradient."""
    qh, kh, vh = (x.to(F64) if upcast else x for x in (q, k, v))
    kh, vh = (x.repeat_interleave(q.shape[2] // k.shape[2], dim=2) for x in (kh, vh))
    qh, kh, vh = (x.transpose(1, 2) for x in (qh, kh, vh))
    s = (qh @ kh.transpose(-1, -2)) * scale
    s = s if upcast else s.float()
    if allowed is None:
        if upcast:
            return (torch.softmax(s, -1) @ vh).transpose(1, 2), torch.logsumexp(s, -1)
        p = torch.softmax(s, -1).to(q.dtype)
        return (p @ vh).transpose(1, 2), torch.logsumexp(s, -1)
    empty = ~allowed.any(-1, keepdim=True)
    s = torch.where(empty, 0.0, s.masked_fill(~allowed, float("-inf")))
    lse = torch.logsumexp(s, -1, keepdim=True)
    p = torch.where(allowed, torch.exp(s - lse), 0.0).to(vh.dtype)
    lse = torch.where(empty, float("-inf"), lse).squeeze(-1)
    return (p @ vh).transpose(1, 2), lse


def _rotate(x, geometry):
    """``x`` rotated by Geo-RoPE (``geometry``: rays, pose, ray_freqs, pose_freqs, V,
    interleaved), or as given without geometry."""
    if geometry is None:
        return x
    rays, pose, ray_freqs, pose_freqs, V, interleaved = geometry
    return reference.geo_rope(x, rays, pose, ray_freqs, pose_freqs, num_views=V,
                              interleaved=interleaved)


def _autograd(q, k, v, dout, dlse, scale, upcast: bool, geometry=None, allowed=None):
    """``((dq, dk, dv), out, lse)`` by autograd through Geo-RoPE of q and k (with
    ``geometry``; in float64 when ``upcast``) and ``_attention``."""
    leaves = [x.detach().clone().requires_grad_() for x in (q, k, v)]
    q_in, k_in = (_rotate(x.to(F64) if upcast else x, geometry) for x in leaves[:2])
    out, lse = _attention(q_in, k_in, leaves[2], scale, upcast, allowed)
    outputs, grads = [out], [dout.to(out.dtype)]
    if dlse is not None:
        outputs.append(lse)
        grads.append(dlse.to(lse.dtype))
    return torch.autograd.grad(outputs, leaves, grads), out.detach(), lse.detach()


def _check(q, k, v, dout, dlse=None, scale=None, kernel="ws", out=None, geometry=None,
           groups=None, **tiles):
    """The kernel's gradients against float64 under the flash-attn rule; ``out`` (a tensor to
    write the forward's out into, any layout) default contiguous; with ``geometry`` the kernel
    reads q and k rotated in float64 and rounded, as a forward saves them. Under a group mask
    the gradients of queries with no allowed key and of keys no query may attend are exactly
    0. Returns the gradients."""
    scale = q.shape[-1] ** -0.5 if scale is None else scale
    allowed = _allowed(groups, q.shape[1])
    ref, ref_out, ref_lse = _autograd(q, k, v, dout, dlse, scale, True, geometry, allowed)
    base, _, _ = _autograd(q, k, v, dout, dlse, scale, False, geometry, allowed)
    out = torch.empty_like(q) if out is None else out
    out.copy_(ref_out)
    q_in, k_in = (q, k) if geometry is None else (
        _rotate(x.to(F64), geometry).to(q.dtype) for x in (q, k))
    poison_allocator(q.device)
    grads = _backward(dout, q_in, k_in, v, out, ref_lse.float().contiguous(), scale, dlse, kernel,
                      geometry, groups, **tiles)
    for name, grad, r, b, like in zip(("dq", "dk", "dv"), grads, ref, base, (q, k, v)):
        assert grad.shape == like.shape and grad.dtype == q.dtype and grad.is_contiguous(), name
        assert_flash_close(name, grad, r, b, factor=3.0, atol=1e-3)
    if allowed is not None:
        no_key = ~allowed[:, 0].any(-1)      # (B or 1, S) queries
        no_query = ~allowed[:, 0].any(-2)    # (B or 1, S) keys
        dq, dk, dv = grads
        assert bool((dq * no_key[..., None, None] == 0).all()), "dq of queries with no key"
        for name, grad in (("dk", dk), ("dv", dv)):
            assert bool((grad * no_query[..., None, None] == 0).all()), f"{name} of unseen keys"
    return grads


def _tokens(B, S, H, D, dtype, n=4):
    return [torch.randn(B, S, H, D, device="cuda", dtype=dtype) for _ in range(n)]


# (B, S, H, D, dtype): tails of every kind (S below, at and past one block; partial Q tiles).
SHAPES = {
    "S113-D64-bf16": (2, 113, 3, 64, torch.bfloat16),
    "S113-D128-fp16": (1, 113, 2, 128, torch.float16),
    "S128-D128-bf16": (1, 128, 2, 128, torch.bfloat16),
    "S128-D64-fp16": (2, 128, 1, 64, torch.float16),
    "S1000-D128-bf16": (2, 1000, 1, 128, torch.bfloat16),
    "S1000-D64-fp16": (1, 1000, 2, 64, torch.float16),
    "S3600-D128-bf16": (1, 3600, 2, 128, torch.bfloat16),
    "S3600-D64-fp16": (1, 3600, 3, 64, torch.float16),
    "S1-D128-bf16": (2, 1, 2, 128, torch.bfloat16),
    "S257-D64-bf16": (1, 257, 2, 64, torch.bfloat16),
}


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("with_dlse", [False, True], ids=["no-dlse", "dlse"])
@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("shape", list(SHAPES), ids=list(SHAPES))
def test_gluon_backward_parity(shape, kernel, with_dlse):
    B, S, H, D, dtype = SHAPES[shape]
    q, k, v, dout = _tokens(B, S, H, D, dtype)
    dlse = torch.randn(B, H, S, device="cuda") if with_dlse else None
    _check(q, k, v, dout, dlse, kernel=kernel)


# (B, S, H, D, dtype, V, interleaved): odd S and partial tiles, 1 to 5 views, both layouts.
ROPE_SHAPES = {
    "S113-D64-bf16-V1-interleaved": (2, 113, 2, 64, torch.bfloat16, 1, True),
    "S333-D128-fp16-V3-rotate-half": (1, 333, 2, 128, torch.float16, 3, False),
    "S1000-D128-bf16-V5-interleaved": (1, 1000, 2, 128, torch.bfloat16, 5, True),
    "S3600-D128-bf16-V3-interleaved": (1, 3600, 2, 128, torch.bfloat16, 3, True),
    "S3072-D64-bf16-V3-rotate-half": (1, 3072, 2, 64, torch.bfloat16, 3, False),
}


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("shape", list(ROPE_SHAPES), ids=list(ROPE_SHAPES))
def test_gluon_backward_geo_rope_parity(shape, kernel):
    """The epilogues turn dq and dk back by Geo-RoPE: the gradients with respect to the
    unrotated q and k (and dv) match autograd through the rotation, with an lse gradient."""
    B, S, H, D, dtype, V, interleaved = ROPE_SHAPES[shape]
    q, k, v, dout = _tokens(B, S, H, D, dtype)
    geometry = (*random_geometry(B, S, V, D, device="cuda"), V, interleaved)
    _check(q, k, v, dout, torch.randn(B, H, S, device="cuda"), kernel=kernel, geometry=geometry)


@pytest.mark.gpu
@hopper_only
def test_gluon_backward_geo_rope_matches_the_rotation_pass():
    """Rotating in the epilogues gives what the plain backward followed by the Geo-RoPE
    kernel's inverse rotation gives, to the 16-bit rounding the pass adds (it rounds dq and dk
    before rotating them, the epilogues after)."""
    from paiworld.kernels.geo_rope.launch import geo_rope_forward

    B, S, H, D, V = 2, 600, 2, 128, 3
    q, k, v, dout = _tokens(B, S, H, D, torch.bfloat16)
    geometry = (*random_geometry(B, S, V, D, device="cuda"), V, True)
    out, lse = _attention(q, k, v, D ** -0.5, upcast=True)
    out, lse = out.to(q.dtype).contiguous(), lse.float().contiguous()
    fused = _backward(dout, q, k, v, out, lse, D ** -0.5, geometry=geometry)
    dq, dk, dv = _backward(dout, q, k, v, out, lse, D ** -0.5)
    dq, dk = geo_rope_forward(dq, dk, *geometry, True)
    for name, a, b in zip(("dq", "dk", "dv"), fused, (dq, dk, dv)):
        tol = 2 ** -7 * b.float().abs().max().item()
        assert (a.float() - b.float()).abs().max().item() <= tol, name


# Other tiles: ring depths 1 and 3 (slot reuse and barrier phases wrapping many times; 3 with
# the dQ kernel: the split reduction's buffers leave no room for them at D 128), narrower
# steps (more blocks per loop).
DQ_KERNEL = dict(dq_reduce=False, dq_split=False)
VARIANTS = {
    "stages1": dict(dkdv_stages=1, dq_stages=1),
    "stages3": dict(dkdv_stages=3, dq_stages=3, **DQ_KERNEL),
    "narrow": dict(dkdv_block_m=32, dq_block_n=64, **DQ_KERNEL),
}


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("D", [64, 128])
def test_gluon_backward_tile_variants(D, kernel, variant):
    q, k, v, dout = _tokens(1, 1000, 2, D, torch.bfloat16)
    _check(q, k, v, dout, torch.randn(1, 2, 1000, device="cuda"), kernel=kernel,
           **VARIANTS[variant])


# The single partition at 64 resident rows per program (4 warps: two programs fit a
# multiprocessor), ring depths 1 and 2, plain and with Geo-RoPE, odd S.
SMALL_PROGRAMS = {"S113-D64-1slot": (113, 64, 1, False), "S333-D128-2slots": (333, 128, 2, False),
                  "S999-D128-1slot-rope": (999, 128, 1, True),
                  "S600-D64-2slots-rope": (600, 64, 2, True)}


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("case", list(SMALL_PROGRAMS), ids=list(SMALL_PROGRAMS))
def test_gluon_backward_64_row_programs(case):
    S, D, stages, rope = SMALL_PROGRAMS[case]
    q, k, v, dout = _tokens(2, S, 2, D, torch.bfloat16)
    geometry = (*random_geometry(2, S, 3, D, device="cuda"), 3, False) if rope else None
    _check(q, k, v, dout, torch.randn(2, 2, S, device="cuda"), kernel="pipelined",
           geometry=geometry, dkdv_block_n=64, dq_block_m=64, dkdv_stages=stages,
           dq_stages=stages)


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("D", [64, 128])
def test_gluon_backward_strided_inputs(D, kernel):
    """q, k, v as slices of a packed (B, S, 3, H, D) qkv; dout and out as (B, H, S, D)
    transposes."""
    B, S, H = 2, 300, 3
    qkv = torch.randn(B, S, 3, H, D, device="cuda", dtype=torch.bfloat16)
    q, k, v = qkv.unbind(2)
    assert not q.is_contiguous()
    dout = torch.randn(B, H, S, D, device="cuda", dtype=torch.bfloat16).transpose(1, 2)
    out = torch.empty(B, H, S, D, device="cuda", dtype=torch.bfloat16).transpose(1, 2)
    _check(q, k, v, dout, kernel=kernel, out=out, scale=0.3)


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("kernel", KERNELS)
def test_gluon_backward_poisoned_outputs_are_all_written(kernel):
    """dq, dk, dv come from torch.empty on NaN-poisoned memory: every element, the rows of the
    last (partial) tiles included, is written and finite; two runs agree bit for bit (dq too
    where the dK/dV kernel does not sum it by TMA reduction, whose order of adds is not
    fixed)."""
    for B, S, H, D in ((3, 77, 2, 128), (2, 200, 3, 64), (1, 129, 1, 128)):
        q, k, v, dout = _tokens(B, S, H, D, torch.bfloat16)
        out, lse = _attention(q, k, v, D ** -0.5, upcast=True)
        out, lse = out.to(q.dtype).contiguous(), lse.float().contiguous()
        poison_allocator("cuda")
        first = _backward(dout, q, k, v, out, lse, D ** -0.5, kernel=kernel)
        for name, grad in zip(("dq", "dk", "dv"), first):
            assert bool(torch.isfinite(grad).all()), f"B{B} S{S}: {name} not all written"
        poison_allocator("cuda")
        again = _backward(dout, q, k, v, out, lse, D ** -0.5, kernel=kernel)
        reduces = gluon_backward_tiles(D, q.dtype, S, kernel).dq_reduce
        for name, a, b in list(zip(("dq", "dk", "dv"), first, again))[reduces:]:
            assert torch.equal(a, b), f"B{B} S{S}: {name} not deterministic"


# (shape, dK/dV slots, split): every shape in chunks and split with 2 and 3 slots, but the
# split at D 128 with 3 (its dS^T buffers and the ring would pass 227 KiB)
REDUCE_CASES = {f"{name}-stages{stages}-{'split' if split else 'chunks'}": (name, stages, split)
                for name, shape in SHAPES.items() for stages in (2, 3) for split in (False, True)
                if not (split and stages == 3 and shape[3] == 128)}


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("case", list(REDUCE_CASES))
def test_gluon_backward_dq_reduce_parity(case):
    """dQ summed over the key blocks by the dK/dV kernel's TMA reductions into float32 (no dQ
    kernel), in column chunks (one per step at D 64, two at D 128) or split between the parts,
    with an lse gradient, at every shape; dq starts from NaN-poisoned memory."""
    shape, stages, split = REDUCE_CASES[case]
    B, S, H, D, dtype = SHAPES[shape]
    q, k, v, dout = _tokens(B, S, H, D, dtype)
    _check(q, k, v, dout, torch.randn(B, H, S, device="cuda"), dq_reduce=True,
           dkdv_stages=stages, dq_split=split)


# The dQ reduction's tiles leave room for Geo-RoPE's angles at D 64 only (at D 128 its dS^T
# tile and dQ boxes beside K, V and the ring take the angles' 64 KiB).
REDUCE_ROPE_SHAPES = {name: shape for name, shape in ROPE_SHAPES.items() if shape[3] == 64}


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("dk_epilogue", [True, False], ids=["dk-epilogue", "dk-pass"])
@pytest.mark.parametrize("split", [False, True], ids=["chunks", "split"])
@pytest.mark.parametrize("shape", list(REDUCE_ROPE_SHAPES), ids=list(REDUCE_ROPE_SHAPES))
def test_gluon_backward_dq_reduce_geo_rope_parity(shape, split, dk_epilogue):
    """The dQ reduction with Geo-RoPE: dk turned back in the epilogue (or, without
    ``dk_epilogue``, by a Geo-RoPE pass after the kernel), the float32 dQ sum by the Geo-RoPE
    kernel as it is cast; the gradients of the unrotated q and k match."""
    B, S, H, D, dtype, V, interleaved = ROPE_SHAPES[shape]
    q, k, v, dout = _tokens(B, S, H, D, dtype)
    geometry = (*random_geometry(B, S, V, D, device="cuda"), V, interleaved)
    _check(q, k, v, dout, torch.randn(B, H, S, device="cuda"), geometry=geometry,
           dq_reduce=True, dq_split=split, dk_epilogue=dk_epilogue)


@pytest.mark.gpu
@hopper_only
def test_gluon_backward_dq_reduce_yields_to_deterministic_mode():
    """Under ``torch.use_deterministic_algorithms`` the dQ reduction's tiles run the dQ
    kernel: the gradients equal the dQ kernel's tiles' bit for bit, run after run."""
    B, S, H, D = 2, 700, 2, 64
    q, k, v, dout = _tokens(B, S, H, D, torch.bfloat16)
    out, lse = _attention(q, k, v, D ** -0.5, upcast=True)
    out, lse = out.to(q.dtype).contiguous(), lse.float().contiguous()
    want = _backward(dout, q, k, v, out, lse, D ** -0.5, **DQ_KERNEL)
    with deterministic_algorithms(True):
        runs = [_backward(dout, q, k, v, out, lse, D ** -0.5, dq_reduce=True) for _ in range(2)]
    for got in runs:
        for name, a, b in zip(("dq", "dk", "dv"), got, want):
            assert torch.equal(a, b), f"{name} differs from the dQ kernel's under determinism"
    fast = _backward(dout, q, k, v, out, lse, D ** -0.5, dq_reduce=True)
    tol = 2 ** -6 * want[0].float().abs().max().item()
    assert (fast[0].float() - want[0].float()).abs().max().item() <= tol, "reduced dq"


def test_gluon_backward_dq_reduce_tiles_are_checked():
    """The dQ reduction split between the parts is the warp-specialised default for calls whose
    dQ may be summed (2 dK/dV slots), the dQ kernel the default for the others (3 slots at D
    128); the reduction's shared memory is counted: one dS^T tile (16-bit) and a float32 dQ box
    of 64 columns per part in column chunks, three buffers of both parts' tiles and a box of
    half of D per part split; its dQ product needs steps of a multiple of 64 queries (the
    wgmma's M) and the ws kernel."""
    for D in (64, 128):
        split = gluon_backward_tiles(D, torch.bfloat16, 3600)
        assert split.dq_reduce and split.dq_split and split.dkdv_stages == 2, split
        kernel = gluon_backward_tiles(D, torch.bfloat16, 3600, reducible=False)
        assert not kernel.dq_reduce and kernel.dkdv_stages == (3 if D == 128 else 2), kernel
        assert not gluon_backward_tiles(D, torch.bfloat16, 3600, "pipelined").dq_reduce
        base = dataclasses.replace(split, dq_reduce=False, dq_split=False)
        chunks = dataclasses.replace(split, dq_split=False)
        chunks.check(D, 2)
        extra = chunks.dkdv_smem_bytes(D, 2) - base.dkdv_smem_bytes(D, 2)
        assert extra == 64 * 128 * 2 + 2 * 64 * 64 * 4, (D, extra)
        extra = split.dkdv_smem_bytes(D, 2) - base.dkdv_smem_bytes(D, 2)
        assert extra == 3 * 64 * 128 * 2 + 2 * 64 * (D // 2) * 4, (D, extra)
        if D == 128:  # the split's buffers fit beside 2 slots, not 3
            with pytest.raises(AssertionError):
                dataclasses.replace(split, dkdv_stages=3).check(D, 2)
    reduce = gluon_backward_tiles(64, torch.bfloat16, 3600)
    for tiles in (dataclasses.replace(gluon_backward_tiles(64, torch.bfloat16, 3600,
                                                           "pipelined"), dq_reduce=True),
                  dataclasses.replace(reduce, dkdv_block_m=32),
                  dataclasses.replace(reduce, dq_reduce=False)):
        with pytest.raises(AssertionError):
            tiles.check(64, 2)


def test_gluon_backward_tiles_count_the_angles():
    """With Geo-RoPE each kernel also holds its resident rows' float32 cosines and sines (D / 2
    each per row) in shared memory, copied in four boxes per part (cos and sin of each half's
    D / 4 pairs): the dQ kernel's tiles hold them in both modes at D 64 and 128, the dK/dV
    kernel's too but with the split dQ reduction at D 128, where a Geo-RoPE pass turns dk back
    instead (``dkdv_holds_angles``)."""
    for D in (64, 128):
        for kernel, reducible in (("ws", True), ("ws", False), ("pipelined", True)):
            tiles = gluon_backward_tiles(D, torch.bfloat16, 3600, kernel, reducible)
            tiles.check(D, 2, rope=True)
            extra = tiles.dkdv_smem_bytes(D, 2, True) - tiles.dkdv_smem_bytes(D, 2)
            assert extra == tiles.dkdv_block_n * D * 4, (D, kernel, extra)
            extra = tiles.dq_smem_bytes(D, 2, True) - tiles.dq_smem_bytes(D, 2)
            assert extra == tiles.dq_block_m * D * 4, (D, kernel, extra)
            holds = tiles.dkdv_holds_angles(D, 2)
            assert holds == (D == 64 or not tiles.dq_reduce), (D, kernel, reducible)
            assert holds == (tiles.dkdv_smem_bytes(D, 2, True) <= 227 * 1024), (D, kernel)
            passing = dataclasses.replace(tiles, dk_epilogue=False)
            assert not passing.dkdv_holds_angles(D, 2), (D, kernel, reducible)
            passing.check(D, 2, rope=True)
    for D in (64, 128):  # the four boxes a part copies: what the tiles count per row
        tiles = gluon_backward_tiles(D, torch.bfloat16, 3600)
        rows = tiles.dkdv_block_n // tiles.parts
        tables = tuple(torch.zeros(2, 113, D // 2) for _ in range(2))
        for desc in table_descriptors(tables, rows):
            assert desc.shape == [2, 113, 1, D // 2], (D, desc.shape)
            assert desc.strides == [113 * D // 2, D // 2, D // 2, 1], (D, desc.strides)
            assert desc.block_shape == [1, rows, 1, D // 4], (D, desc.block_shape)
            # a box row is one swizzle span: conflict-free loads in the accumulator layout
            assert desc.layout.swizzle_byte_width == D, (D, desc.layout)
        assert 4 * tiles.parts * rows * (D // 4) * 4 == tiles.dkdv_block_n * D * 4
    assert table_descriptors(None, 64) == (None, None)


# (B, S, H, H_kv, D, dtype): GQA ratios 2 and 8, odd S (partial tiles).
GQA_SHAPES = {
    "S333-H4/2-D64-bf16": (2, 333, 4, 2, 64, torch.bfloat16),
    "S333-H8/1-D128-fp16": (1, 333, 8, 1, 128, torch.float16),
    "S1001-H16/2-D128-bf16": (1, 1001, 16, 2, 128, torch.bfloat16),
    "S1001-H2/1-D64-fp16": (1, 1001, 2, 1, 64, torch.float16),
}


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("shape", list(GQA_SHAPES), ids=list(GQA_SHAPES))
def test_gluon_backward_gqa_parity(shape, kernel):
    """k, v with H_kv heads: dk, dv ``(B, S, H_kv, D)`` summed over each kv head's query
    heads, with an lse gradient."""
    B, S, H, H_kv, D, dtype = GQA_SHAPES[shape]
    q, dout = _tokens(B, S, H, D, dtype, 2)
    k, v = _tokens(B, S, H_kv, D, dtype, 2)
    _check(q, k, v, dout, torch.randn(B, H, S, device="cuda"), kernel=kernel)


def _table(kind: str, B: int, G: int, seed: int = 0):
    """An int8 ``(B, G, G)`` group table: "random" (half allowed, some rows and columns
    empty), "empty" (nothing allowed), "causal" (lower triangle), "full" (all allowed)."""
    gen = torch.Generator().manual_seed(seed)
    if kind == "random":
        table = torch.rand(B, G, G, generator=gen) < 0.5
        table[:, torch.randperm(G, generator=gen)[: max(1, G // 4)]] = False
        table[:, :, torch.randperm(G, generator=gen)[: max(1, G // 4)]] = False
    elif kind == "empty":
        table = torch.zeros(B, G, G, dtype=torch.bool)
    elif kind == "causal":
        table = torch.ones(G, G, dtype=torch.bool).tril().expand(B, G, G)
    else:
        table = torch.ones(B, G, G, dtype=torch.bool)
    return table.to(torch.int8).contiguous().cuda()


# (B, S, H, H_kv, D, group size, table kind, shared table): group sizes below, at and past the
# tiles (not multiples of them), one group, causal groups, nothing allowed, GQA.
MASKS = {
    "S700-g100-random": (2, 700, 2, 2, 128, 100, "random", False),
    "S900-g300-random-shared": (2, 900, 2, 2, 64, 300, "random", True),
    "S3600-g1200-random": (1, 3600, 2, 2, 128, 1200, "random", False),
    "S3600-g1200-causal-D64": (1, 3600, 2, 2, 64, 1200, "causal", True),
    "S600-g30-random": (1, 600, 2, 2, 128, 30, "random", False),
    "S333-g333-single": (2, 333, 2, 2, 64, 333, "full", False),
    "S700-g100-empty": (1, 700, 2, 2, 128, 100, "empty", True),
    "S700-g100-random-H8/2": (1, 700, 8, 2, 128, 100, "random", False),
    "S900-g300-causal-H4/1-D64": (2, 900, 4, 1, 64, 300, "causal", False),
}


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("case", list(MASKS), ids=list(MASKS))
def test_gluon_backward_group_mask_parity(case, kernel):
    """Under a group mask (lse -inf for queries with no allowed key, as the forward gives it):
    parity with an lse gradient, exact zeros where nothing is allowed (``_check``)."""
    _check_mask_case(case, kernel)


def _check_mask_case(case, kernel, **tiles):
    """``_check`` of the ``MASKS`` case with an lse gradient, tiles replaced by ``tiles``."""
    B, S, H, H_kv, D, group_size, kind, shared = MASKS[case]
    q, dout = _tokens(B, S, H, D, torch.bfloat16, 2)
    k, v = _tokens(B, S, H_kv, D, torch.bfloat16, 2)
    groups = (_table(kind, 1 if shared else B, S // group_size), group_size)
    _check(q, k, v, dout, torch.randn(B, H, S, device="cuda"), kernel=kernel, groups=groups,
           **tiles)


# The masked dK/dV kernel at D 128 with 32 queries per step (the alternative the masks tune
# tool times against the default 64, which spills a few scalars of the walk's loop state).
@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("case", [c for c, m in MASKS.items() if m[4] == 128])
def test_gluon_backward_group_mask_32_query_steps(case, kernel):
    _check_mask_case(case, kernel, dkdv_block_m=32)


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("kernel", KERNELS)
def test_gluon_backward_group_mask_gqa_geo_rope(kernel):
    """Group mask, GQA and Geo-RoPE together (fp16, rotate-half, 3 views)."""
    B, S, H, H_kv, D, V = 1, 900, 4, 2, 128, 3
    q, dout = _tokens(B, S, H, D, torch.float16, 2)
    k, v = _tokens(B, S, H_kv, D, torch.float16, 2)
    geometry = (*random_geometry(B, S, V, D, device="cuda"), V, False)
    groups = (_table("random", B, 9, seed=1), 100)
    _check(q, k, v, dout, torch.randn(B, H, S, device="cuda"), kernel=kernel, geometry=geometry,
           groups=groups)


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("kernel", KERNELS)
def test_gluon_backward_group_mask_poisoned_and_deterministic(kernel):
    """Masked and GQA launches write every element (NaN-poisoned outputs, programs with no
    block to visit included) and repeat bit for bit."""
    for B, S, H, H_kv, D, group_size in ((2, 300, 4, 2, 128, 100), (1, 1200, 2, 1, 64, 300)):
        q, dout = _tokens(B, S, H, D, torch.bfloat16, 2)
        k, v = _tokens(B, S, H_kv, D, torch.bfloat16, 2)
        groups = (_table("random", B, S // group_size, seed=2), group_size)
        out, lse = _attention(q, k, v, D ** -0.5, True, _allowed(groups, S))
        out, lse = out.to(q.dtype).contiguous(), lse.float().contiguous()
        runs = []
        for _ in range(2):
            poison_allocator("cuda")
            runs.append(_backward(dout, q, k, v, out, lse, D ** -0.5, kernel=kernel,
                                  groups=groups))
            for name, grad in zip(("dq", "dk", "dv"), runs[-1]):
                assert bool(torch.isfinite(grad).all()), f"B{B} S{S}: {name} not all written"
        assert all(torch.equal(a, b) for a, b in zip(*runs)), "not deterministic"


@pytest.mark.gpu
@hopper_only
def test_gluon_backward_after_gluon_forward():
    """Given the Gluon forward's out and lse, the gradients match the Triton backward's."""
    from paiworld.kernels.attention import launch
    from paiworld.kernels.attention_gluon.launch import gluon_attention_forward

    B, S, H, D = 1, 333, 2, 128
    q, k, v, dout = _tokens(B, S, H, D, torch.bfloat16)
    out, lse = gluon_attention_forward(q, k, v, D ** -0.5)
    mine = _backward(dout, q, k, v, out, lse, D ** -0.5)
    theirs = launch.attention_backward(dout, None, q, k, v, out, lse, None, None, None, None, 1,
                                       False, D ** -0.5)
    for name, a, b in zip(("dq", "dk", "dv"), mine, theirs):
        assert torch.allclose(a.float(), b.float(), atol=2e-2, rtol=2e-2), name


# Compiles every kernel of the backward with the stand-in driver of benchmarks.ptxas_report
# and prints one line per kernel: mode, head dim, S, Geo-RoPE (0, or 1 interleaved / 2
# rotate-half), query heads per kv head, group size (0: no mask), dtype, name, registers,
# spill bytes, shared memory bytes, and whether ptxas serialised or waited on wgmmas.
_COMPILE = """
import dataclasses, os, torch
import paiworld
from benchmarks.ptxas_report import compile_only, log_usage, ptxas_log, serialised_wgmma
from paiworld.kernels.attention_gluon.backward_launch import gluon_attention_backward
from paiworld.kernels.attention_gluon.backward_tiles import gluon_backward_tiles
bf16, fp16 = torch.bfloat16, torch.float16
cases = [(m, d, s, 0, 1, 0, bf16) for m in ("ws", "pipelined") for d in (64, 128)
         for s in ((113, 3600) if m == "ws" else (3600,))]
cases += [(m, d, 3600, r, 1, 0, bf16) for m in ("ws", "pipelined") for d in (64, 128)
          for r in (1, 2)]
# GQA 2 and 8; group masks (spans of 1 to 4 groups and a looped walk); with Geo-RoPE; fp16
cases += [(m, d, S, r, g, gs, dt) for m in ("ws", "pipelined") for d in (64, 128)
          for S, r, g, gs, dt in ((113, 0, 2, 0, bf16), (3600, 0, 8, 0, fp16),
                                  (3600, 0, 1, 30, bf16), (3600, 0, 1, 12, fp16),
                                  (3600, 0, 1, 1200, bf16), (3600, 0, 2, 100, fp16),
                                  (3600, 1, 8, 300, bf16), (3600, 2, 2, 0, bf16))]
# dQ summed by TMA reduction in the dK/dV kernel (no dQ kernel): split between the parts (the
# default) with Geo-RoPE too (at D 128 without the angles: a pass turns dk back), in column
# chunks with Geo-RoPE where its angles fit beside the reduction's tiles (D 64)
cases += [(m, d, s, r, 1, 0, dt) for m in ("ws-reduce", "ws-split") for d in (64, 128)
          for s, r, dt in ((113, 0, fp16), (3600, 0, bf16), (3600, 1, bf16), (3600, 2, bf16))
          if m == "ws-split" or d == 64 or r == 0]
# the single partition at 64 resident rows per program (a tile option), with Geo-RoPE too
cases += [("pipelined-64", d, 3600, r, 1, 0, bf16) for d in (64, 128) for r in (0, 1)]
# each mode's tiles: the policy's for its kernel, for calls whose dQ is summed or not, with
# fields replaced (plain modes: the dQ kernel)
MODES = {"ws": (False, {}), "pipelined": (False, {}), "ws-reduce": (True, dict(dq_split=False)),
         "ws-split": (True, {}), "pipelined-64": (False, dict(dkdv_block_n=64, dq_block_m=64))}
cases = cases[int(os.environ["COMPILE_SHARD"])::int(os.environ["COMPILE_SHARDS"])]
for kernel, D, S, rope, ratio, gs, dt in cases:
    q = torch.empty(1, S, 8, D, dtype=dt)
    k = torch.empty(1, S, 8 // ratio, D, dtype=dt)
    geometry = groups = None
    if rope:
        geometry = (torch.empty(1, S, 3), torch.empty(1, 3, 12),
                    *paiworld.geo_rope_frequencies(D), 3, rope == 1)
    if gs:
        groups = (torch.ones(1, S // gs, S // gs, dtype=torch.int8), gs)
    compiled = []
    with compile_only(compiled):
        reducible, fields = MODES[kernel]
        tiles = dataclasses.replace(
            gluon_backward_tiles(D, dt, S, kernel.split("-")[0], reducible), **fields)
        gluon_attention_backward(q, q, k, k, q, torch.empty(1, 8, S), D ** -0.5, tiles=tiles,
                                 geometry=geometry, groups=groups)
    for name, _, c in compiled:
        if not name.startswith("attention_bwd"):  # the Geo-RoPE table kernel
            continue
        log = ptxas_log(c.asm["ptx"])
        regs, spills = log_usage(log)
        serial = serialised_wgmma(log)
        print(f"{kernel} D{D} S{S} rope {int(rope)} kv_group {ratio} group {gs} {dt} {name} "
              f"regs {regs} spill {spills} smem {c.metadata.shared} serial {int(serial)}")
"""


# Spill bytes the compile test accepts. The masked dK/dV kernels at D 128 keep some of the
# walk's loop state (block-list position, counts) in local memory beside the 64-query S^T and
# dP^T tiles: read in the SASS of the causal-frames case, a few loads and stores per step
# around the barriers, outside the wgmma groups; 64 queries per step measured faster on sm_90
# than 32 without spills. Any other spill, or a larger one, fails.
_MASKED_DKDV_SPILL_BYTES = 256
# The dQ reduction's dK/dV kernel at D 128 (split between the parts, the default, or in
# chunks) keeps a few registers of loop state in local memory beside dK and dV (128 of its 240
# registers), the 64-column dQ accumulator and (split) the operands of the dK and dV products
# in flight beside it; the tune tool times it as it compiles.
_REDUCE_DKDV_SPILL_BYTES = 48


def _spill_allowance(line: str) -> int:
    kernel, D, *_, group, _, name = line.split(" regs ")[0].split()
    if D != "D128" or name != "attention_bwd_dkdv_kernel":
        return 0
    if kernel in ("ws-reduce", "ws-split"):
        return _REDUCE_DKDV_SPILL_BYTES
    return _MASKED_DKDV_SPILL_BYTES if group != "0" else 0


@pytest.mark.slow
def test_gluon_backward_kernels_compile_for_sm90(tmp_path):
    """Every backward kernel with its default tiles at D 64 and 128 (both modes, with and
    without Geo-RoPE, GQA, group masks; the dQ reduction, with Geo-RoPE too) compiles for
    sm_90 (the stand-in driver of ``benchmarks.ptxas_report``, Triton's ptxas; nothing runs;
    ``sm90_compile_lines``): no register spills (but ``_spill_allowance``), no serialised or
    waited-on wgmma, shared memory within a block's 227 KiB; the single partition at 64 rows
    per program (a tile option) small enough for two programs per multiprocessor."""
    # (ws: 2 head dims x 2 lengths, pipelined: 2 head dims, Geo-RoPE: 2 modes x 2 head dims x
    # 2 pair layouts, GQA / masks: 2 modes x 2 head dims x 8) x (stats, dK/dV, dQ), and the dQ
    # reduction (in chunks, split) at 2 head dims x 2 lengths and with Geo-RoPE x 2 pair
    # layouts (split: 2 head dims, chunks: D 64), x (stats, dK/dV), the single partition at 64
    # rows at 2 head dims x with and without Geo-RoPE x (stats, dK/dV, dQ)
    lines = sm90_compile_lines(_COMPILE, tmp_path, 46 * 3 + 14 * 2 + 4 * 3)
    names = {line.split()[10] for line in lines}
    assert names == {"attention_bwd_stats_kernel", "attention_bwd_dkdv_kernel",
                     "attention_bwd_dq_kernel"}, names
    for line in lines:
        fields = dict(re.findall(r"(rope|regs|spill|smem|serial) (\d+)", line))
        assert int(fields["spill"]) <= _spill_allowance(line), line
        assert int(fields["serial"]) == 0, line
        assert int(fields["smem"]) <= 227 * 1024, line
        if line.startswith("pipelined-64") and fields["rope"] == "0":
            # two programs per multiprocessor: 64 K registers, 228 KiB of shared memory
            assert int(fields["regs"]) <= 256 and 2 * int(fields["smem"]) <= 228 * 1024, line
