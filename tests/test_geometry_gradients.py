"""Gradients of the geometry (rays, pose, frequency ladders) on every backend.

``geo_rope``, ``geo_rope_qk`` and ``cross_view_attention`` differentiate whichever geometry
tensors require grad, on every backend, to the float64 reference's gradients (flash-attn's
rule, PyTorch's same-dtype gradient as the base); ``paiworld.nn.GeoRoPE`` with a learnable
scale trains to the same parameters on every backend. Geometry with a batch of 1 broadcasts,
and the frequencies default to ``geo_rope_frequencies(D)``.
"""
from __future__ import annotations

import pytest
import torch

import paiworld
from paiworld import ops, reference
from tests.utils import DEVICE, assert_close, assert_flash_close, random_geometry

GEOMETRY = ("rays", "pose", "ray_freqs", "pose_freqs")


def _rope_backends():
    return [pytest.param(b, marks=pytest.mark.skipif(
        b not in ops.available_backends("geo_rope", DEVICE),
        reason=f"{b} backend unavailable on {DEVICE}")) for b in ("triton", "cpp")]


def _attention_backends():
    return [pytest.param(b, marks=pytest.mark.skipif(
        b not in ops.available_backends("cross_view_attention", DEVICE),
        reason=f"{b} backend unavailable on {DEVICE}")) for b in ("triton", "sdpa", "cpp")]


# (B, S, H, D, V, interleaved, dtype)
CASES = [
    (2, 9, 3, 32, 3, True, torch.float32),
    (1, 10, 2, 80, 5, False, torch.float32),
    (1, 7, 3, 64, 1, True, torch.float16),
]
IDS = [f"B{c[0]}-S{c[1]}-H{c[2]}-D{c[3]}-V{c[4]}-{'il' if c[5] else 'half'}-"
       f"{str(c[6]).replace('torch.', '')}" for c in CASES]


def _leaves(tensors, dtype=None):
    return [t.detach().to(dtype or t.dtype).requires_grad_() for t in tensors]


def _grads(fn, tokens, geo, grads_out):
    """``fn(tokens, geo)``'s gradients to tokens and geometry, given the outputs' gradients."""
    outs = fn(tokens, geo)
    outs = outs if isinstance(outs, tuple) else (outs,)
    return torch.autograd.grad(outs, (*tokens, *geo),
                               [g.to(o.dtype) for g, o in zip(grads_out, outs)])


def _check(fn_backend, fn_reference, tokens, geo, grads_out, names):
    got = _grads(fn_backend, _leaves(tokens), _leaves(geo), grads_out)
    ref = _grads(fn_reference, _leaves(tokens, torch.float64), _leaves(geo, torch.float64),
                 grads_out)
    base = _grads(fn_reference, _leaves(tokens), _leaves(geo), grads_out)
    for name, g, r, b in zip(names, got, ref, base):
        assert g is not None, f"{name} got no gradient"
        assert g.dtype == b.dtype, f"{name}: gradient dtype {g.dtype}, expected {b.dtype}"
        assert_flash_close(f"d{name}", g, r, b, factor=3.0, atol=1e-4)


@pytest.mark.parametrize("backend", _rope_backends())
@pytest.mark.parametrize("B,S,H,D,V,interleaved,dtype", CASES, ids=IDS)
def test_geo_rope_qk_geometry_gradients(backend, B, S, H, D, V, interleaved, dtype):
    q, k = (torch.randn(B, S, H, D, device=DEVICE).to(dtype) for _ in range(2))
    geo = random_geometry(B, S, V, D)
    grads_out = [torch.randn(B, S, H, D, device=DEVICE) for _ in range(2)]

    def run(which):
        return lambda tokens, g: ops.geo_rope_qk(*tokens, *g, num_views=V,
                                                 interleaved=interleaved, backend=which)
    _check(run(backend), run("reference"), (q, k), geo, grads_out, ("q", "k", *GEOMETRY))


@pytest.mark.parametrize("backend", _rope_backends())
@pytest.mark.parametrize("interleaved", [True, False])
def test_geo_rope_geometry_gradients(backend, interleaved):
    B, S, H, D, V = 2, 8, 3, 32, 2
    x = torch.randn(B, S, H, D, device=DEVICE)
    geo = random_geometry(B, S, V, D)

    def run(which):
        return lambda tokens, g: ops.geo_rope(*tokens, *g, num_views=V, interleaved=interleaved,
                                              backend=which)
    _check(run(backend), run("reference"), (x,), geo, [torch.randn_like(x)], ("x", *GEOMETRY))


@pytest.mark.parametrize("backend", _rope_backends())
@pytest.mark.parametrize("requiring", ["rays", "ray_freqs", "pose_freqs"])
def test_only_some_geometry_requires_grad(backend, requiring):
    """Only the named tensor gets a gradient; tokens that do not require grad get none."""
    B, S, H, D, V = 1, 6, 2, 16, 3
    q, k = (torch.randn(B, S, H, D, device=DEVICE) for _ in range(2))
    geo = dict(zip(GEOMETRY, random_geometry(B, S, V, D)))
    geo[requiring].requires_grad_()
    q_rot, k_rot = ops.geo_rope_qk(q, k, *geo.values(), num_views=V, backend=backend)
    (q_rot.square().sum() + k_rot.sum()).backward()
    for name, t in geo.items():
        assert (t.grad is not None) == (name == requiring), f"{name}: grad {t.grad}"
    ref = dict(zip(GEOMETRY, _leaves(geo.values(), torch.float64)))
    r_q, r_k = reference.geo_rope_qk(q.double(), k.double(), *ref.values(), num_views=V)
    (r_q.square().sum() + r_k.sum()).backward()
    assert_close(f"d{requiring}", geo[requiring].grad, ref[requiring].grad, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("backend", _rope_backends())
def test_no_grad_mode_keeps_the_kernel_path(backend):
    B, S, H, D, V = 1, 6, 2, 16, 3
    q, k = (torch.randn(B, S, H, D, device=DEVICE) for _ in range(2))
    geo = [t.requires_grad_() for t in random_geometry(B, S, V, D)]
    with torch.no_grad():
        q_rot, k_rot = ops.geo_rope_qk(q, k, *geo, num_views=V, backend=backend)
    assert q_rot.grad_fn is None and k_rot.grad_fn is None
    ref_q, _ = reference.geo_rope_qk(q, k, *[t.detach() for t in geo], num_views=V)
    assert_close("q_rot", q_rot, ref_q, atol=1e-5)


@pytest.mark.parametrize("backend", _rope_backends())
def test_geometry_double_backward(backend):
    """d/dq of the rays' gradient: the angle gradient is built from differentiable ops."""
    B, S, H, D, V = 1, 6, 2, 16, 3
    q, k = (torch.randn(B, S, H, D, device=DEVICE, requires_grad=True) for _ in range(2))
    rays, pose, rf, pf = random_geometry(B, S, V, D)
    rays.requires_grad_()
    w = torch.randn(B, S, H, D, device=DEVICE)

    def second(q_, k_, rays_, which):
        q_rot, k_rot = ops.geo_rope_qk(q_, k_, rays_, pose.to(rays_.dtype), rf.to(rays_.dtype),
                                       pf.to(rays_.dtype), num_views=V, backend=which)
        (d_rays,) = torch.autograd.grad(((q_rot * w.to(q_rot.dtype)).sum() + k_rot.sum()),
                                        rays_, create_graph=True)
        return torch.autograd.grad(d_rays.square().sum(), (q_, k_))
    got = second(q, k, rays, backend)
    ref = second(*_leaves((q, k, rays), torch.float64), "reference")
    for name, g, r in zip(("q", "k"), got, ref):
        assert_close(f"d/d{name} |d rays|^2", g, r, atol=1e-3, rtol=1e-3)


@pytest.mark.parametrize("backend", _attention_backends())
def test_attention_geometry_gradients(backend):
    B, S, H, D, V = 1, 10, 2, 32, 2
    qkv = [torch.randn(B, S, H, D, device=DEVICE) for _ in range(3)]
    geo = random_geometry(B, S, V, D)
    grads_out = [torch.randn(B, S, H, D, device=DEVICE)]

    def run(which):
        return lambda tokens, g: ops.cross_view_attention(
            *tokens, num_views=V, rays=g[0], pose=g[1], ray_freqs=g[2], pose_freqs=g[3],
            backend=which)
    _check(run(backend), run("reference"), qkv, geo, grads_out, ("q", "k", "v", *GEOMETRY))


def _train_geo_rope(backend, dtype=torch.float32, steps=4):
    """A few SGD steps of GeoRoPE's learnable log-scales on a loss of the attention scores
    between tokens (which depend on the angle differences, hence on the scales)."""
    torch.manual_seed(0)
    B, T, V, h, w, H, D = 1, 2, 3, 2, 3, 2, 16
    K = torch.tensor([[1.2 * w, 0.0, w / 2], [0.0, 1.2 * w, h / 2], [0.0, 0.0, 1.0]])
    R = torch.linalg.qr(torch.randn(B, T, V, 3, 3))[0]
    cams = paiworld.nn.Cameras(K.expand(B, T, V, 3, 3).clone(), R, torch.randn(B, T, V, 3),
                               (h, w))
    cams = cams.to(DEVICE, dtype)
    rope = paiworld.nn.GeoRoPE(D, learnable_scale=True, backend=backend).to(DEVICE, dtype)
    q, k = (torch.randn(B * T, V * h * w, H, D, device=DEVICE).to(dtype) for _ in range(2))
    target = torch.randn(B * T, H, V * h * w, V * h * w, device=DEVICE).to(dtype)
    opt = torch.optim.SGD(rope.parameters(), lr=0.02)
    for _ in range(steps):
        q_rot, k_rot = rope(q, k, cams)
        scores = torch.einsum("bshd,bthd->bhst", q_rot, k_rot)
        loss = (scores - target).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return rope.ray_log_scale.detach(), rope.pose_log_scale.detach()


@pytest.mark.parametrize("backend", _rope_backends())
def test_learnable_scale_trains_identically(backend):
    """The same trajectory as the reference, within 3x the float32 reference's own drift from
    the float64 one."""
    got = _train_geo_rope(backend)
    ref = _train_geo_rope("reference", torch.float64)
    base = _train_geo_rope("reference")
    assert ref[0].abs().max() > 0.05, "the reference's scales did not move"
    for name, g, r, b in zip(("ray_log_scale", "pose_log_scale"), got, ref, base):
        assert_flash_close(name, g, r, b, factor=3.0, atol=1e-5)


@pytest.mark.parametrize("backend", [pytest.param("reference"), *_rope_backends()])
def test_broadcast_geometry_and_default_frequencies(backend):
    """rays ``(1, S, 3)`` and pose ``(1, V, 12)`` act as their batch-wide copies (gradients
    summed over the batch), and leaving both frequency tensors out means
    ``geo_rope_frequencies(D)``."""
    B, S, H, D, V = 3, 6, 2, 16, 3
    q, k = (torch.randn(B, S, H, D, device=DEVICE) for _ in range(2))
    rays, pose, rf, pf = random_geometry(1, S, V, D)
    rays.requires_grad_()
    got = ops.geo_rope_qk(q, k, rays, pose, num_views=V, backend=backend)
    (g_rays,) = torch.autograd.grad(sum(t.square().sum() for t in got), rays)
    wide = rays.detach().expand(B, S, 3).clone().requires_grad_()
    want = ops.geo_rope_qk(q, k, wide, pose.expand(B, V, 12), rf, pf, num_views=V,
                           backend="reference")
    (g_wide,) = torch.autograd.grad(sum(t.square().sum() for t in want), wide)
    for name, a, b in (("q_rot", got[0], want[0]), ("k_rot", got[1], want[1])):
        assert_close(name, a, b, atol=1e-5, rtol=1e-5)
    assert_close("d rays", g_rays, g_wide.sum(0, keepdim=True), atol=1e-3, rtol=1e-4)
    x = ops.geo_rope(q, rays.detach(), pose, num_views=V, backend=backend)
    assert_close("geo_rope", x, want[0], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("backend", [pytest.param("reference"), *_attention_backends()])
def test_attention_broadcast_geometry(backend):
    B, S, H, D, V = 2, 6, 2, 16, 2
    qkv = [torch.randn(B, S, H, D, device=DEVICE) for _ in range(3)]
    rays, pose, _, _ = random_geometry(1, S, V, D)
    got = ops.cross_view_attention(*qkv, num_views=V, rays=rays, pose=pose, backend=backend)
    want = ops.cross_view_attention(*qkv, num_views=V, rays=rays.expand(B, S, 3),
                                    pose=pose.expand(B, V, 12), backend="reference")
    assert_close("out", got, want, atol=1e-5, rtol=1e-4)
