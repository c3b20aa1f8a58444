"""The Gluon attention forward (sm_90) against the float64 reference.

The ``gpu`` tests run the warp-specialised kernel of ``kernels/attention_gluon`` on a compute
capability 9.0 device (skipped elsewhere), on rotated q and k and with Geo-RoPE (k by the
Geo-RoPE kernel, q in the attention kernel): tolerance the flash-attn way, error against
float64 at most 2x the error of PyTorch computing the same attention (and rotation) in the
inputs' dtype, plus 1e-3; both kernels, a program per tile and persistent, where each
applies. The CPU tests compile every variant for sm_90 (Triton's bundled ptxas, nothing run)
and check registers and shared memory, and which kernel the tile policy takes.
"""
from __future__ import annotations

import dataclasses
import math
import re

import pytest
import torch

from paiworld import reference
from paiworld.reference.cross_view_attention import token_mask
from tests.utils import (assert_flash_close, hopper_only, poison_allocator, ptxas_report_run,
                         random_geometry, sm90_compile_lines)

F64 = torch.float64
# The forward's two kernels: a program per tile, or persistent (a program per multiprocessor).
KERNELS = {"grid": False, "persistent": True}


def _forward(q, k, v, scale, geometry=None, save_rotated=False, kernel="grid"):
    """The launcher with its default tiles, made persistent for ``kernel`` "persistent"."""
    from paiworld.kernels.attention_gluon.launch import gluon_attention_forward
    from paiworld.kernels.attention_gluon.tiles import gluon_attention_tiles

    tiles = dataclasses.replace(gluon_attention_tiles(q.shape[-1], q.dtype, q.shape[1]),
                                persistent=KERNELS[kernel])
    return gluon_attention_forward(q, k, v, scale, tiles, geometry, save_rotated)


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


def _rotated(q, k, geometry):
    """``(q_r, k_r)``: the reference Geo-RoPE in the tokens' dtype (float32 math, rounded)."""
    rays, pose, ray_freqs, pose_freqs, V, interleaved = geometry
    return reference.geo_rope_qk(q, k, rays, pose, ray_freqs, pose_freqs, num_views=V,
                                 interleaved=interleaved)


def _expected(q, k, v, scale, geometry):
    """``(float64 reference, PyTorch in q's dtype)``, each ``(out, lse)``."""
    if geometry is None:
        return _reference(q, k, v, scale), _same_dtype(q, k, v, scale)
    rays, pose, ray_freqs, pose_freqs, V, interleaved = geometry
    ref = reference.cross_view_attention(
        q.to(F64), k.to(F64), v.to(F64), num_views=V, rays=rays, pose=pose,
        ray_freqs=ray_freqs, pose_freqs=pose_freqs, interleaved=interleaved,
        softmax_scale=scale, return_lse=True)
    return ref, _same_dtype(*_rotated(q, k, geometry), v, scale)


def _check(q, k, v, scale=None, geometry=None, kernel="grid"):
    scale = q.shape[-1] ** -0.5 if scale is None else scale
    poison_allocator(q.device)
    out, lse = _forward(q, k, v, scale, geometry, kernel=kernel)
    B, S, H, D = q.shape
    assert out.shape == (B, S, H, D) and out.dtype == q.dtype and out.is_contiguous()
    assert lse.shape == (B, H, S) and lse.dtype == torch.float32 and lse.is_contiguous()
    (ref_out, ref_lse), (base_out, base_lse) = _expected(q, k, v, scale, geometry)
    assert_flash_close("out", out, ref_out, base_out, atol=1e-3)
    assert_flash_close("lse", lse, ref_lse, base_lse, atol=1e-3)


def _tokens(B, S, H, D, dtype):
    return [torch.randn(B, S, H, D, device="cuda", dtype=dtype) for _ in range(3)]


def _geometry(B, S, V, D, interleaved):
    """``(rays, pose, ray_freqs, pose_freqs, V, interleaved)``: random cameras, float32."""
    return (*random_geometry(B, S, V, D, device="cuda"), V, interleaved)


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
# (B, S, H, D, dtype, V) with Geo-RoPE: 1, 3 and 5 views, partial key blocks and Q tiles
# (a single one below 128 tokens; 3600 = 28 blocks of 128 + 16, and 18 Q tiles of 192 + 144).
ROPE_SHAPES = {
    "S113-V1-D64-bf16": (2, 113, 3, 64, torch.bfloat16, 1),
    "S111-V3-D128-fp16": (2, 111, 2, 128, torch.float16, 3),
    "S115-V5-D64-fp16": (1, 115, 2, 64, torch.float16, 5),
    "S3600-V3-D128-bf16": (1, 3600, 2, 128, torch.bfloat16, 3),
    "S3600-V5-D64-bf16": (1, 3600, 3, 64, torch.bfloat16, 5),
    "S3600-V1-D128-fp16": (1, 3600, 1, 128, torch.float16, 1),
}
LAYOUTS = {"interleaved": True, "rotate-half": False}


# (B, S, H, D, dtype): more tiles than an H100 or H200 has multiprocessors (132), so each
# persistent program walks several (up to 4 here), the last of a head partial in rows; S a
# multiple of the 3 views of the Geo-RoPE case.
MANY_TILE_SHAPES = {
    "B4-S2001-H8-D128-bf16": (4, 2001, 8, 128, torch.bfloat16),
    "B2-S3072-H16-D64-bf16": (2, 3072, 16, 64, torch.bfloat16),
    "B3-S1110-H16-D128-fp16": (3, 1110, 16, 128, torch.float16),
    "B2-S3600-H5-D64-fp16": (2, 3600, 5, 64, torch.float16),
}


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("kernel", list(KERNELS))
@pytest.mark.parametrize("shape", list(SHAPES), ids=list(SHAPES))
def test_gluon_parity(shape, kernel):
    _check(*_tokens(*SHAPES[shape]), kernel=kernel)


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("kernel", list(KERNELS))
@pytest.mark.parametrize("layout", list(LAYOUTS))
@pytest.mark.parametrize("shape", list(ROPE_SHAPES), ids=list(ROPE_SHAPES))
def test_gluon_geo_rope_parity(shape, layout, kernel):
    B, S, H, D, dtype, V = ROPE_SHAPES[shape]
    _check(*_tokens(B, S, H, D, dtype), geometry=_geometry(B, S, V, D, LAYOUTS[layout]),
           kernel=kernel)


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("rope", [False, True])
@pytest.mark.parametrize("shape", list(MANY_TILE_SHAPES), ids=list(MANY_TILE_SHAPES))
def test_gluon_persistent_walks_many_tiles(shape, rope):
    """Each persistent program takes several tiles in turn (its ring uses, ping-pong turns and
    Q buffers counting on across them): every tile's rows match the reference."""
    B, S, H, D, dtype = MANY_TILE_SHAPES[shape]
    geometry = _geometry(B, S, 3, D, True) if rope else None
    _check(*_tokens(B, S, H, D, dtype), geometry=geometry, kernel="persistent")


# (B, S, H, H_kv, D, dtype, V or None): GQA ratios 2 and 8, with and without Geo-RoPE.
GQA_SHAPES = {
    "S1000-H4-KV2-D128-bf16": (1, 1000, 4, 2, 128, torch.bfloat16, None),
    "S113-H8-KV1-D64-fp16": (2, 113, 8, 1, 64, torch.float16, None),
    "S3600-H4-KV2-V3-D128-bf16-rope": (1, 3600, 4, 2, 128, torch.bfloat16, 3),
    "S333-H8-KV1-V3-D64-bf16-rope": (1, 333, 8, 1, 64, torch.bfloat16, 3),
}


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("kernel", list(KERNELS))
@pytest.mark.parametrize("shape", list(GQA_SHAPES), ids=list(GQA_SHAPES))
def test_gluon_gqa_parity(shape, kernel):
    """k and v with fewer heads: query head h reads kv head h // (H / H_kv), as expanding k
    and v to H heads would give."""
    B, S, H, H_kv, D, dtype, V = GQA_SHAPES[shape]
    q = torch.randn(B, S, H, D, device="cuda", dtype=dtype)
    k, v = (torch.randn(B, S, H_kv, D, device="cuda", dtype=dtype) for _ in range(2))
    geometry = None if V is None else _geometry(B, S, V, D, True)
    scale = D ** -0.5
    poison_allocator("cuda")
    out, lse = _forward(q, k, v, scale, geometry, kernel=kernel)
    k_all, v_all = (x.repeat_interleave(H // H_kv, dim=2) for x in (k, v))
    (ref_out, ref_lse), (base_out, base_lse) = _expected(q, k_all, v_all, scale, geometry)
    assert_flash_close("out", out, ref_out, base_out, atol=1e-3)
    assert_flash_close("lse", lse, ref_lse, base_lse, atol=1e-3)


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("layout", list(LAYOUTS))
@pytest.mark.parametrize("D", [64, 128])
def test_gluon_geo_rope_saves_rotated(D, layout):
    """Strided q, k, v (slices of a packed qkv) and strided geometry; the rotated q and k
    returned are the reference Geo-RoPE's (every row of the last, partial Q tile written), and
    attention of the saved q_rot, k_rot without geometry gives the same bits."""
    B, S, H, V = 2, 300, 3, 3
    q, k, v = torch.randn(B, S, 3, H, D, device="cuda", dtype=torch.bfloat16).unbind(2)
    rays, pose, ray_freqs, pose_freqs = random_geometry(B, S, V, D, device="cuda")
    rays = torch.cat([rays, rays[..., :1]], -1)[..., :3]
    pose = pose.transpose(1, 2).contiguous().transpose(1, 2)
    ray_freqs = ray_freqs.repeat_interleave(2)[::2]
    geometry = (rays, pose, ray_freqs, pose_freqs, V, LAYOUTS[layout])
    assert not (q.is_contiguous() or rays.is_contiguous() or pose.is_contiguous())
    _check(q, k, v, geometry=geometry)
    poison_allocator("cuda")
    out, lse, q_rot, k_rot = _forward(q, k, v, D ** -0.5, geometry, save_rotated=True)
    assert q_rot.shape == k_rot.shape == q.shape and q_rot.is_contiguous()
    assert bool(torch.isfinite(q_rot).all()), "q_rot not all written"
    ref = reference.geo_rope_qk(q.to(F64), k.to(F64), *geometry[:4], num_views=V,
                                interleaved=LAYOUTS[layout])
    for name, mine, exact, base in zip(("q_rot", "k_rot"), (q_rot, k_rot), ref,
                                       _rotated(q, k, geometry)):
        assert_flash_close(name, mine, exact, base, atol=1e-3)
    plain_out, plain_lse = _forward(q_rot, k_rot, v, D ** -0.5)
    assert torch.equal(out, plain_out) and torch.equal(lse, plain_lse)


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("kernel", list(KERNELS))
@pytest.mark.parametrize("D", [64, 128])
def test_gluon_strided_inputs(D, kernel):
    """q, k, v as slices of a packed (B, S, 3, H, D) qkv, and as (B, H, S, D) transposes."""
    B, S, H = 2, 300, 3
    qkv = torch.randn(B, S, 3, H, D, device="cuda", dtype=torch.bfloat16)
    q, k, v = qkv.unbind(2)
    assert not q.is_contiguous()
    _check(q, k, v, kernel=kernel)
    q, k, v = (torch.randn(B, H, S, D, device="cuda", dtype=torch.float16).transpose(1, 2)
               for _ in range(3))
    _check(q, k, v, scale=0.3, kernel=kernel)


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("kernel", list(KERNELS))
@pytest.mark.parametrize("rope", [False, True])
def test_gluon_poisoned_outputs_are_all_written(rope, kernel):
    """Outputs come from torch.empty on NaN-poisoned memory: every element, the rows of the
    last (partial) Q tile included, is written and finite (persistent: with more tiles than
    programs too)."""
    for B, S, H, D in ((3, 77, 2, 128), (2, 200, 3, 64), (1, 129, 1, 128), (7, 1000, 11, 128)):
        q, k, v = _tokens(B, S, H, D, torch.bfloat16)
        geometry = _geometry(B, S, 1, D, True) if rope else None
        poison_allocator("cuda")
        out, lse = _forward(q, k, v, D ** -0.5, geometry, kernel=kernel)
        assert bool(torch.isfinite(out).all()), f"B{B} S{S}: out not all written"
        assert bool(torch.isfinite(lse).all()), f"B{B} S{S}: lse not all written"


def _assert_nan_pattern(out, lse, ref_out, ref_lse) -> None:
    """The reference has NaN, and out and lse are NaN exactly where it has."""
    assert bool(ref_out.isnan().any())
    assert torch.equal(out.isnan(), ref_out.isnan()), (
        f"out: {int(out.isnan().sum())} NaN vs the reference's {int(ref_out.isnan().sum())}")
    assert torch.equal(lse.isnan(), ref_lse.isnan()), (
        f"lse: {int(lse.isnan().sum())} NaN vs the reference's {int(ref_lse.isnan().sum())}")


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("kernel", list(KERNELS))
@pytest.mark.parametrize("where", ["q", "k", "v"])
def test_gluon_nan_in_nan_out(where, kernel):
    """A NaN in q poisons its query's row (out and lse), in k its head's every row, in v one
    channel of its head: the same pattern as the float64 reference, the rest finite."""
    B, S, H, D = 2, 150, 2, 64
    tensors = dict(zip("qkv", _tokens(B, S, H, D, torch.bfloat16)))
    tensors[where][1, 5, 1, 3] = float("nan")
    out, lse = _forward(tensors["q"], tensors["k"], tensors["v"], D ** -0.5, kernel=kernel)
    ref_out, ref_lse = _reference(tensors["q"], tensors["k"], tensors["v"], D ** -0.5)
    _assert_nan_pattern(out, lse, ref_out, ref_lse)


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("rope", [False, True])
def test_gluon_lse_feeds_the_triton_backward(rope):
    """The Triton backward, given the Gluon forward's out and lse (and with Geo-RoPE its saved
    rotated q and k), gives the gradients it gives from its own forward's."""
    from paiworld.kernels.attention import launch

    B, S, H, D, V = 1, 333, 2, 128, 3
    q, k, v = _tokens(B, S, H, D, torch.bfloat16)
    dout = torch.randn_like(q)
    geo = (None,) * 4
    if rope:
        geometry = _geometry(B, S, V, D, False)
        geo = geometry[:4]
        out, lse, q_rot, k_rot = _forward(q, k, v, D ** -0.5, geometry, save_rotated=True)
    else:
        out, lse = _forward(q, k, v, D ** -0.5)
        q_rot, k_rot = q, k
    mine = launch.attention_backward(dout, None, q_rot, k_rot, v, out, lse, *geo, V, False,
                                     D ** -0.5)
    ref_out, ref_lse, ref_q, ref_k = launch.attention_forward(q, k, v, *geo, V, False,
                                                              D ** -0.5, rope)
    if not rope:
        ref_q, ref_k = q, k
    theirs = launch.attention_backward(dout, None, ref_q, ref_k, v, ref_out, ref_lse, *geo, V,
                                       False, D ** -0.5)
    for name, a, b in zip(("dq", "dk", "dv"), mine, theirs):
        assert torch.allclose(a.float(), b.float(), atol=2e-2, rtol=2e-2), name


@pytest.mark.slow
def test_gluon_kernel_compiles_for_sm90():
    """The kernels with the default tiles at D 64 and 128, plain and with Geo-RoPE of Q (both
    pair layouts, and storing the rotated q), and the persistent one plain and with Geo-RoPE,
    compile for sm_90 (the stand-in driver of ``benchmarks.ptxas_report``, Triton's ptxas;
    nothing runs): no register spills, shared memory within a block's 227 KiB, no serialised
    wgmma, and without Geo-RoPE no byte permute in the SASS (the softmax's P packed straight
    into the registers of the P V operand). A subprocess without the interpreter, which would
    otherwise take over the jit functions Gluon borrows from Triton."""
    from benchmarks import ptxas_report

    run, lines = ptxas_report_run("attention_gluon", "--head-dims", "64", "128")
    assert run.returncode == 0 and len(lines) == 2 * len(ptxas_report.GLUON_VARIANTS), (
        run.stdout + run.stderr[-4000:])
    with_rope = sum(bool(rope) for _, rope, _, _ in ptxas_report.GLUON_VARIANTS)
    assert sum("rope" in line for line in lines) == 2 * with_rope, lines
    for line in lines:
        spill = re.search(r"spill\s+(\d+) B", line)
        smem = re.search(r"smem\s+([\d.]+) KiB", line)
        assert spill and int(spill.group(1)) == 0, line
        assert smem and float(smem.group(1)) <= 227, line
        assert re.search(r"serial 0", line), line
        permutes = re.search(r"prmt (\d+)", line)
        assert permutes and ("rope" in line or int(permutes.group(1)) == 0), line


@pytest.mark.parametrize("D, S, group_size, stores_q_rot, persistent", [
    (128, 3600, None, False, True), (128, 129, None, False, True),
    (128, 128, None, False, False), (128, 3600, 1200, False, False),
    (128, 3600, None, True, False), (64, 3600, None, False, False)],
    ids=["D128-full", "D128-two-blocks", "D128-one-block", "D128-masked", "D128-q_rot",
         "D64-full"])
def test_gluon_tiles_choose_the_persistent_kernel(D, S, group_size, stores_q_rot, persistent):
    """The forward's tile policy takes the persistent kernel at D 128 for full attention
    without a stored rotated q, unless the ring has a single slot; its tiles fit sm_90's
    shared memory either way."""
    from paiworld.kernels.attention_gluon.tiles import SMEM, gluon_attention_tiles

    tiles = gluon_attention_tiles(D, torch.bfloat16, S, group_size, stores_q_rot)
    assert tiles.persistent == persistent, tiles
    assert tiles.smem_bytes(D, 2) <= SMEM, tiles


# Group masks: ``groups = (table, group_size)``, the int8 (B or 1, G, G) table of which group of
# ``group_size`` tokens attends to which; the float64 reference is
# ``reference.cross_view_attention`` with the same bool mask.
def _masked_forward(q, k, v, scale, groups, geometry=None, save_rotated=False):
    from paiworld.kernels.attention_gluon.launch import gluon_attention_forward

    return gluon_attention_forward(q, k, v, scale, None, geometry, save_rotated, groups)


def _group_table(kind, B, G, seed=0):
    """bool ``(B or 1, G, G)`` group table of ``kind``: "rand[-batched]" (about half the pairs,
    the last query group seeing nothing), "causal", "one" (all allowed), "empty" (nothing)."""
    gen = torch.Generator(device="cuda").manual_seed(seed)
    rows = B if kind.endswith("batched") else 1
    if kind.startswith("rand"):
        table = torch.rand(rows, G, G, device="cuda", generator=gen) < 0.5
        table[:, G - 1] = False
        table[:, 0, 0] = True
    elif kind == "causal":
        table = torch.ones(1, G, G, dtype=torch.bool, device="cuda").tril()
    else:
        table = torch.full((1, G, G), kind == "one", dtype=torch.bool, device="cuda")
    return table


def _masked_same_dtype(q, k, v, scale, allowed):
    """PyTorch in q's dtype (``_same_dtype``) with the token mask ``allowed`` (B or 1, S, S):
    rows with no allowed key get out 0 and lse -inf."""
    qh, kh, vh = (x.transpose(1, 2) for x in (q, k, v))
    s = ((qh @ kh.transpose(-1, -2)) * scale).float().masked_fill(~allowed[:, None], -math.inf)
    empty = ~allowed.any(-1)[:, None, :, None]
    p = torch.softmax(s.masked_fill(empty, 0.0), -1).masked_fill(empty, 0.0).to(q.dtype)
    return (p @ vh).transpose(1, 2), torch.logsumexp(s, -1)


def _check_masked(q, k, v, table, group_size, geometry=None, scale=None):
    """The masked kernel against the float64 reference by the flash-attn rule: kv heads
    repeated for GQA, rows with no allowed key exactly out 0 and lse -inf, poisoned outputs
    all written."""
    B, S, H, D = q.shape
    scale = D ** -0.5 if scale is None else scale
    poison_allocator(q.device)
    out, lse = _masked_forward(q, k, v, scale, (table.to(torch.int8), group_size), geometry)
    assert out.shape == (B, S, H, D) and out.dtype == q.dtype and out.is_contiguous()
    assert lse.shape == (B, H, S) and lse.dtype == torch.float32 and lse.is_contiguous()
    k_all, v_all = (x.repeat_interleave(H // k.shape[2], dim=2) for x in (k, v))
    V = 1 if geometry is None else geometry[4]
    geo = {} if geometry is None else dict(zip(("rays", "pose", "ray_freqs", "pose_freqs"),
                                               geometry[:4]), interleaved=geometry[5])
    ref_out, ref_lse = reference.cross_view_attention(
        q.to(F64), k_all.to(F64), v_all.to(F64), num_views=V, softmax_scale=scale,
        return_lse=True, group_size=group_size, group_mask=table, **geo)
    q_in, k_in = (q, k_all) if geometry is None else _rotated(q, k_all, geometry)
    allowed = token_mask(S, group_size, table, False, q.device)
    base_out, base_lse = _masked_same_dtype(q_in, k_in, v_all, scale, allowed)
    empty = ref_lse == -math.inf
    assert bool(torch.isfinite(out).all()) and not bool(lse.isnan().any())
    assert torch.equal(lse == -math.inf, empty), "rows with no allowed key: lse -inf there only"
    assert not bool(out.transpose(1, 2)[empty].any()), "rows with no allowed key: out 0"
    assert_flash_close("out", out, ref_out, base_out, atol=1e-3)
    finite = [x.masked_fill(empty, 0.0) for x in (lse, ref_lse, base_lse)]
    assert_flash_close("lse", *finite, atol=1e-3)


# (B, S, H, H_kv, D, dtype, group_size, table kind): group sizes below one key block (100,
# 37, 16: the walk over 3 groups unrolled, and the looped walk), above it (300, 1200, 3600),
# odd tails (1001 = 7 x 143, 333 = 9 x 37, 1040 = 65 x 16), one group, GQA ratios 2 and 8.
MASKED_SHAPES = {
    "S1000-G100-rand-D128-bf16": (2, 1000, 2, 2, 128, torch.bfloat16, 100, "rand"),
    "S1000-G100-rand-batched-D64-fp16": (2, 1000, 3, 3, 64, torch.float16, 100, "rand-batched"),
    "S3600-G300-rand-D64-bf16": (1, 3600, 2, 2, 64, torch.bfloat16, 300, "rand"),
    "S3600-G300-causal-D128-fp16": (1, 3600, 2, 1, 128, torch.float16, 300, "causal"),
    "S7200-G1200-rand-D128-bf16": (1, 7200, 2, 2, 128, torch.bfloat16, 1200, "rand"),
    "S7200-G3600-causal-D64-bf16": (1, 7200, 2, 2, 64, torch.bfloat16, 3600, "causal"),
    "S7200-G3600-rand-D128-fp16": (1, 7200, 1, 1, 128, torch.float16, 3600, "rand"),
    "S1001-G143-causal-D128-bf16": (1, 1001, 2, 2, 128, torch.bfloat16, 143, "causal"),
    "S333-G37-rand-D64-bf16": (2, 333, 2, 2, 64, torch.bfloat16, 37, "rand"),
    "S1040-G16-rand-D128-fp16": (1, 1040, 2, 2, 128, torch.float16, 16, "rand"),
    "S1000-G1000-one-D128-bf16": (1, 1000, 2, 2, 128, torch.bfloat16, 1000, "one"),
    "S333-G111-empty-D64-fp16": (2, 333, 2, 2, 64, torch.float16, 111, "empty"),
    "S113-G113-empty-D128-bf16": (1, 113, 2, 2, 128, torch.bfloat16, 113, "empty"),
    "S1000-H4-KV2-G100-rand-D128-bf16": (1, 1000, 4, 2, 128, torch.bfloat16, 100, "rand"),
    "S3600-H8-KV1-G1200-causal-D64-fp16": (1, 3600, 8, 1, 64, torch.float16, 1200, "causal"),
    "S999-H8-KV1-G37-rand-D128-bf16": (1, 999, 8, 1, 128, torch.bfloat16, 37, "rand"),
}


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("shape", list(MASKED_SHAPES), ids=list(MASKED_SHAPES))
def test_gluon_masked_parity(shape):
    B, S, H, H_kv, D, dtype, group_size, kind = MASKED_SHAPES[shape]
    q = torch.randn(B, S, H, D, device="cuda", dtype=dtype)
    k, v = (torch.randn(B, S, H_kv, D, device="cuda", dtype=dtype) for _ in range(2))
    _check_masked(q, k, v, _group_table(kind, B, S // group_size), group_size)


# (B, S, H, H_kv, D, dtype, V, group_size, table kind) with Geo-RoPE of 1 and 5 views.
MASKED_ROPE_SHAPES = {
    "S1000-V5-G200-rand-D128-bf16": (2, 1000, 2, 2, 128, torch.bfloat16, 5, 200, "rand"),
    "S3600-V1-G100-causal-D64-fp16": (1, 3600, 2, 2, 64, torch.float16, 1, 100, "causal"),
    "S3000-V5-H4-KV2-G600-rand-D128-bf16": (1, 3000, 4, 2, 128, torch.bfloat16, 5, 600,
                                            "rand-batched"),
    "S335-V5-H8-KV1-G67-rand-D64-bf16": (1, 335, 8, 1, 64, torch.bfloat16, 5, 67, "rand"),
}


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("layout", list(LAYOUTS))
@pytest.mark.parametrize("shape", list(MASKED_ROPE_SHAPES), ids=list(MASKED_ROPE_SHAPES))
def test_gluon_masked_geo_rope_parity(shape, layout):
    B, S, H, H_kv, D, dtype, V, group_size, kind = MASKED_ROPE_SHAPES[shape]
    q = torch.randn(B, S, H, D, device="cuda", dtype=dtype)
    k, v = (torch.randn(B, S, H_kv, D, device="cuda", dtype=dtype) for _ in range(2))
    _check_masked(q, k, v, _group_table(kind, B, S // group_size), group_size,
                  geometry=_geometry(B, S, V, D, LAYOUTS[layout]))


@pytest.mark.gpu
@hopper_only
def test_gluon_one_group_mask_is_full_attention():
    """A single allowed group gives the unmasked kernel's outputs (a masked first block and
    unmasked ones: the same scores, to rounding of the order of the blocks)."""
    B, S, H, D = 2, 1000, 2, 128
    q, k, v = _tokens(B, S, H, D, torch.bfloat16)
    out, lse = _masked_forward(q, k, v, D ** -0.5,
                               (torch.ones(1, 1, 1, dtype=torch.int8, device="cuda"), S))
    full_out, full_lse = _forward(q, k, v, D ** -0.5)
    assert torch.allclose(out.float(), full_out.float(), atol=1e-2, rtol=0)
    assert torch.allclose(lse, full_lse, atol=1e-4, rtol=0)


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("where", ["q", "k", "v"])
def test_gluon_masked_nan_in_nan_out(where):
    """A NaN in q poisons its query's row if it may attend to any key; in k, the rows allowed
    to attend to that key (as the float64 reference, which masks forbidden scores first); in
    v, at least the channel of the rows allowed to attend to it (the kernel also multiplies
    forbidden pairs of visited blocks by 0, the reference those of every block)."""
    B, S, H, D, group_size = 1, 600, 2, 64, 100
    tensors = dict(zip("qkv", _tokens(B, S, H, D, torch.bfloat16)))
    table = _group_table("rand", B, S // group_size, seed=3)
    token = 250
    tensors[where][0, token, 1, 3] = float("nan")
    out, lse = _masked_forward(tensors["q"], tensors["k"], tensors["v"], D ** -0.5,
                               (table.to(torch.int8), group_size))
    ref_out, ref_lse = reference.cross_view_attention(
        *(tensors[x].to(F64) for x in "qkv"), num_views=1, softmax_scale=D ** -0.5,
        return_lse=True, group_size=group_size, group_mask=table)
    allowed = token_mask(S, group_size, table, False, "cuda")[0]
    if where == "v":
        sees = allowed[:, token]
        assert bool(sees.any()) and bool(out[0, sees, 1, 3].isnan().all())
        assert not bool(out[0, :, 0].isnan().any()) and not bool(lse.isnan().any())
        return
    _assert_nan_pattern(out, lse, ref_out, ref_lse)


@pytest.mark.gpu
@hopper_only
def test_gluon_masked_saves_rotated_and_feeds_itself():
    """With a mask and ``save_rotated`` the rotated q and k are returned (every row of the last
    Q tile, an empty-row tile's too), and the masked kernel on them without geometry gives the
    same bits."""
    B, S, H, D, V, group_size = 1, 1000, 2, 128, 5, 100
    q, k, v = _tokens(B, S, H, D, torch.bfloat16)
    geometry = _geometry(B, S, V, D, True)
    groups = (_group_table("rand", B, S // group_size).to(torch.int8), group_size)
    poison_allocator("cuda")
    out, lse, q_rot, k_rot = _masked_forward(q, k, v, D ** -0.5, groups, geometry, True)
    assert bool(torch.isfinite(q_rot).all()) and bool(torch.isfinite(out).all())
    plain_out, plain_lse = _masked_forward(q_rot, k_rot, v, D ** -0.5, groups)
    assert torch.equal(out, plain_out) and torch.equal(lse, plain_lse)


_MASKED_COMPILE = """
import dataclasses, os, torch
import paiworld
from benchmarks.ptxas_report import compile_only, log_usage, ptxas_log, serialised_wgmma
from paiworld.kernels.attention_gluon.launch import gluon_attention_forward
from paiworld.kernels.attention_gluon.tiles import gluon_attention_tiles
S = 3600
cases = [(D, *case) for D in (64, 128) for case in (
    (torch.bfloat16, 1200, "", 2, True), (torch.float16, 100, "il", 1, True),
    (torch.bfloat16, 16, "half", 1, False), (torch.float16, 3600, "", 8, False))]
cases = cases[int(os.environ["COMPILE_SHARD"])::int(os.environ["COMPILE_SHARDS"])]
for D, dtype, group_size, rope, kv, pingpong in cases:
    q = torch.empty(1, S, 8, D, dtype=dtype)
    k = torch.empty(1, S, 8 // kv, D, dtype=dtype)
    geometry = None
    if rope:
        geometry = (torch.empty(1, S, 3), torch.empty(1, 3, 12),
                    *paiworld.geo_rope_frequencies(D), 3, rope == "il")
    G = S // group_size
    groups = (torch.ones(1, G, G, dtype=torch.int8), group_size)
    tiles = dataclasses.replace(gluon_attention_tiles(D, dtype, S, group_size),
                                pingpong=pingpong)
    compiled = []
    with compile_only(compiled):
        gluon_attention_forward(q, k, k, D ** -0.5, tiles, geometry, bool(rope), groups)
    for name, _, c in compiled:
        if name != "attention_fwd_ws_kernel":
            continue
        log = ptxas_log(c.asm["ptx"])
        regs, spills = log_usage(log)
        serial = serialised_wgmma(log)
        stack = "0 bytes stack frame" not in log
        print(f"D{D} {str(dtype)[6:]} G{group_size} rope {rope or '-'} gqa {kv} "
              f"pingpong {int(pingpong)} regs {regs} spill {spills} stack {int(stack)} "
              f"smem {c.metadata.shared} serial {int(serial)}")
"""


@pytest.mark.slow
def test_gluon_masked_kernel_compiles_for_sm90(tmp_path):
    """The masked kernel at D 64 and 128, bf16 and fp16, groups wider than a key block and
    narrower (the unrolled and the looped walk of ``masks.py``), with and without GQA and
    Geo-RoPE (storing the rotated q), ping-pong on and off, compiles for sm_90 (stand-in
    driver, Triton's ptxas; nothing runs): no spills, no stack frame, no serialised
    wgmma, shared memory within a block's 227 KiB."""
    for line in sm90_compile_lines(_MASKED_COMPILE, tmp_path, 8):
        fields = dict(re.findall(r"(regs|spill|stack|smem|serial) (\d+)", line))
        assert int(fields["spill"]) == 0 and int(fields["stack"]) == 0, line
        assert int(fields["serial"]) == 0, line
        assert int(fields["smem"]) <= 227 * 1024, line
