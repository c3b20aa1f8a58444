"""``ops.rope`` / ``ops.rope_qk`` (rotary embedding from precomputed angles) on every backend
against the float64 reference, and the angle converters for Wan- and TransformerEngine-style
frequencies checked against those libraries' own rotation formulas.

On a machine without CUDA the triton backend runs through the interpreter on CPU tensors.
"""
from __future__ import annotations

import pytest
import torch

import paiworld
from paiworld import ops, reference
from tests.utils import (DEVICE, assert_backward_paths_agree, assert_close, assert_flash_close,
                         poison_allocator)

BACKENDS = [pytest.param(b, marks=pytest.mark.skipif(
    b not in ops.available_backends("rope_qk", DEVICE), reason=f"{b} unavailable on {DEVICE}"))
    for b in ("triton", "cpp")]

# (B, S, H, D, R, interleaved, dtype): odd S and H, partial rotary widths, D = 32 .. 256.
CASES = [
    (2, 9, 3, 32, 32, True, torch.float32),
    (1, 113, 1, 80, 32, False, torch.float16),
    (1, 7, 5, 128, 128, False, torch.float32),
    (2, 5, 3, 256, 64, True, torch.float16),
    (1, 6, 2, 12, 4, True, torch.bfloat16),
    (1, 6, 2, 80, 80, True, torch.float32),
]


def _ids(cases):
    return [f"B{c[0]}-S{c[1]}-H{c[2]}-D{c[3]}-R{c[4]}-{'il' if c[5] else 'half'}-"
            f"{str(c[6]).replace('torch.', '')}" for c in cases]


def _angles(B, S, R, dtype=torch.float32):
    return torch.randn(B, S, R // 2, device=DEVICE, dtype=dtype) * 3


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("B,S,H,D,R,interleaved,dtype", CASES, ids=_ids(CASES))
def test_parity_and_gradients(backend, B, S, H, D, R, interleaved, dtype):
    if backend == "triton" and DEVICE == "cpu" and dtype == torch.bfloat16:
        pytest.skip("the Triton interpreter's float32 -> bfloat16 casts truncate (a GPU test)")
    q, k = (torch.randn(B, S, H, D, device=DEVICE).to(dtype).requires_grad_() for _ in range(2))
    angles = _angles(1, S, R).requires_grad_()
    kw = dict(interleaved=interleaved, rotary_dim=R)
    poison_allocator(DEVICE)
    outs = ops.rope_qk(q, k, angles, backend=backend, **kw)
    g = [torch.randn(B, S, H, D, device=DEVICE).to(dtype) for _ in range(2)]
    grads = torch.autograd.grad(outs, (q, k, angles), g)

    def run(dt):
        leaves = [t.detach().to(dt).requires_grad_() for t in (q, k, angles)]
        r = reference.rope_qk(*leaves[:2], leaves[2].expand(B, -1, -1), **kw)
        return r, torch.autograd.grad(r, leaves, [t.to(r[0].dtype) for t in g])
    ref, ref_grads = run(torch.float64)
    base, base_grads = run(dtype)
    base_grads = (*base_grads[:2], base_grads[2].to(torch.float32))
    for name, o, r, b in zip(("q_rot", "k_rot"), outs, ref, base):
        assert o.dtype == dtype and o.is_contiguous()
        assert_flash_close(name, o, r, b)
    for name, o, r, b in zip(("dq", "dk", "d angles"), grads, ref_grads, base_grads):
        assert_flash_close(name, o, r, b, factor=3.0, atol=1e-4)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("interleaved", [True, False])
def test_pass_through_channels_keep_their_bits_and_nan_stays_in_its_pair(backend, interleaved):
    B, S, H, D, R = 1, 4, 2, 16, 8
    x = torch.randn(B, S, H, D, device=DEVICE)
    x[0, 1, 1, 12] = float("nan")   # a pass-through channel
    x[0, 2, 0, 3] = float("nan")    # a rotated channel
    out = ops.rope(x, _angles(B, S, R), interleaved=interleaved, rotary_dim=R, backend=backend)
    assert torch.equal(out[..., R:].nan_to_num(7.0), x[..., R:].nan_to_num(7.0))
    partner = 2 if interleaved else 3 + R // 2
    expected = torch.zeros_like(out, dtype=torch.bool)
    expected[0, 1, 1, 12] = expected[0, 2, 0, 3] = expected[0, 2, 0, partner] = True
    assert torch.equal(out.isnan(), expected), "NaN spread beyond (or vanished from) its pair"


@pytest.mark.parametrize("backend", BACKENDS)
def test_strided_inputs_and_one_output(backend):
    """q, k slices of a packed (B, S, 3, H, D) qkv; per-sample angles as a transpose; only
    q_rot used: k gets no gradient."""
    B, S, H, D = 2, 7, 3, 32
    qkv = torch.randn(B, S, 3, H, D, device=DEVICE, requires_grad=True)
    q, k = qkv[:, :, 0], qkv[:, :, 1]
    angles = torch.randn(B, D // 2, S, device=DEVICE).transpose(1, 2)
    q_rot, _ = ops.rope_qk(q, k, angles, backend=backend)
    assert_close("q_rot", q_rot, reference.rope(q.double(), angles.double()), atol=1e-5)
    (dqkv,) = torch.autograd.grad(q_rot.sum(), qkv)
    assert not dqkv[:, :, 1:].any(), "k and v slices got gradient"


@pytest.mark.parametrize("pair", [True, False], ids=["qk", "single"])
def test_triton_backward_calls_the_launcher_unless_a_graph_is_recorded(pair):
    # Eagerly the backward skips the custom op's dispatch; with create_graph it runs the
    # (differentiable) custom op. Both give the same bits.
    if "triton" not in ops.available_backends("rope_qk", DEVICE):
        pytest.skip(f"triton unavailable on {DEVICE}")
    inputs = [torch.randn(1, 6, 3, 32, device=DEVICE, requires_grad=True) for _ in range(1 + pair)]
    grads = [torch.randn_like(x) for x in inputs]
    angles = _angles(1, 6, 24)
    op = ops.rope_qk if pair else ops.rope
    assert_backward_paths_agree(lambda: op(*inputs, angles, rotary_dim=24, backend="triton"),
                                inputs, grads, ("dq", "dk"))


@pytest.mark.parametrize("backend", [pytest.param("reference"), *BACKENDS])
def test_bad_inputs_name_the_argument(backend):
    x = torch.randn(1, 4, 2, 8, device=DEVICE)
    a = _angles(1, 4, 8)
    for call, err, match in (
        (lambda: ops.rope(x, a[..., :3], backend=backend), ValueError, "angles must have shape"),
        (lambda: ops.rope(x, a, rotary_dim=6, backend=backend), ValueError, "angles"),
        (lambda: ops.rope(x, a, rotary_dim=10, backend=backend), ValueError, "rotary_dim"),
        (lambda: ops.rope(x, a, rotary_dim=3, backend=backend), ValueError, "rotary_dim"),
        (lambda: ops.rope(x, a.half(), backend=backend), TypeError, "angles"),
        (lambda: ops.rope(x, a, interleaved=1, backend=backend), TypeError, "interleaved"),
        (lambda: ops.rope_qk(x, x[..., :4], a, backend=backend), ValueError, "k must have"),
        (lambda: ops.rope(x[..., :7], a, backend=backend), ValueError, "rotary_dim"),
    ):
        with pytest.raises(err, match=match):
            call()


def test_empty_shapes():
    x = torch.randn(0, 4, 2, 8, device=DEVICE)
    assert ops.rope(x, _angles(1, 4, 8), backend="reference").shape == x.shape


def test_wan_style_complex_frequencies():
    """Wan rotates ``view_as_complex(x.reshape(..., -1, 2)) * freqs`` (interleaved pairs)."""
    S, H, D = 6, 2, 16
    angles = torch.randn(S, D // 2, dtype=torch.float64)
    freqs = torch.polar(torch.ones_like(angles), angles).unsqueeze(1)          # (S, 1, D/2)
    x = torch.randn(1, S, H, D, dtype=torch.float64)
    wan = torch.view_as_real(torch.view_as_complex(x.reshape(1, S, H, D // 2, 2))
                             * freqs).flatten(3)
    got = ops.rope(x, paiworld.rope_angles_from_complex(freqs), backend="reference")
    assert_close("wan", got, wan, atol=1e-12)
    with pytest.raises(TypeError, match="freqs_cis must be a complex"):
        paiworld.rope_angles_from_complex(angles)


@pytest.mark.parametrize("interleaved", [False, True])
def test_transformer_engine_style_freqs(interleaved):
    """TE rotates ``x cos(emb) + rotate(x) sin(emb)`` with ``emb`` holding each angle twice."""
    S, H, D, R = 6, 2, 16, 8
    a = torch.randn(S, R // 2, dtype=torch.float64)
    if interleaved:
        emb = a.repeat_interleave(2, dim=-1)
    else:
        emb = torch.cat([a, a], dim=-1)
    freqs = emb.reshape(S, 1, 1, R)
    x = torch.randn(1, S, H, D, dtype=torch.float64)
    xr, rest = x[..., :R], x[..., R:]
    if interleaved:
        rotated = torch.stack([-xr[..., 1::2], xr[..., 0::2]], dim=-1).flatten(-2)
    else:
        rotated = torch.cat([-xr[..., R // 2:], xr[..., :R // 2]], dim=-1)
    e = freqs.reshape(1, S, 1, R)
    te = torch.cat([xr * e.cos() + rotated * e.sin(), rest], dim=-1)
    angles = paiworld.rope_angles_from_freqs(freqs, interleaved=interleaved)
    got = ops.rope(x, angles, interleaved=interleaved, rotary_dim=R, backend="reference")
    assert_close("te", got, te, atol=1e-12)
    with pytest.raises(ValueError, match="two copies differ"):
        paiworld.rope_angles_from_freqs(torch.randn(S, 1, 1, R, dtype=torch.float64),
                                        interleaved=interleaved)
