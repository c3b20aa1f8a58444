"""Triton Geo-RoPE (``paiworld.kernels.geo_rope``) against the float64 reference.

On a machine without CUDA the kernels run through the Triton interpreter on CPU tensors
(conftest sets ``TRITON_INTERPRET=1``), so shapes here are small; the ``gpu`` tests repeat the
parity at paper scale on the device with a poisoned allocator.
"""
from __future__ import annotations

import functools

import pytest
import torch

from paiworld import geo_rope_frequencies, ops, reference
from paiworld.kernels.geo_rope import op as _registers_geo_rope_ops  # noqa: F401
from paiworld.kernels.geo_rope.launch import geo_rope_forward, geo_rope_table
from paiworld.reference.geo_rope import geo_rope_angles
from tests.utils import (DEVICE, assert_backward_paths_agree, assert_close,
                         assert_flash_close, poison_allocator, random_geometry)

geo_rope = functools.partial(ops.geo_rope, backend="triton")
geo_rope_qk = functools.partial(ops.geo_rope_qk, backend="triton")

# (B, S, H, D, V, interleaved, dtype): odd S and H, V = 1, 3, 5, D = 32, 80, 128, 256.
CPU_CASES = [
    (2, 15, 3, 32, 3, True, torch.float32),
    (1, 15, 3, 32, 3, False, torch.float16),
    (1, 113, 1, 80, 1, True, torch.float16),
    (2, 25, 5, 80, 5, False, torch.float32),
    (1, 9, 7, 128, 3, True, torch.float16),
    (1, 9, 7, 128, 3, False, torch.float32),
    (1, 5, 3, 256, 5, True, torch.float32),
    (2, 3, 1, 256, 1, False, torch.float16),
]


def _ids(cases):
    return [f"B{c[0]}-S{c[1]}-H{c[2]}-D{c[3]}-V{c[4]}-{'il' if c[5] else 'half'}-"
            f"{str(c[6]).replace('torch.', '')}" for c in cases]


def _tokens(B, S, H, D, dtype, device=DEVICE):
    return torch.randn(B, S, H, D, device=device).to(dtype)


def _f64(*ts):
    return [t.double() for t in ts]


def _check_qk(name, q, k, geo, V, interleaved, q_out, k_out):
    """Flash-attn rule against the float64 reference, PyTorch's same-dtype error as the base."""
    ref_q, ref_k = reference.geo_rope_qk(*_f64(q, k, *geo), num_views=V, interleaved=interleaved)
    base_q, base_k = reference.geo_rope_qk(q, k, *geo, num_views=V, interleaved=interleaved)
    assert q_out.dtype == q.dtype and k_out.dtype == k.dtype
    assert q_out.is_contiguous() and k_out.is_contiguous()
    assert_flash_close(f"{name} q", q_out, ref_q, base_q)
    assert_flash_close(f"{name} k", k_out, ref_k, base_k)


@pytest.mark.parametrize("B,S,H,D,V,interleaved,dtype", CPU_CASES, ids=_ids(CPU_CASES))
def test_qk_parity(B, S, H, D, V, interleaved, dtype):
    q, k = _tokens(B, S, H, D, dtype), _tokens(B, S, H, D, dtype)
    geo = random_geometry(B, S, V, D)
    q_out, k_out = geo_rope_qk(q, k, *geo, num_views=V, interleaved=interleaved)
    _check_qk("geo_rope_qk", q, k, geo, V, interleaved, q_out, k_out)


@pytest.mark.parametrize("interleaved", [True, False])
def test_single_tensor_parity(interleaved):
    B, S, H, D, V = 2, 9, 3, 80, 3
    x = _tokens(B, S, H, D, torch.float16)
    geo = random_geometry(B, S, V, D)
    out = geo_rope(x, *geo, num_views=V, interleaved=interleaved)
    ref = reference.geo_rope(*_f64(x, *geo), num_views=V, interleaved=interleaved)
    base = reference.geo_rope(x, *geo, num_views=V, interleaved=interleaved)
    assert_flash_close("geo_rope", out, ref, base)


@pytest.mark.parametrize("interleaved", [True, False])
def test_strided_inputs(interleaved):
    """q, k as slices of a packed (B, S, 3, H, D) qkv; a (B, H, S, D) transpose; a channel
    stride of 2; geometry and frequencies strided too. No input is modified."""
    B, S, H, D, V = 2, 9, 3, 32, 3
    qkv = torch.randn(B, S, 3, H, D, device=DEVICE)
    q, k = qkv[:, :, 0], qkv[:, :, 1]
    rays, pose, ray_freqs, pose_freqs = random_geometry(B, S, V, D)
    rays_s = torch.randn(B, S, 5, device=DEVICE)[..., 1:4].copy_(rays)
    pose_s = torch.randn(B, V, 16, device=DEVICE)[..., 2:14].copy_(pose)
    rf_s = torch.randn(2 * (D // 4), device=DEVICE)[::2].copy_(ray_freqs)
    pf_s = torch.randn(2 * (D // 4), device=DEVICE)[1::2].copy_(pose_freqs)
    geo = (rays_s, pose_s, rf_s, pf_s)
    assert not any(t.is_contiguous() for t in (q, k, *geo))
    snapshot = qkv.clone()
    q_out, k_out = geo_rope_qk(q, k, *geo, num_views=V, interleaved=interleaved)
    assert torch.equal(qkv, snapshot), "inputs were modified"
    _check_qk("qkv slices", q, k, geo, V, interleaved, q_out, k_out)

    k_t = torch.randn(B, H, S, D, device=DEVICE).transpose(1, 2)
    q_d = torch.randn(B, S, H, 2 * D, device=DEVICE)[..., ::2]
    q_out, k_out = geo_rope_qk(q_d, k_t, *geo, num_views=V, interleaved=interleaved)
    _check_qk("transposed k, channel stride 2 q", q_d, k_t, geo, V, interleaved, q_out, k_out)


def test_float64_geometry():
    B, S, H, D, V = 1, 9, 3, 32, 3
    q, k = _tokens(B, S, H, D, torch.float32), _tokens(B, S, H, D, torch.float32)
    geo = random_geometry(B, S, V, D, dtype=torch.float64)
    q_out, k_out = geo_rope_qk(q, k, *geo, num_views=V)
    _check_qk("float64 geometry", q, k, geo, V, True, q_out, k_out)


@pytest.mark.parametrize("interleaved", [True, False])
def test_inverse_undoes_forward(interleaved):
    """``geo_rope_forward(inverse=True)`` (used by backward and the attention kernel) is the
    inverse rotation: forward then inverse is the identity."""
    B, S, H, D, V = 1, 6, 3, 80, 2
    q, k = _tokens(B, S, H, D, torch.float32), _tokens(B, S, H, D, torch.float32)
    geo = random_geometry(B, S, V, D)
    q_rot, k_rot = geo_rope_forward(q, k, *geo, V, interleaved, False)
    q_back, k_back = geo_rope_forward(q_rot, k_rot, *geo, V, interleaved, True)
    assert_close("q round trip", q_back, q, atol=1e-5)
    assert_close("k round trip", k_back, k, atol=1e-5)
    q_only, none = geo_rope_forward(q, None, *geo, V, interleaved, False)
    assert none is None
    assert torch.equal(q_only, q_rot)


@pytest.mark.parametrize("out_dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("interleaved", [True, False], ids=["il", "half"])
def test_float32_sum_rotated_as_it_is_cast(interleaved, out_dtype):
    """``out_dtype``: a float32 tensor (a gradient summed in float32) rotated and stored in 16
    bits in one pass is the float32 rotation rounded once, element for element (to one
    bfloat16 ulp: the Triton interpreter truncates float32 to bfloat16, a GPU rounds to
    nearest)."""
    B, S, H, D, V = 2, 15, 3, 64, 3
    x = _tokens(B, S, H, D, torch.float32)
    geo = random_geometry(B, S, V, D)
    want, _ = geo_rope_forward(x, None, *geo, V, interleaved, True)
    got, _ = geo_rope_forward(x, None, *geo, V, interleaved, True, out_dtype=out_dtype)
    assert got.dtype == out_dtype and got.is_contiguous(), (got.dtype, got.stride())
    ulp = 2.0 ** -7 if out_dtype == torch.bfloat16 else 0.0
    assert_close("rotated and cast", got, want.to(out_dtype), atol=0, rtol=ulp)


GRAD_CASES = [
    (1, 9, 3, 32, 3, True, torch.float32),
    (2, 10, 3, 80, 5, False, torch.float32),
    (1, 7, 5, 128, 1, True, torch.float16),
    (1, 6, 3, 64, 3, False, torch.float16),
]


@pytest.mark.parametrize("B,S,H,D,V,interleaved,dtype", GRAD_CASES, ids=_ids(GRAD_CASES))
def test_qk_gradients(B, S, H, D, V, interleaved, dtype):
    q = _tokens(B, S, H, D, dtype).requires_grad_()
    k = _tokens(B, S, H, D, dtype).requires_grad_()
    geo = random_geometry(B, S, V, D)
    # Incoming gradients: one non-contiguous (a transpose), to check the backward's strides.
    g_q = _tokens(B, S, H, D, dtype)
    g_k = _tokens(B, H, S, D, dtype).transpose(1, 2)
    q_out, k_out = geo_rope_qk(q, k, *geo, num_views=V, interleaved=interleaved)
    dq, dk = torch.autograd.grad((q_out, k_out), (q, k), (g_q, g_k))

    q64, k64 = (t.detach().double().requires_grad_() for t in (q, k))
    r_q, r_k = reference.geo_rope_qk(q64, k64, *_f64(*geo), num_views=V, interleaved=interleaved)
    ref_dq, ref_dk = torch.autograd.grad((r_q, r_k), (q64, k64), (g_q.double(), g_k.double()))
    qb, kb = (t.detach().clone().requires_grad_() for t in (q, k))
    b_q, b_k = reference.geo_rope_qk(qb, kb, *geo, num_views=V, interleaved=interleaved)
    base_dq, base_dk = torch.autograd.grad((b_q, b_k), (qb, kb), (g_q, g_k))
    assert dq.dtype == dtype and dk.dtype == dtype
    assert_flash_close("dq", dq, ref_dq, base_dq, factor=3.0)
    assert_flash_close("dk", dk, ref_dk, base_dk, factor=3.0)


@pytest.mark.parametrize("used", ["q", "k"])
def test_gradient_of_one_output(used):
    """Only one of (q_rot, k_rot) in the loss: the other input gets no gradient at all."""
    B, S, H, D, V = 1, 6, 3, 32, 2
    q = _tokens(B, S, H, D, torch.float32).requires_grad_()
    k = _tokens(B, S, H, D, torch.float32).requires_grad_()
    geo = random_geometry(B, S, V, D)
    q_out, k_out = geo_rope_qk(q, k, *geo, num_views=V)
    g = _tokens(B, S, H, D, torch.float32)
    out, grad_in, other = (q_out, q, k) if used == "q" else (k_out, k, q)
    (out * g).sum().backward()
    assert other.grad is None, f"{'k' if used == 'q' else 'q'} got a gradient"
    x64 = grad_in.detach().double().requires_grad_()
    ref = reference.geo_rope(x64, *_f64(*geo), num_views=V)
    (ref * g.double()).sum().backward()
    assert_close(f"d{used}", grad_in.grad, x64.grad, atol=1e-5)


def test_single_tensor_gradient_and_double_backward():
    B, S, H, D, V = 1, 6, 3, 32, 3
    x = _tokens(B, S, H, D, torch.float32).requires_grad_()
    geo = random_geometry(B, S, V, D)
    g = _tokens(B, S, H, D, torch.float32).requires_grad_()
    (dx,) = torch.autograd.grad(geo_rope(x, *geo, num_views=V), x, g, create_graph=True)
    x64 = x.detach().double().requires_grad_()
    (ref_dx,) = torch.autograd.grad(reference.geo_rope(x64, *_f64(*geo), num_views=V), x64,
                                    g.detach().double())
    assert_close("dx", dx, ref_dx, atol=1e-5)
    # d(dx)/d(g) is the inverse rotation's transpose: the forward rotation again.
    h = _tokens(B, S, H, D, torch.float32)
    (dg,) = torch.autograd.grad(dx, g, h)
    ref_dg = reference.geo_rope(h.double(), *_f64(*geo), num_views=V)
    assert_close("double backward", dg, ref_dg, atol=1e-5)


@pytest.mark.parametrize("pair", [True, False], ids=["qk", "single"])
def test_backward_calls_the_launcher_unless_a_graph_is_recorded(pair):
    # Eagerly the backward skips the custom op's dispatch; with create_graph it runs the
    # (differentiable) custom op. Both give the same bits.
    B, S, H, D, V = 1, 6, 3, 32, 3
    inputs = [_tokens(B, S, H, D, torch.float32).requires_grad_() for _ in range(1 + pair)]
    grads = [_tokens(B, S, H, D, torch.float32) for _ in inputs]
    geo = random_geometry(B, S, V, D)
    op = geo_rope_qk if pair else geo_rope
    assert_backward_paths_agree(lambda: op(*inputs, *geo, num_views=V), inputs, grads,
                                ("dq", "dk"))


def _opcheck_args(B=1, S=6, H=3, D=32, V=3):
    q = _tokens(B, S, H, D, torch.float32).requires_grad_()
    k = _tokens(B, S, H, D, torch.float32).requires_grad_()
    return q, k, random_geometry(B, S, V, D), V


@pytest.mark.slow
@pytest.mark.parametrize("interleaved", [True, False])
def test_opcheck(interleaved):
    q, k, geo, V = _opcheck_args()
    torch.library.opcheck(torch.ops.paiworld.geo_rope_qk_triton.default,
                          (q, k, *geo, V, interleaved, False))
    torch.library.opcheck(torch.ops.paiworld.geo_rope_triton.default,
                          (q, *geo, V, interleaved, True))


def test_torch_compile_sees_an_opaque_op():
    q, k, geo, V = _opcheck_args()

    def f(q, k):
        q_rot, k_rot = geo_rope_qk(q, k, *geo, num_views=V)
        return (q_rot * k_rot).sum()

    compiled = torch.compile(f, backend="aot_eager", fullgraph=True)
    (dq, dk) = torch.autograd.grad(compiled(q, k), (q, k))
    (eq, ek) = torch.autograd.grad(f(q, k), (q, k))
    assert_close("compiled dq", dq, eq, atol=1e-6)
    assert_close("compiled dk", dk, ek, atol=1e-6)


@pytest.mark.parametrize("interleaved", [True, False])
def test_ops_dispatch_to_triton(interleaved):
    B, S, H, D, V = 1, 9, 3, 32, 3
    q, k = _tokens(B, S, H, D, torch.float16), _tokens(B, S, H, D, torch.float16)
    geo = random_geometry(B, S, V, D)
    q_out, k_out = ops.geo_rope_qk(q, k, *geo, num_views=V, interleaved=interleaved,
                                   backend="triton")
    q_dir, k_dir = torch.ops.paiworld.geo_rope_qk_triton(q, k, *geo, V, interleaved, False)
    assert torch.equal(q_out, q_dir) and torch.equal(k_out, k_dir)
    x_out = ops.geo_rope(q, *geo, num_views=V, interleaved=interleaved, backend="triton")
    assert torch.equal(x_out, q_dir)
    _check_qk("ops.geo_rope_qk", q, k, geo, V, interleaved, q_out, k_out)


def test_float64_tokens_rejected():
    B, S, H, D, V = 1, 3, 1, 32, 1
    q = _tokens(B, S, H, D, torch.float64)
    geo = random_geometry(B, S, V, D)
    with pytest.raises(TypeError, match=r"^q: .*float64"):
        ops.geo_rope_qk(q, q, *geo, num_views=V, backend="triton")
    with pytest.raises(TypeError, match=r"^x: .*float64"):
        ops.geo_rope(q, *geo, num_views=V, backend="triton")
    with pytest.raises(TypeError, match=r"^k\b.*float64"):
        ops.geo_rope_qk(q.float(), q, *geo, num_views=V, backend="triton")


@pytest.mark.parametrize("interleaved", [True, False])
def test_nan_propagates(interleaved):
    """A NaN token channel spoils its pair only; a NaN ray its token's ray half; a NaN pose
    component the pose half of its view's tokens. Everything else stays finite."""
    B, S, H, D, V = 1, 6, 2, 32, 2
    L, n = S // V, D // 4
    x = _tokens(B, S, H, D, torch.float32)
    rays, pose, ray_freqs, pose_freqs = random_geometry(B, S, V, D)
    x[0, 1, 1, 5] = float("nan")
    rays[0, 4, 0] = float("nan")
    pose[0, 0, 2] = float("nan")
    out = geo_rope(x, rays, pose, ray_freqs, pose_freqs, num_views=V,
                       interleaved=interleaved)
    expected = reference.geo_rope(x, rays, pose, ray_freqs, pose_freqs, num_views=V,
                                  interleaved=interleaved).isnan()
    assert torch.equal(out.isnan(), expected), "NaN pattern differs from the reference"
    partner = 4 if interleaved else 5 + n
    assert out[0, 1, 1, 5].isnan() and out[0, 1, 1, partner].isnan()
    ray_half = slice(0, 2 * n)
    pose_half = slice(2 * n, D)
    assert out[0, 4, :, ray_half].isnan().any()
    assert out[0, :L, :, pose_half].isnan().any()
    assert not out[0, L:, :, pose_half].isnan().any()


def test_empty_batch():
    q, k = _tokens(0, 6, 3, 32, torch.float16), _tokens(0, 6, 3, 32, torch.float16)
    geo = random_geometry(0, 6, 3, 32)
    q_out, k_out = geo_rope_qk(q, k, *geo, num_views=3)
    assert q_out.shape == q.shape and k_out.shape == k.shape


@pytest.mark.parametrize("B,S,D,V,strided,dtype", [
    (2, 15, 32, 3, False, torch.float32), (1, 37, 80, 1, True, torch.float32),
    (1, 130, 128, 5, False, torch.float64), (0, 6, 64, 3, False, torch.float32)],
    ids=["D32-V3", "D80-V1-strided", "D128-V5-f64-tail-program", "empty"])
def test_table_is_cos_and_sin_of_the_reference_angles(B, S, D, V, strided, dtype):
    """The table kernel (what the Gluon attention kernels read): cos and sin of the reference
    angles (``geo_rope_angles``) formed in float32, every entry written (poisoned outputs), any
    geometry strides and dtype, a tail program, no tokens."""
    rays, pose, rf, pf = random_geometry(B, S, V, D, dtype=dtype)
    if strided:
        rays = torch.cat([rays, rays], dim=-1)[..., ::2]
    poison_allocator(rays.device)
    cos, sin = geo_rope_table(rays, pose, rf, pf, V)
    angles = geo_rope_angles(rays, pose, rf, pf, V, torch.float32).double()
    for name, got, want in (("cos", cos, angles.cos()), ("sin", sin, angles.sin())):
        assert got.dtype == torch.float32 and got.is_contiguous(), (name, got.dtype)
        assert_close(name, got, want, atol=2e-6)


# ----------------------------------------------------------------------------------------------
# GPU: paper scale (B=2, S=3600 = 3 views of 30x40, H=40), poisoned allocator
# ----------------------------------------------------------------------------------------------
GPU_CASES = [
    (2, 3600, 40, 128, 3, True, torch.bfloat16),
    (2, 3600, 40, 128, 3, False, torch.bfloat16),
    (2, 3600, 40, 128, 3, True, torch.float16),
    (2, 3600, 40, 128, 3, False, torch.float32),
    (2, 3600, 40, 64, 3, True, torch.bfloat16),
    (2, 3600, 40, 64, 3, False, torch.float16),
    (2, 3600, 40, 256, 3, True, torch.float32),
    (2, 3600, 40, 256, 3, False, torch.bfloat16),
    (1, 3600, 40, 80, 5, True, torch.bfloat16),
    (3, 113, 7, 128, 1, False, torch.float16),
]


def _two_outputs_bytes(x):
    """A poisoned block big enough for the two (B, S, H, D) outputs allocated next."""
    return 2 * x.numel() * x.element_size() + (8 << 20)


@pytest.mark.gpu
@pytest.mark.parametrize("B,S,H,D,V,interleaved,dtype", GPU_CASES, ids=_ids(GPU_CASES))
def test_gpu_qk_parity(B, S, H, D, V, interleaved, dtype):
    device = torch.device("cuda")
    qkv = torch.randn(B, S, 3, H, D, device=device).to(dtype)
    q, k = qkv[:, :, 0], qkv[:, :, 1]
    geo = random_geometry(B, S, V, D, device=device)
    poison_allocator(device, _two_outputs_bytes(q))
    q_out, k_out = geo_rope_qk(q, k, *geo, num_views=V, interleaved=interleaved)
    _check_qk("gpu", q, k, geo, V, interleaved, q_out, k_out)


@pytest.mark.gpu
@pytest.mark.parametrize("interleaved", [True, False])
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32])
def test_gpu_gradients(interleaved, dtype):
    device = torch.device("cuda")
    B, S, H, D, V = 2, 3600, 40, 128, 3
    q = torch.randn(B, S, H, D, device=device).to(dtype).requires_grad_()
    k = torch.randn(B, S, H, D, device=device).to(dtype).requires_grad_()
    geo = random_geometry(B, S, V, D, device=device)
    g_q, g_k = (torch.randn(B, S, H, D, device=device).to(dtype) for _ in range(2))
    q_out, k_out = geo_rope_qk(q, k, *geo, num_views=V, interleaved=interleaved)
    poison_allocator(device, _two_outputs_bytes(q))
    dq, dk = torch.autograd.grad((q_out, k_out), (q, k), (g_q, g_k))
    # The backward is the inverse rotation: compare with the reference forward at -theta,
    # i.e. the reference autograd, in float64 and in the same dtype.
    q64, k64 = (t.detach().double().requires_grad_() for t in (q, k))
    r = reference.geo_rope_qk(q64, k64, *_f64(*geo), num_views=V, interleaved=interleaved)
    ref_dq, ref_dk = torch.autograd.grad(r, (q64, k64), (g_q.double(), g_k.double()))
    qb, kb = (t.detach().clone().requires_grad_() for t in (q, k))
    b = reference.geo_rope_qk(qb, kb, *geo, num_views=V, interleaved=interleaved)
    base_dq, base_dk = torch.autograd.grad(b, (qb, kb), (g_q, g_k))
    assert_flash_close("gpu dq", dq, ref_dq, base_dq, factor=3.0)
    assert_flash_close("gpu dk", dk, ref_dk, base_dk, factor=3.0)


@pytest.mark.gpu
def test_gpu_auto_backend_is_triton():
    device = torch.device("cuda")
    B, S, H, D, V = 1, 120, 4, 64, 3
    q = torch.randn(B, S, H, D, device=device, dtype=torch.bfloat16)
    geo = random_geometry(B, S, V, D, device=device)
    q_auto, _ = ops.geo_rope_qk(q, q, *geo, num_views=V)
    q_trit, _ = geo_rope_qk(q, q, *geo, num_views=V)
    assert torch.equal(q_auto, q_trit)


def test_default_frequencies_are_built_once_and_serve_a_later_backward():
    # Built under inference mode first, the cached defaults must still be savable for a later
    # training call's backward; every call gets the same values as geo_rope_frequencies.
    from paiworld.ops._validation import resolve_geometry

    B, S, H, D, V = 1, 6, 2, 32, 3
    rays, pose, _, _ = random_geometry(B, S, V, D)
    x = _tokens(B, S, H, D, torch.float32)
    with torch.inference_mode():
        geo_rope(x, rays, pose, num_views=V)
    first = resolve_geometry("x", x, rays, pose, None, None, V)[2:]
    assert all(a is b for a, b in zip(first, resolve_geometry("x", x, rays, pose, None, None,
                                                              V)[2:])), "rebuilt per call"
    for got, want in zip(first, geo_rope_frequencies(D, device=DEVICE)):
        assert torch.equal(got, want)
    x.requires_grad_()
    (dx,) = torch.autograd.grad(geo_rope(x, rays, pose, num_views=V).sum(), x)
    ref = x.detach().double().requires_grad_()
    (ref_dx,) = torch.autograd.grad(reference.geo_rope(
        ref, rays.double(), pose.double(),
        *(f.double() for f in geo_rope_frequencies(D, device=DEVICE)), num_views=V).sum(), ref)
    assert_close("dx", dx, ref_dx, atol=1e-5)
