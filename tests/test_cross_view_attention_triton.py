"""Triton cross-view attention (Geo-RoPE folded in) against the float64 reference.

CPU runs the kernels through the Triton interpreter (conftest sets ``TRITON_INTERPRET=1``) at
small shapes; the ``gpu`` tests run the compiled kernels at training sequence lengths (113 to
4096) and head dims 16 to 256. Tolerance the flash-attn way: error against float64 at most 2x
(3x for gradients) the error of PyTorch computing the same attention in the inputs' dtype.
"""
from __future__ import annotations

import math

import pytest
import torch

import dataclasses
import functools
import importlib

from torch._subclasses.fake_tensor import FakeTensorMode

from paiworld import ops, reference
from paiworld.kernels._target import target_of
from paiworld.kernels.attention import launch, op as _registers_attention_ops  # noqa: F401
from paiworld.kernels.attention.tiles import attention_tiles
from paiworld.kernels.geo_rope.launch import geo_rope_forward
from paiworld.reference.cross_view_attention import token_mask
from paiworld.ops._backends import attention_auto_backend
from tests.utils import (DEVICE, assert_flash_close, deterministic_algorithms, hopper_only,
                         poison_allocator, random_geometry)

cross_view_attention = functools.partial(ops.cross_view_attention, backend="triton")

F64 = torch.float64


def _tokens(B, S, H, D, dtype, packed=False):
    if packed:  # q, k, v as strided slices of one (B, S, 3, H, D) projection
        qkv = torch.randn(B, S, 3, H, D, device=DEVICE, dtype=dtype)
        return [x.detach().requires_grad_() for x in qkv.unbind(2)]
    return [torch.randn(B, S, H, D, device=DEVICE, dtype=dtype, requires_grad=True)
            for _ in range(3)]


def _geometry(B, S, V, D, geo):
    return random_geometry(B, S, V, D) if geo else (None, None, None, None)


def _torch_same_dtype(q, k, v, geometry, V, interleaved, scale):
    """Attention as PyTorch computes it in q's dtype: rounded rotated q/k, scores in the
    dtype, softmax in float32 rounded back (flash-attn's ``attention_ref`` without upcast)."""
    if geometry[0] is not None:
        q, k = reference.geo_rope_qk(q, k, *geometry, num_views=V, interleaved=interleaved)
    qh, kh, vh = (x.transpose(1, 2) for x in (q, k, v))
    s = (qh @ kh.transpose(-1, -2)) * scale
    lse = torch.logsumexp(s.float(), dim=-1)
    p = torch.softmax(s.float(), dim=-1).to(q.dtype)
    return (p @ vh).transpose(1, 2), lse


def _grads(out, lse, inputs, dout, dlse):
    loss = (out.float() * dout.float()).sum()
    if dlse is not None:
        loss = loss + (lse * dlse).sum()
    return torch.autograd.grad(loss, inputs)


def _public_op(q, k, v, geometry, V, interleaved, softmax_scale, dout, dlse):
    """``(out, lse, dq, dk, dv)`` of the triton backend through ``paiworld.ops``."""
    rays, pose, rf, pf = geometry
    out, lse = cross_view_attention(q, k, v, num_views=V, rays=rays, pose=pose, ray_freqs=rf,
                                    pose_freqs=pf, interleaved=interleaved,
                                    softmax_scale=softmax_scale, return_lse=True)
    return (out, lse, *_grads(out, lse, (q, k, v), dout, dlse))


def _check_parity(q, k, v, geometry, V, interleaved, softmax_scale, *, lse_grad=False,
                  fwd_factor=2.0, grad_factor=3.0, run=_public_op):
    scale = 1.0 / math.sqrt(q.shape[-1]) if softmax_scale is None else softmax_scale
    B, S, H, _ = q.shape
    dout = torch.randn_like(q)
    dlse = torch.randn(B, H, S, device=q.device) if lse_grad else None
    rays, pose, rf, pf = geometry

    poison_allocator(q.device)
    got = run(q, k, v, geometry, V, interleaved, softmax_scale, dout, dlse)

    q64, k64, v64 = (x.detach().to(F64).requires_grad_() for x in (q, k, v))
    ref_out, ref_lse = reference.cross_view_attention(
        q64, k64, v64, num_views=V, rays=rays, pose=pose, ray_freqs=rf, pose_freqs=pf,
        interleaved=interleaved, softmax_scale=softmax_scale, return_lse=True)
    ref = (ref_out, ref_lse, *_grads(ref_out, ref_lse, (q64, k64, v64), dout,
                                     None if dlse is None else dlse.to(F64)))

    qb, kb, vb = (x.detach().requires_grad_() for x in (q, k, v))
    base_out, base_lse = _torch_same_dtype(qb, kb, vb, geometry, V, interleaved, scale)
    base = (base_out, base_lse, *_grads(base_out, base_lse, (qb, kb, vb), dout, dlse))

    for name, g, r, b in zip(("out", "lse", "dq", "dk", "dv"), got, ref, base):
        assert g.dtype == (torch.float32 if name == "lse" else q.dtype), f"{name}: {g.dtype}"
        factor = fwd_factor if name in ("out", "lse") else grad_factor
        assert_flash_close(name, g, r, b, factor=factor)


# (B, V, L, H, D, dtype, interleaved, geometry, softmax_scale): odd S everywhere.
CPU_CASES = [
    (1, 3, 37, 2, 32, torch.float32, True, True, None),
    (1, 3, 37, 2, 80, torch.float32, False, True, None),
    (1, 5, 9, 2, 32, torch.float16, False, True, 0.3),
    (1, 1, 37, 2, 80, torch.float16, True, True, None),
    (2, 3, 37, 1, 32, torch.float32, True, False, -0.2),
    (1, 5, 7, 3, 80, torch.float16, True, False, None),
    (1, 3, 5, 2, 4, torch.float32, False, True, 1.5),
    (1, 3, 11, 1, 256, torch.float16, False, True, None),
]


@pytest.mark.parametrize("B,V,L,H,D,dtype,interleaved,geo,scale", CPU_CASES)
def test_triton_parity(B, V, L, H, D, dtype, interleaved, geo, scale):
    q, k, v = _tokens(B, V * L, H, D, dtype)
    _check_parity(q, k, v, _geometry(B, V * L, V, D, geo), V, interleaved, scale)


def test_triton_strided_inputs_and_lse_gradient():
    """q/k/v as slices of a packed qkv, strided float64 rays, and a loss that uses lse."""
    B, V, L, H, D = 1, 3, 13, 2, 32
    S = V * L
    q, k, v = _tokens(B, S, H, D, torch.float32, packed=True)
    assert not q.is_contiguous()
    rays, pose, rf, pf = random_geometry(B, S, V, D, dtype=F64)
    rays = torch.cat([rays, torch.zeros_like(rays[..., :1])], dim=-1)[..., :3]
    assert not rays.is_contiguous()
    _check_parity(q, k, v, (rays, pose, rf, pf), V, False, None, lse_grad=True)


def test_triton_through_public_op():
    B, V, L, H, D = 1, 3, 11, 2, 32
    S = V * L
    q, k, v = (torch.randn(B, S, H, D, device=DEVICE) for _ in range(3))
    rays, pose, rf, pf = random_geometry(B, S, V, D)
    out, lse = ops.cross_view_attention(q, k, v, num_views=V, rays=rays, pose=pose,
                                        return_lse=True, backend="triton")
    ref_out, ref_lse = reference.cross_view_attention(q, k, v, num_views=V, rays=rays,
                                                      pose=pose, ray_freqs=rf, pose_freqs=pf,
                                                      return_lse=True)
    assert lse.shape == (B, H, S) and lse.dtype == torch.float32
    assert_flash_close("out", out, ref_out, ref_out, atol=1e-5)
    assert_flash_close("lse", lse, ref_lse, ref_lse, atol=1e-5)


@pytest.mark.parametrize("where", ["q", "k", "v"])
def test_triton_nan_in_nan_out(where):
    B, V, L, H, D = 1, 3, 7, 2, 32
    S = V * L
    tensors = {n: torch.randn(B, S, H, D, device=DEVICE) for n in "qkv"}
    tensors[where][0, 5, 1, 3] = float("nan")
    geometry = random_geometry(B, S, V, D)
    kw = dict(num_views=V, rays=geometry[0], pose=geometry[1], ray_freqs=geometry[2],
              pose_freqs=geometry[3])
    out = cross_view_attention(tensors["q"], tensors["k"], tensors["v"], **kw)
    ref = reference.cross_view_attention(tensors["q"].double(), tensors["k"].double(),
                                         tensors["v"].double(), **kw)
    assert bool(ref.isnan().any())
    assert torch.equal(out.isnan(), ref.isnan()), (
        f"NaN pattern differs: {int(out.isnan().sum())} NaN vs the reference's "
        f"{int(ref.isnan().sum())}")


def _tma_capable() -> bool:
    """Where the forward's tensor-descriptor path can run: the interpreter, or NVIDIA Hopper+."""
    if not torch.cuda.is_available():
        return True
    return torch.version.hip is None and torch.cuda.get_device_capability()[0] >= 9


def _layout(layout, B, S, H, D, dtype):
    """q, k, v leaves ``(B, S, H, D)`` in a memory layout: "bshd" (contiguous), "packed"
    (slices of one qkv), "bhsd" (transposed views), "misaligned" (base 2 bytes off 16)."""
    if layout == "packed":
        return _tokens(B, S, H, D, dtype, packed=True)
    if layout == "bhsd":
        return [torch.randn(B, H, S, D, device=DEVICE, dtype=dtype).transpose(1, 2)
                .requires_grad_() for _ in range(3)]
    if layout == "misaligned":
        n = B * S * H * D
        return [torch.randn(n + 1, device=DEVICE, dtype=dtype)[1:].view(B, S, H, D).detach()
                .requires_grad_() for _ in range(3)]
    return _tokens(B, S, H, D, dtype)


@pytest.mark.parametrize("layout,tma", [("bshd", True), ("packed", True), ("bhsd", True),
                                        ("misaligned", False)])
def test_triton_forward_paths(layout, tma):
    """float16, D = 32: the descriptor path for every 16-byte aligned layout (the interpreter
    too), the pointer path for a misaligned base; out, lse and gradients match either way."""
    B, V, L, H, D = 1, 3, 13, 2, 32
    q, k, v = _layout(layout, B, V * L, H, D, torch.float16)
    target = target_of(q.device)
    plain, rotated = (attention_tiles(D, q.dtype, rope, target) for rope in (False, True))
    assert launch.uses_tma(q, k, v, plain) == (tma and _tma_capable()), f"{layout}: path"
    assert not launch.uses_tma(q, k, v, rotated), f"{layout}: Geo-RoPE takes the pointer path"
    for geo in (False, True):
        _check_parity(q, k, v, _geometry(B, V * L, V, D, geo), V, False, None)


def _launchers(tiles):
    """``_check_parity``'s ``run`` through the launchers with explicit ``tiles``."""
    def run(q, k, v, geometry, V, interleaved, softmax_scale, dout, dlse):
        scale = 1.0 / math.sqrt(q.shape[-1]) if softmax_scale is None else softmax_scale
        out, lse, q_rot, k_rot = launch.attention_forward(q, k, v, *geometry, V, interleaved,
                                                          scale, True, tiles)
        if geometry[0] is None:
            q_rot, k_rot = q, k
        grads = launch.attention_backward(dout, dlse, q_rot, k_rot, v, out, lse, *geometry, V,
                                          interleaved, scale, tiles)
        return (out, lse, *grads)

    return run


@pytest.mark.parametrize("interleaved,dtype", [(True, torch.float32), (False, torch.float16)])
def test_triton_wide_head_route(monkeypatch, interleaved, dtype):
    """Heads wider than the prologue's rotation handles get q rotated with k by the Geo-RoPE
    kernel before a plain forward (forced here at D 32 through the tiles): one rotation launch
    for both, and out, lse (with its gradient) and dq, dk, dv match."""
    rotations = []
    real = launch.geo_rope_forward

    def spy(q, k, *args, **kwargs):
        rotations.append((k is not None, args[-1]))
        return real(q, k, *args, **kwargs)

    monkeypatch.setattr(launch, "geo_rope_forward", spy)
    B, V, L, H, D = 1, 3, 13, 2, 32
    q, k, v = _tokens(B, V * L, H, D, dtype)
    target = target_of(q.device)
    # The path a wide head takes: no rotation in the prologue, so the descriptor path is open.
    tiles = dataclasses.replace(attention_tiles(D, dtype, True, target), rope_in_kernel=False,
                                tma=attention_tiles(D, dtype, False, target).tma)
    _check_parity(q, k, v, _geometry(B, V * L, V, D, True), V, interleaved, None, lse_grad=True,
                  run=_launchers(tiles))
    assert rotations == [(True, False)], f"rotation launches (with k, inverse): {rotations}"


def _group_kwargs(groups):
    """The reference's mask arguments for a launcher's ``groups`` (``(int8 table (B or 1, G,
    G), group_size)``, or None)."""
    if groups is None:
        return {}
    table, group_size = groups
    return dict(group_size=group_size, group_mask=(table[0] if table.shape[0] == 1 else table)
                .bool())


def _stand_in_gluon(calls):
    """The Gluon forward's contract by ``paiworld.reference``: ``(out, lse)`` of attention on
    the tokens it is given, rotated by Geo-RoPE first where ``geometry`` is given (GQA: each kv
    head serves a group of query heads), under the group mask ``groups``; records each call's
    rotated q and k, whether it rotated them and its mask."""
    def forward(q, k, v, softmax_scale, geometry=None, groups=None):
        if geometry is not None:
            *geo, V, interleaved = geometry
            q, k = (reference.geo_rope(x, *geo, num_views=V, interleaved=interleaved).to(x.dtype)
                    for x in (q, k))
        calls.append((q.detach().clone(), k.detach().clone(), geometry is not None, groups))
        out, lse = reference.cross_view_attention(q, k, v, num_views=1,
                                                  softmax_scale=softmax_scale, return_lse=True,
                                                  **_group_kwargs(groups))
        return out.contiguous(), lse.float()
    return forward


def _stand_in_gluon_backward(calls):
    """The Gluon backward's contract in PyTorch (float32 math): ``(dq, dk, dv)`` of attention
    on the (rotated) tokens it is given, kv heads shared by groups of query heads (their
    gradients summed over each group), under the group mask ``groups``; records each call's
    q shape and mask. With P = softmax(c q k^T) over the allowed keys (0 elsewhere, and in
    rows with none): dv = P^T dout, ds = P (dout v^T - rowsum(dout out) + dlse), dq = c ds k,
    dk = c ds^T q; with ``geometry``, dq and dk turned back by its transposed rotation (the
    Geo-RoPE kernel's inverse). Records whether geometry came too."""
    def backward(dout, dlse, q, k, v, out, lse, softmax_scale, groups=None, geometry=None):
        calls.append((q.shape, groups, geometry is not None))
        per_kv = q.shape[2] // k.shape[2]
        qh, oh, gh = (x.transpose(1, 2).float() for x in (q, out, dout))
        kh, vh = (x.transpose(1, 2).float().repeat_interleave(per_kv, dim=1) for x in (k, v))
        s = (qh @ kh.transpose(-1, -2)) * softmax_scale
        if groups is not None:
            table, L = groups
            allowed = token_mask(q.shape[1], L, table.bool(), False, table.device)[:, None]
            s = s.masked_fill(~allowed, float("-inf"))
        p = torch.softmax(s, dim=-1).nan_to_num(0.0)
        row = (gh * oh).sum(-1) - (0 if dlse is None else dlse.float())
        ds = p * (gh @ vh.transpose(-1, -2) - row[..., None])
        dq, dk, dv = (softmax_scale * ds @ kh, softmax_scale * ds.transpose(-1, -2) @ qh,
                      p.transpose(-1, -2) @ gh)
        B, H, S, D = dk.shape
        dk, dv = (g.view(B, H // per_kv, per_kv, S, D).sum(2) for g in (dk, dv))
        dq, dk, dv = (g.transpose(1, 2).to(dout.dtype).contiguous() for g in (dq, dk, dv))
        if geometry is not None:  # one launch each: dk may have fewer heads (GQA)
            dq, dk = (geo_rope_forward(g, None, *geometry, True)[0] for g in (dq, dk))
        return dq, dk, dv
    return backward


def _route_to_stand_ins(monkeypatch, gluon_backward: bool):
    """The Gluon route as on an sm_90 GPU, its kernels stood in for: ``(forward calls,
    backward calls)``, each recorded by the stand-ins."""
    from paiworld.kernels.attention import gluon_route

    calls, backward_calls = [], []
    monkeypatch.setattr(gluon_route, "forward_reads", lambda q, k, v: True)
    monkeypatch.setattr(gluon_route, "backward_reads", lambda *tokens, masked: gluon_backward)
    monkeypatch.setattr(gluon_route, "forward", _stand_in_gluon(calls))
    monkeypatch.setattr(gluon_route, "backward", _stand_in_gluon_backward(backward_calls))
    return calls, backward_calls


@pytest.mark.parametrize("D,H_kv,masked,deterministic,takes", [
    (128, 4, False, False, True), (128, 2, True, True, True), (64, 4, False, False, True),
    (64, 4, True, False, False), (64, 2, False, False, False), (64, 4, False, True, False),
    (32, 4, False, False, False)],
    ids=["D128", "D128-gqa-masked-deterministic", "D64", "D64-masked", "D64-gqa",
         "D64-deterministic", "D32"])
def test_gluon_backward_route_by_head_dim(monkeypatch, D, H_kv, masked, deterministic, takes):
    """Where the Gluon forward reads the tokens (stood in for), the Gluon backward takes every
    call at D 128, and at D 64 only those its dQ reduction serves: no mask, k with q's heads,
    not under deterministic algorithms (Geo-RoPE does not count: the dQ sum's cast turns it
    back)."""
    from paiworld.kernels.attention import gluon_route

    monkeypatch.setattr(gluon_route, "forward_reads", lambda q, k, v: True)
    q = torch.empty(1, 8, 4, D, dtype=torch.bfloat16)
    k = torch.empty(1, 8, H_kv, D, dtype=torch.bfloat16)
    with deterministic_algorithms(deterministic):
        got = gluon_route.backward_reads(q, q, k, k, q, masked=masked)
    assert got == takes, (D, H_kv, masked, deterministic)


@pytest.mark.parametrize("geo,H_kv,gluon_backward,D",
                         [(True, 2, False, 32), (False, 2, False, 32), (True, 1, False, 32),
                          (True, 2, True, 32), (False, 2, True, 32), (True, 1, False, 128),
                          (True, 2, True, 128), (True, 2, False, 64)],
                         ids=["geo-rope", "plain", "geo-rope-gqa", "geo-rope-gluon-backward",
                              "plain-gluon-backward", "q-rotated-in-kernel-gqa",
                              "q-rotated-in-kernel-gluon-backward", "q-rotated-in-kernel-D64"])
def test_triton_route_to_the_gluon_kernels(monkeypatch, geo, H_kv, gluon_backward, D):
    """Where the Gluon kernels read the tokens (an sm_90 GPU; stood in for here), the triton
    backend runs the Gluon forward on q and k rotated by Geo-RoPE (k with fewer heads too:
    GQA; q by the Geo-RoPE kernel with k where the backward reads the rotated q, else by the
    Gluon kernel itself at D 64 and 128), and the Gluon backward where it reads them (else the
    Triton backward), whose dq and dk are rotated back: out, lse and every gradient match.
    Explicit tiles or a negative scale keep the Triton kernels."""
    calls, backward_calls = _route_to_stand_ins(monkeypatch, gluon_backward)
    B, V, L, H = 1, 3, 13, 2
    q = _tokens(B, V * L, H, D, torch.float32)[0]
    k, v = _tokens(B, V * L, H_kv, D, torch.float32)[:2]
    geometry = _geometry(B, V * L, V, D, geo)
    _check_parity(q, k, v, geometry, V, True, None, lse_grad=True)
    assert len(calls) == 1, f"{len(calls)} Gluon forward calls"
    assert len(backward_calls) == gluon_backward, f"{len(backward_calls)} Gluon backward calls"
    if gluon_backward:
        assert backward_calls[0][2] == (geo and D == 128), "dq, dk turned back in the kernel"
    assert not calls[0][2], "the Gluon kernel rotated q, which the backward reads rotated"
    want = ((reference.geo_rope(q, *geometry, num_views=V),
             reference.geo_rope(k, *geometry, num_views=V)) if geo else (q, k))
    for name, got, ref in zip("qk", calls[0][:2], want):
        assert torch.allclose(got, ref.detach(), atol=1e-5), f"{name}: not rotated as Geo-RoPE"
    out = launch.attention_forward(q.detach(), k.detach(), v.detach(), *geometry, V, True,
                                   D ** -0.5, False)[0]
    rotated = geo and D in (64, 128)
    assert calls[-1][2] == rotated, f"without a backward: q rotated in the kernel, {D}"
    ref = reference.cross_view_attention(*(x.detach().double() for x in (q, k, v)), num_views=V,
                                         **dict(zip(("rays", "pose", "ray_freqs", "pose_freqs"),
                                                    geometry)))
    torch.testing.assert_close(out.double(), ref, atol=1e-4, rtol=1e-4)
    taken = len(calls)
    target = target_of(q.device)
    for label, args in {
            "tiles": dict(tiles=attention_tiles(D, q.dtype, geo, target)),
            "negative scale": dict(softmax_scale=-0.2)}.items():
        kwargs = {"tiles": None, "softmax_scale": 0.2, **args}
        out, lse, q_rot, k_rot = launch.attention_forward(
            q.detach(), k.detach(), v.detach(), *geometry, V, True, kwargs["softmax_scale"],
            True, kwargs["tiles"])
        q_rot, k_rot = (q, k) if not geo else (q_rot, k_rot)
        launch.attention_backward(torch.ones_like(out), None, q_rot.detach(), k_rot.detach(),
                                  v.detach(), out, lse, *geometry, V, True,
                                  kwargs["softmax_scale"], kwargs["tiles"])
        assert len(calls) == taken, f"{label}: took the Gluon forward"
        assert len(backward_calls) == gluon_backward, f"{label}: took the Gluon backward"


@pytest.mark.parametrize("H_kv,causal,D", [(2, False, 32), (1, True, 32), (2, True, 128)],
                         ids=["views-mask", "mqa-causal-mask", "D128-gqa-causal-mask"])
def test_triton_route_takes_group_masks_to_the_gluon_kernels(monkeypatch, H_kv, causal, D):
    """A group mask (an empty query group among them) reaches the Gluon forward and backward
    as the table the Triton kernels would read; through ``paiworld.ops`` with Geo-RoPE and GQA
    the outputs and gradients match the float64 reference, and the empty group's rows are 0;
    without gradients too (q rotated by the Gluon kernel at D 128)."""
    calls, backward_calls = _route_to_stand_ins(monkeypatch, True)
    B, V, L, H = 2, 3, 5, 2
    S = V * L
    q = _tokens(B, S, H, D, torch.float32)[0]
    k, v = _tokens(B, S, H_kv, D, torch.float32)[:2]
    geometry = _geometry(B, S, V, D, True)
    mask = torch.rand(B, V, V, device=DEVICE) < 0.6
    mask[:, -1] = False
    kwargs = dict(num_views=V, group_size=L, group_mask=mask, causal_groups=causal,
                  **dict(zip(("rays", "pose", "ray_freqs", "pose_freqs"), geometry)))
    out = cross_view_attention(q, k, v, **kwargs)
    dout = torch.randn_like(out)
    grads = torch.autograd.grad(out, (q, k, v), dout)
    allowed = mask & torch.ones(V, V, dtype=torch.bool, device=DEVICE).tril() if causal else mask
    assert len(calls) == len(backward_calls) == 1, (len(calls), len(backward_calls))
    for label, groups in (("forward", calls[0][3]), ("backward", backward_calls[0][1])):
        assert groups is not None and groups[1] == L, f"{label}: mask {groups}"
        assert torch.equal(groups[0].bool(), allowed), f"{label}: table {groups[0]}"
    tokens = [x.detach().double().requires_grad_() for x in (q, k, v)]
    ref = reference.cross_view_attention(*tokens, **kwargs)
    ref_grads = torch.autograd.grad(ref, tokens, dout.double())
    for name, got, want in zip(("out", "dq", "dk", "dv"), (out, *grads), (ref, *ref_grads)):
        torch.testing.assert_close(got.double(), want, atol=1e-4, rtol=1e-4,
                                   msg=lambda m, name=name: f"{name}: {m}")
    assert torch.equal(out[:, -L:], torch.zeros_like(out[:, -L:])), "the empty group's rows"
    with torch.no_grad():  # no backward: at D 128 the Gluon kernel rotates q, under the mask
        again = cross_view_attention(q, k, v, **kwargs)
    assert calls[-1][2] == (D == 128) and calls[-1][3] is not None, (D, calls[-1][2:])
    torch.testing.assert_close(again.double(), ref, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("D", [32, 256])
def test_triton_empty_batch_matches_fake(D):
    """B = 0 with Geo-RoPE, both rotation routes (prologue at D 32, q rotated first at D 256):
    the launcher returns the shapes its fake promises, rotated q and k included."""
    B, V, L, H = 0, 3, 5, 2
    q = torch.randn(B, V * L, H, D, device=DEVICE, dtype=torch.float16)
    geo = random_geometry(B, V * L, V, D)
    got = launch.attention_forward(q, q, q, *geo, V, True, D ** -0.5, True)
    with FakeTensorMode() as mode:
        fake = torch.ops.paiworld.cross_view_attention_triton(
            *(mode.from_tensor(t) for t in (q, q, q, *geo)), V, True, D ** -0.5, True, None, 0)
    assert [tuple(t.shape) for t in got] == [tuple(t.shape) for t in fake], (
        f"shapes {[tuple(t.shape) for t in got]} vs fake {[tuple(t.shape) for t in fake]}")


def test_triton_tail_block_stays_in_its_batch():
    """NaN in batch 1's first key/value must not reach batch 0, whose last K block runs past S
    (on the descriptor path the hardware zero-fills those rows instead of reading batch 1)."""
    B, V, L, H, D = 2, 3, 13, 2, 32
    S = V * L
    q, k, v = (torch.randn(B, S, H, D, device=DEVICE, dtype=torch.float16) for _ in range(3))
    k[1, 0], v[1, 0] = float("nan"), float("nan")
    tiles = attention_tiles(D, q.dtype, False, target_of(q.device))
    assert launch.uses_tma(q, k, v, tiles) == _tma_capable()
    out = cross_view_attention(q, k, v, num_views=V)
    ref = reference.cross_view_attention(q.double(), k.double(), v.double(), num_views=V)
    assert bool(ref[1].isnan().all()) and not bool(ref[0].isnan().any())
    assert torch.equal(out.isnan(), ref.isnan()), (
        f"NaN pattern differs: {int(out[0].isnan().sum())} NaN in batch 0 (expected none), "
        f"{int(out[1].isnan().sum())}/{out[1].numel()} in batch 1 (expected all)")
    assert_flash_close("out batch 0", out[0], ref[0], _torch_same_dtype(
        q[:1], k[:1], v[:1], (None,) * 4, V, True, 1 / math.sqrt(D))[0][0])


def test_triton_rejects_float64():
    q = torch.randn(1, 4, 1, 8, device=DEVICE, dtype=F64)
    with pytest.raises(TypeError, match="^q: .*float64"):
        cross_view_attention(q, q, q, num_views=1)


@pytest.mark.slow
@pytest.mark.parametrize("geo,masked", [(True, False), (False, False), (True, True)],
                         ids=["geo", "plain", "geo-mask-gqa"])
def test_triton_opcheck(geo, masked):
    B, V, L, H, D = 1, 2, 5, 2, 16
    S = V * L
    H_kv = 1 if masked else H
    q = torch.randn(B, S, H, D, device=DEVICE, requires_grad=True)
    k, v = (torch.randn(B, S, H_kv, D, device=DEVICE, requires_grad=True) for _ in range(2))
    geometry = _geometry(B, S, V, D, geo)
    mask = torch.tensor([[True, False], [True, True]], device=DEVICE) if masked else None
    table = mask.to(torch.int8)[None] if masked else None
    torch.library.opcheck(torch.ops.paiworld.cross_view_attention_triton.default,
                          (q, k, v, *geometry, V, True, 0.3, geo, table, L if masked else 0))
    q_rot, k_rot = ((q, k) if not geo else reference.geo_rope_qk(q, k, *geometry, num_views=V))
    out, lse = reference.cross_view_attention(q, k, v, num_views=V, rays=geometry[0],
                                              pose=geometry[1], ray_freqs=geometry[2],
                                              pose_freqs=geometry[3], softmax_scale=0.3,
                                              return_lse=True, group_size=L if masked else None,
                                              group_mask=mask)
    args = (torch.randn_like(out), torch.randn_like(lse), q_rot.detach(), k_rot.detach(),
            v.detach(), out.detach(), lse.detach(), *geometry, V, True, 0.3, table,
            L if masked else 0)
    torch.library.opcheck(torch.ops.paiworld.cross_view_attention_triton_backward.default, args)


# GPU: training sequence lengths and head dims, a curated list (not a product).
GPU_CASES = [
    (2, 1, 113, 2, 64, torch.bfloat16, True, True),
    (1, 3, 400, 2, 128, torch.float16, False, True),
    (1, 3, 1200, 2, 128, torch.bfloat16, True, True),
    (1, 4, 1024, 1, 256, torch.bfloat16, True, True),
    (1, 3, 400, 2, 256, torch.float16, False, False),
    (1, 3, 400, 2, 160, torch.bfloat16, False, True),
    (1, 1, 4096, 1, 64, torch.float16, True, False),
    (1, 3, 400, 2, 80, torch.bfloat16, False, True),
    (1, 1, 113, 2, 128, torch.float32, True, True),
    (1, 3, 1200, 2, 32, torch.bfloat16, True, True),
    (2, 5, 113, 2, 32, torch.float16, False, False),
    (1, 3, 200, 2, 16, torch.bfloat16, False, True),
]


@pytest.mark.gpu
@pytest.mark.parametrize("B,V,L,H,D,dtype,interleaved,geo", GPU_CASES)
def test_triton_parity_gpu(B, V, L, H, D, dtype, interleaved, geo):
    q, k, v = _tokens(B, V * L, H, D, dtype, packed=(D == 128))
    _check_parity(q, k, v, _geometry(B, V * L, V, D, geo), V, interleaved, None)


@pytest.mark.gpu
@pytest.mark.parametrize("D,dtype", [(64, torch.bfloat16), (128, torch.float16)])
def test_triton_kernel_parity_gpu_with_explicit_tiles(D, dtype):
    """The Triton forward itself where the default routes to the Gluon kernel (sm_90)."""
    B, V, L, H = 1, 3, 400, 2
    q, k, v = _tokens(B, V * L, H, D, dtype)
    tiles = attention_tiles(D, dtype, True, target_of(q.device))
    _check_parity(q, k, v, _geometry(B, V * L, V, D, True), V, True, None,
                  run=_launchers(tiles))


@pytest.mark.parametrize("D,dtype,return_lse,masked,gqa,gluon,expected", [
    (32, torch.bfloat16, False, False, False, False, "triton"),
    (16, torch.float16, False, False, False, False, "triton"),
    (64, torch.bfloat16, False, False, False, False, "sdpa"),
    (256, torch.float16, False, False, False, False, "sdpa"),
    (32, torch.float32, False, False, False, False, "sdpa"),
    (64, torch.bfloat16, True, False, False, False, "triton"),
    (64, torch.float64, True, False, False, False, "reference"),
    (128, torch.bfloat16, False, True, True, False, "triton"),
    (256, torch.float16, False, True, False, False, "triton"),
    (128, torch.float32, False, True, False, False, "sdpa"),
    (128, torch.bfloat16, False, False, True, False, "sdpa"),
    (32, torch.bfloat16, False, False, True, False, "sdpa"),
    (128, torch.bfloat16, True, False, True, False, "triton"),
    (128, torch.bfloat16, False, False, False, True, "triton"),
    (64, torch.float16, False, False, False, True, "triton"),
    (128, torch.bfloat16, False, False, True, True, "sdpa"),
])
def test_auto_backend_rule(D, dtype, return_lse, masked, gqa, gluon, expected):
    """The rule on CUDA tensors (no GPU needed to ask it)."""
    choice = attention_auto_backend(torch.device("cuda"), dtype, D, return_lse=return_lse,
                                    masked=masked, gqa=gqa, gluon=gluon)
    assert choice == expected, (D, dtype, return_lse, masked, gqa, gluon, choice)


@pytest.mark.gpu
def test_auto_backend_is_usable():
    B, V, L, H, D = 1, 3, 100, 2, 64
    S = V * L
    q, k, v = (torch.randn(B, S, H, D, device=DEVICE, dtype=torch.bfloat16) for _ in range(3))
    rays, pose, rf, pf = random_geometry(B, S, V, D)
    for return_lse in (True, False):
        choice = attention_auto_backend(q.device, q.dtype, D, return_lse=return_lse)
        assert choice in ("triton", "sdpa")
        assert choice == "triton" or not return_lse
    out = ops.cross_view_attention(q, k, v, num_views=V, rays=rays, pose=pose)
    ref = reference.cross_view_attention(q.double(), k.double(), v.double(), num_views=V,
                                         rays=rays, pose=pose, ray_freqs=rf, pose_freqs=pf)
    base, _ = _torch_same_dtype(q, k, v, (rays, pose, rf, pf), V, True, 1 / math.sqrt(D))
    assert_flash_close("auto out", out, ref, base)


@pytest.mark.gpu
@pytest.mark.parametrize("grad", [False, True], ids=["no-grad", "grad"])
def test_auto_compiles_into_one_graph(grad):
    """``auto``'s rule (which asks for the card and, with gradients, for the backward's dQ
    reduction) traces into one graph under ``torch.compile(fullgraph=True)`` and gives the
    eager call's output (and dv)."""
    B, V, L, H, D = 1, 3, 100, 2, 64
    q, k, v = _tokens(B, V * L, H, D, torch.bfloat16)
    rays, pose, _, _ = random_geometry(B, V * L, V, D)
    dout = torch.randn_like(q)

    def attend(q, k, v):
        return ops.cross_view_attention(q, k, v, num_views=V, rays=rays, pose=pose)
    outs = []
    for fn in (torch.compile(attend, fullgraph=True, backend="aot_eager"), attend):
        with torch.set_grad_enabled(grad):
            out = fn(q, k, v)
        outs.append((out, torch.autograd.grad(out, v, dout)[0]) if grad else (out,))
    for name, a, b in zip(("out", "dv"), *outs):
        assert torch.equal(a, b), (name, (a.float() - b.float()).abs().max())


@pytest.mark.gpu
@hopper_only
@pytest.mark.parametrize("D", [64, 128])
@pytest.mark.parametrize("deterministic,expected", [(False, "triton"), (True, "sdpa")],
                         ids=["default", "deterministic"])
def test_auto_with_gradients_on_sm90(D, deterministic, expected):
    """With gradients on sm_90, ``auto`` runs the triton backend (its Gluon kernels) where
    their backward sums dQ in the dK/dV kernel, and Geo-RoPE + SDPA under
    ``torch.use_deterministic_algorithms``: its out and dv equal that backend's bit for bit
    (the two backends' differ at these inputs)."""
    B, V, L, H = 1, 3, 100, 2
    q, k, v = _tokens(B, V * L, H, D, torch.bfloat16)
    rays, pose, _, _ = random_geometry(B, V * L, V, D)
    dout = torch.randn_like(q)

    def run(backend):
        out = ops.cross_view_attention(q, k, v, num_views=V, rays=rays, pose=pose,
                                       backend=backend)
        return out, torch.autograd.grad(out, v, dout)[0]
    with deterministic_algorithms(deterministic):
        got, want = run("auto"), run(expected)
        other = run("sdpa" if expected == "triton" else "triton")
    assert not torch.equal(want[0], other[0]), "the backends agree: the test cannot tell"
    for name, a, b in zip(("out", "dv"), got, want):
        assert torch.equal(a, b), (f"auto's {name} is not {expected}'s",
                                   (a.float() - b.float()).abs().max())


@pytest.mark.parametrize("geo", [False, True], ids=["plain", "geo-rope"])
def test_triton_second_order_gradient_is_a_clear_error(geo):
    """A first-order gradient with ``create_graph=True`` works (the backward runs as a custom
    op, recorded); differentiating it again raises the backend's clear error."""
    B, V, L, H, D = 1, 3, 13, 2, 32
    q, k, v = _tokens(B, V * L, H, D, torch.float32)
    rays, pose, rf, pf = _geometry(B, V * L, V, D, geo)
    out = cross_view_attention(q, k, v, num_views=V, rays=rays, pose=pose, ray_freqs=rf,
                               pose_freqs=pf)
    (dq,) = torch.autograd.grad(out.sum(), q, create_graph=True)
    assert dq.requires_grad, "create_graph recorded no graph"
    with pytest.raises(RuntimeError, match="double backward"):
        torch.autograd.grad(dq.sum(), q)


def test_custom_op_called_without_saved_rotation_names_the_public_op():
    """The registered op called directly with ``save_rotated=False`` keeps nothing for the
    backward: differentiating it says which function to call instead."""
    B, S, H, D, V = 1, 6, 2, 32, 2
    q, k, v = (torch.randn(B, S, H, D, device=DEVICE, requires_grad=True) for _ in range(3))
    rays, pose, rf, pf = random_geometry(B, S, V, D)
    importlib.import_module("paiworld.kernels.attention.op")  # registers the op
    out, *_ = torch.ops.paiworld.cross_view_attention_triton(q, k, v, rays, pose, rf, pf, V,
                                                             True, D ** -0.5, False, None, 0)
    with pytest.raises(RuntimeError, match="differentiate through "
                                           "paiworld.ops.cross_view_attention"):
        out.sum().backward()


def _chunked_vs_whole(monkeypatch, B, S, H, D, V):
    """Forward (out, lse) and backward of one call with the batch cut into chunks of 2 (as
    batches past the grid's 65535 are) and of the same call whole."""
    qkv = [torch.randn(B, S, H, D, device=DEVICE, requires_grad=True) for _ in range(3)]
    geo = random_geometry(B, S, V, D)
    g_out = torch.randn(B, S, H, D, device=DEVICE)
    results = []
    for limit in (launch.MAX_GRID_YZ, 2):
        monkeypatch.setattr(launch, "MAX_GRID_YZ", limit)
        out, lse = cross_view_attention(*qkv, num_views=V, rays=geo[0], pose=geo[1],
                                        return_lse=True)
        grads = torch.autograd.grad((out, lse), qkv, (g_out, torch.ones_like(lse)))
        results.append((out, lse, *grads))
    return results


def test_batch_past_the_grid_limit_runs_in_chunks(monkeypatch):
    whole, chunked = _chunked_vs_whole(monkeypatch, 5, 6, 2, 32, 2)
    for name, a, b in zip(("out", "lse", "dq", "dk", "dv"), chunked, whole):
        assert torch.equal(a, b), f"{name}: chunked batch differs from the whole"


def test_heads_past_the_grid_limit_are_a_clear_error():
    q = torch.randn(1, 1, 65536, 4, device=DEVICE)
    with pytest.raises(ValueError, match="^q: the triton attention takes at most 65535 heads"):
        cross_view_attention(q, q, q, num_views=1)


@pytest.mark.gpu
def test_gpu_batch_past_the_grid_limit():
    """B = 65537 (batch x frames past the grid's axis): forward and backward as the reference."""
    B, S, H, D, V = 65537, 8, 1, 32, 2
    q, k, v = (torch.randn(B, S, H, D, device=DEVICE, dtype=torch.bfloat16, requires_grad=True)
               for _ in range(3))
    _check_parity(q, k, v, random_geometry(B, S, V, D), V, True, None)


def _autotuner_stand_in(real):
    """``launch._launchable`` as the GPU sees it for a list of candidates: an autotuner (here
    bound to the first candidate, running the TMA pre-hook on the full arguments as the
    autotuner does) and no fixed meta-parameters. The interpreter cannot benchmark."""
    def launchable(kind, candidates):
        kernel, meta = real(kind, candidates[:1])

        class Tuned:
            def __getitem__(self, grid):
                def call(*args, **kwargs):
                    if kind == "fwd_tma":
                        launch._fwd_tma_pre_hook({**dict(zip(kernel.arg_names, args)),
                                                  **kwargs, **meta})
                    return kernel[grid](*args, **kwargs, **meta)
                return call
        return Tuned(), {}

    return launchable


@pytest.mark.parametrize("geo", [False, True], ids=["plain", "geo-rope"])
def test_autotuned_launch(monkeypatch, geo):
    """Unmasked launches over several candidates (an autotuner, no fixed tile) read no tile
    size in the launcher: out, lse and gradients match the reference."""
    monkeypatch.setattr(launch, "_launchable", _autotuner_stand_in(launch._launchable))
    B, V, L, H, D = 1, 3, 13, 2, 32
    q, k, v = _tokens(B, V * L, H, D, torch.float16)
    tiles = attention_tiles(D, q.dtype, geo, target_of(q.device))
    _check_parity(q, k, v, _geometry(B, V * L, V, D, geo), V, False, None, lse_grad=True,
                  run=_launchers(tiles))
