"""``ops.qk_norm_rope`` (per-head RMSNorm, then rotary embedding from angles or from Geo-RoPE
geometry) on every backend against the float64 reference: outputs, the gradients of q, k and
both weights, GQA head counts, packed (strided) q and k, poisoned outputs, NaN, empty shapes,
``torch.compile``, deterministic weight gradients and clear errors.

On a machine without CUDA the triton backend runs through the interpreter on CPU tensors.
"""
from __future__ import annotations

import pytest
import torch

from paiworld import ops, reference
from paiworld.reference.qk_norm_rope import rms_norm_heads
from tests.utils import (DEVICE, assert_backward_paths_agree, assert_close,
                         assert_flash_close, poison_allocator, random_geometry)

BACKENDS = [pytest.param(b, marks=pytest.mark.skipif(
    b not in ops.available_backends("qk_norm_rope", DEVICE),
    reason=f"{b} unavailable on {DEVICE}")) for b in ("triton", "cpp")]

# (B, S, H, H_k, D, rotation, interleaved, dtype, packed): odd S and head counts, GQA,
# D = 10 .. 256 (powers of two and not), both rotations and layouts, q/k sliced from a packed
# qkv tensor.
CASES = [
    pytest.param(2, 9, 3, 3, 32, "angles", True, torch.float32, False, id="D32-angles-il"),
    pytest.param(1, 113, 2, 1, 80, "geo", False, torch.float16, True,
                 id="S113-D80-geo-half-mqa-packed", marks=pytest.mark.slow),
    pytest.param(1, 7, 5, 5, 128, "angles", False, torch.float32, True,
                 id="D128-angles-half-packed"),
    pytest.param(2, 5, 4, 2, 256, "geo", True, torch.float16, False, id="D256-geo-il-gqa2",
                 marks=pytest.mark.slow),
    pytest.param(1, 6, 4, 2, 12, "geo", False, torch.float32, False, id="D12-geo-half"),
    pytest.param(1, 6, 2, 2, 10, "angles", True, torch.float32, False, id="D10-angles-il"),
    pytest.param(2, 30, 8, 1, 64, "angles", False, torch.bfloat16, False,
                 id="D64-angles-half-bf16-mqa8"),
]


def _rotation(B, S, D, kind):
    if kind == "angles":
        return dict(angles=torch.randn(1, S, D // 2, device=DEVICE) * 3)
    V = 3 if S % 3 == 0 else 1
    rays, pose, ray_freqs, pose_freqs = random_geometry(B, S, V, D)
    return dict(rays=rays[:1], pose=pose, ray_freqs=ray_freqs, pose_freqs=pose_freqs,
                num_views=V)


def _tokens(B, S, H, H_k, D, dtype, packed):
    if packed:  # (B, S, H + 2 H_k, D) like a fused qkv projection: q, k are strided slices
        qkv = torch.randn(B, S, H + 2 * H_k, D, device=DEVICE).to(dtype)
        q, k = qkv[:, :, :H], qkv[:, :, H:H + H_k]
        return q.detach().requires_grad_(), k.detach().requires_grad_()
    return (torch.randn(B, S, h, D, device=DEVICE).to(dtype).requires_grad_()
            for h in (H, H_k))


def _reference(q, k, wq, wk, rotation, interleaved, dtype, grads):
    leaves = [t.detach().to(dtype).requires_grad_() for t in (q, k, wq, wk)]
    B = q.shape[0]  # the reference takes full batches; ops broadcasts a batch of 1
    rotation = {name: v.expand(B, -1, -1) if name in ("angles", "rays", "pose") else v
                for name, v in rotation.items()}
    out = reference.qk_norm_rope(*leaves, interleaved=interleaved, **rotation)
    return out, torch.autograd.grad(out, leaves, [g.to(out[0].dtype) for g in grads])


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("B,S,H,H_k,D,kind,interleaved,dtype,packed", CASES)
def test_parity_and_gradients(backend, B, S, H, H_k, D, kind, interleaved, dtype, packed):
    if backend == "triton" and DEVICE == "cpu" and dtype == torch.bfloat16:
        pytest.skip("the Triton interpreter's float32 -> bfloat16 casts truncate (a GPU test)")
    q, k = _tokens(B, S, H, H_k, D, dtype, packed)
    wq = torch.randn(D, device=DEVICE).requires_grad_()
    # k's weight a strided view when q and k are packed (a weight slice of a larger table).
    wk = (torch.randn(2 * D, device=DEVICE)[::2] if packed
          else torch.randn(D, device=DEVICE)).requires_grad_()
    rotation = _rotation(B, S, D, kind)
    poison_allocator(DEVICE)
    out = ops.qk_norm_rope(q, k, wq, wk, interleaved=interleaved, backend=backend, **rotation)
    g = [torch.randn(o.shape, device=DEVICE).to(dtype) for o in out]
    grads = torch.autograd.grad(out, (q, k, wq, wk), g)
    ref, ref_grads = _reference(q, k, wq, wk, rotation, interleaved, torch.float64, g)
    base, base_grads = _reference(q, k, wq, wk, rotation, interleaved, dtype, g)
    for name, o, r, b in zip(("q_out", "k_out"), out, ref, base):
        assert o.dtype == dtype and o.is_contiguous(), (name, o.dtype, o.stride())
        assert_flash_close(name, o, r, b)
    for name, o, r, b in zip(("dq", "dk", "dq_weight", "dk_weight"), grads, ref_grads,
                             base_grads):
        assert_flash_close(name, o, r, b.float(), factor=3.0, atol=1e-4)


@pytest.mark.gpu
@pytest.mark.parametrize("kind,interleaved", [("angles", True), ("angles", False),
                                              ("geo", True), ("geo", False)])
def test_gpu_training_shape_bf16(kind, interleaved):
    """bf16 at a training shape (S 3600, H 40, D 128; GQA k of 8 heads) on the triton
    backend, by flash-attn's rule against the float64 reference."""
    test_parity_and_gradients("triton", 2, 3600, 40, 8, 128, kind, interleaved, torch.bfloat16,
                              True)


def test_reference_is_rms_norm_then_the_rotation():
    """The definition in float64: RMSNorm of each head (times its weight), then
    ``reference.rope`` (angles) or ``reference.geo_rope`` (geometry)."""
    B, S, H, D = 2, 6, 3, 16
    q, k = (torch.randn(B, S, H, D, dtype=torch.float64) for _ in range(2))
    wq, wk = (torch.randn(D, dtype=torch.float64) for _ in range(2))
    angles = torch.randn(B, S, D // 2, dtype=torch.float64)
    for interleaved in (True, False):
        got = reference.qk_norm_rope(q, k, wq, wk, eps=1e-3, angles=angles,
                                     interleaved=interleaved)
        for name, o, x, w in (("q", got[0], q, wq), ("k", got[1], k, wk)):
            expect = reference.rope(rms_norm_heads(x, w, 1e-3), angles, interleaved=interleaved)
            assert_close(f"{name} angles", o, expect, atol=1e-12)
        rays, pose, rf, pf = random_geometry(B, S, 2, D, dtype=torch.float64, device="cpu")
        got = reference.qk_norm_rope(q, k, wq, wk, rays=rays, pose=pose, ray_freqs=rf,
                                     pose_freqs=pf, num_views=2, interleaved=interleaved)
        expect = reference.geo_rope(rms_norm_heads(q, wq, 1e-6), rays, pose, rf, pf,
                                    num_views=2, interleaved=interleaved)
        assert_close("q geo", got[0], expect, atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_weight_gradients_are_deterministic(backend):
    B, S, H, D = 2, 40, 2, 32  # several programs (blocks) contribute to each weight gradient
    q, k = (torch.randn(B, S, H, D, device=DEVICE, requires_grad=True) for _ in range(2))
    wq, wk = (torch.randn(D, device=DEVICE, requires_grad=True) for _ in range(2))
    angles = torch.randn(B, S, D // 2, device=DEVICE)
    g = [torch.randn(B, S, H, D, device=DEVICE) for _ in range(2)]

    def grads():
        out = ops.qk_norm_rope(q, k, wq, wk, angles=angles, backend=backend)
        return torch.autograd.grad(out, (wq, wk), g)
    first, second = grads(), grads()
    assert all(torch.equal(a, b) for a, b in zip(first, second)), "weight gradients differ"


def test_triton_backward_calls_the_launcher_unless_a_graph_is_recorded():
    # Eagerly the backward skips its custom op's dispatch; with create_graph it runs the
    # custom op (as under torch.compile). Both give the same bits.
    if "triton" not in ops.available_backends("qk_norm_rope", DEVICE):
        pytest.skip(f"triton unavailable on {DEVICE}")
    q, k = (torch.randn(1, 6, 2, 32, device=DEVICE, requires_grad=True) for _ in range(2))
    wq, wk = (torch.randn(32, device=DEVICE, requires_grad=True) for _ in range(2))
    g = [torch.randn_like(q) for _ in range(2)]
    rotation = _rotation(1, 6, 32, "geo")
    assert_backward_paths_agree(
        lambda: ops.qk_norm_rope(q, k, wq, wk, **rotation, backend="triton"), (q, k, wq, wk), g,
        ("dq", "dk", "dq_weight", "dk_weight"))


@pytest.mark.parametrize("backend", [*BACKENDS, "reference"])
def test_nan_stays_in_its_head(backend):
    """A NaN channel poisons its own head of its own token (the norm mixes the head's
    channels), nothing else."""
    B, S, H, D = 1, 4, 3, 16
    q, k = torch.randn(B, S, H, D, device=DEVICE), torch.randn(B, S, H, D, device=DEVICE)
    q[0, 1, 2, 5] = float("nan")
    w = torch.ones(D, device=DEVICE)
    out_q, out_k = ops.qk_norm_rope(q, k, w, w, angles=torch.randn(B, S, D // 2, device=DEVICE),
                                    backend=backend)
    expected = torch.zeros_like(out_q, dtype=torch.bool)
    expected[0, 1, 2] = True
    assert torch.equal(out_q.isnan(), expected), "NaN spread beyond (or vanished from) its head"
    assert not out_k.isnan().any()


@pytest.mark.parametrize("backend", [*BACKENDS, "reference"])
@pytest.mark.parametrize("B,S,H", [(0, 5, 2), (2, 0, 2), (1, 3, 0)], ids=["B0", "S0", "H0"])
def test_empty_shapes(backend, B, S, H):
    D = 8
    q = torch.randn(B, S, H, D, device=DEVICE, requires_grad=True)
    k = torch.randn(B, S, H, D, device=DEVICE, requires_grad=True)
    wq, wk = (torch.randn(D, device=DEVICE, requires_grad=True) for _ in range(2))
    out = ops.qk_norm_rope(q, k, wq, wk, angles=torch.randn(B, S, D // 2, device=DEVICE),
                           backend=backend)
    assert [tuple(o.shape) for o in out] == [(B, S, H, D)] * 2
    grads = torch.autograd.grad([o.sum() for o in out], (q, k, wq, wk), allow_unused=True)
    for name, gr in zip(("dq", "dk", "dq_weight", "dk_weight"), grads):
        assert gr is None or not gr.any(), f"{name} of an empty input must be zero"


@pytest.mark.slow
@pytest.mark.parametrize("backend", [*BACKENDS, "reference"])
def test_compiles_without_graph_breaks(backend):
    B, S, H, D = 1, 6, 2, 16
    q, k = (torch.randn(B, S, H, D, device=DEVICE, requires_grad=True) for _ in range(2))
    w = torch.randn(D, device=DEVICE, requires_grad=True)
    rays, pose, rf, pf = random_geometry(B, S, 2, D)

    def f(q, k, w):
        return ops.qk_norm_rope(q, k, w, w, rays=rays, pose=pose, ray_freqs=rf, pose_freqs=pf,
                                num_views=2, backend=backend)
    compiled = torch.compile(f, backend="aot_eager", fullgraph=True)
    for name, a, b in zip(("q_out", "k_out"), compiled(q, k, w), f(q, k, w)):
        assert_close(name, a, b, atol=1e-6)


def _bad(**over):
    B, S, H, D = 1, 6, 2, 16
    kw = dict(q=torch.randn(B, S, H, D), k=torch.randn(B, S, H, D), q_weight=torch.ones(D),
              k_weight=torch.ones(D), angles=torch.randn(B, S, D // 2))
    kw.update(over)
    return kw


@pytest.mark.parametrize("kwargs,error,match", [
    pytest.param(_bad(angles=None), ValueError, "exactly one rotation.*neither", id="no-rotation"),
    pytest.param(_bad(rays=torch.randn(1, 6, 3), pose=torch.randn(1, 2, 12), num_views=2),
                 ValueError, "exactly one rotation.*both", id="both-rotations"),
    pytest.param(_bad(num_views=2), ValueError, "num_views is for the geometry",
                 id="num-views-with-angles"),
    pytest.param(_bad(angles=None, rays=torch.randn(1, 6, 3), pose=torch.randn(1, 2, 12)),
                 ValueError, "num_views is needed", id="geometry-without-views"),
    pytest.param(_bad(q=torch.randn(1, 6, 2, 10), k=torch.randn(1, 6, 2, 10),
                      q_weight=torch.ones(10), k_weight=torch.ones(10), angles=None,
                      rays=torch.randn(1, 6, 3), pose=torch.randn(1, 2, 12), num_views=2),
                 ValueError, "multiple of 4 for Geo-RoPE", id="geo-D10"),
    pytest.param(_bad(q=torch.randn(1, 6, 2, 15)), ValueError, "must be even", id="odd-D"),
    pytest.param(_bad(k=torch.randn(1, 5, 2, 16)), ValueError, "^k must have shape",
                 id="k-shape"),
    pytest.param(_bad(k=torch.randn(1, 6, 2, 16, dtype=torch.float64)), TypeError,
                 "^k must have q's dtype", id="k-dtype"),
    pytest.param(_bad(q_weight=torch.ones(8)), ValueError, r"^q_weight must have shape \(D,\)",
                 id="weight-shape"),
    pytest.param(_bad(k_weight=torch.ones(16, dtype=torch.int64)), TypeError,
                 "^k_weight must have dtype", id="weight-dtype"),
    pytest.param(_bad(eps=-1.0), ValueError, "^eps must be a finite number >= 0",
                 id="eps-negative"),
    pytest.param(_bad(eps=True), TypeError, "^eps must be a float", id="eps-bool"),
    pytest.param(_bad(angles=torch.randn(1, 6, 4)), ValueError, "^angles must have shape",
                 id="angles-shape"),
    pytest.param(_bad(interleaved=1), TypeError, "^interleaved must be a bool",
                 id="interleaved-int"),
    pytest.param(_bad(backend="flash"), ValueError, "^backend must be one of",
                 id="unknown-backend"),
])
def test_bad_input_is_a_clear_error(kwargs, error, match):
    with pytest.raises(error, match=match):
        ops.qk_norm_rope(**kwargs)


@pytest.mark.parametrize("backend", BACKENDS)
def test_angle_gradients_ask_for_the_reference(backend):
    B, S, H, D = 1, 4, 2, 8
    q, k = (torch.randn(B, S, H, D, device=DEVICE) for _ in range(2))
    w = torch.ones(D, device=DEVICE)
    angles = torch.randn(B, S, D // 2, device=DEVICE, requires_grad=True)
    with pytest.raises(ValueError, match="backend='reference' for their gradients"):
        ops.qk_norm_rope(q, k, w, w, angles=angles, backend=backend)
    with torch.no_grad():
        ops.qk_norm_rope(q, k, w, w, angles=angles, backend=backend)  # nothing to differentiate


# Compiles the backward at the benchmark shape with the register cap the tune tool tries and
# without, and prints one `` regs `` line each (``tests.utils.sm90_compile_lines``).
_COMPILE = """
import os, torch
from benchmarks.ptxas_report import compile_only, ptxas_usage
from paiworld import geo_rope_frequencies
from paiworld.kernels.qk_norm_rope.launch import qk_norm_rope_backward
from paiworld.kernels.qk_norm_rope.tiles import QkNormRopeTiles
B, S, H, D, V = 8, 3600, 40, 128, 3
q, w = torch.empty(B, S, H, D, dtype=torch.bfloat16), torch.empty(D)
geometry = (torch.empty(B, S, 3), torch.empty(B, V, 12), *geo_rope_frequencies(D), V)
caps = [None, 80][int(os.environ["COMPILE_SHARD"])::int(os.environ["COMPILE_SHARDS"])]
for cap in caps:
    compiled = []
    with compile_only(compiled):
        qk_norm_rope_backward(q, q, q, q, w, w, 1e-6, None, geometry, True,
                              QkNormRopeTiles(2, 8, 4, max_registers=cap))
    regs, spills = ptxas_usage(compiled[0][2].asm["ptx"])
    print(f"cap {cap} regs {regs} spill {spills}")
"""


@pytest.mark.slow
def test_backward_register_cap_reaches_ptxas(tmp_path):
    """``QkNormRopeTiles.max_registers`` reaches ptxas (sm_90, the stand-in driver of
    ``benchmarks.ptxas_report``; nothing runs): the capped backward uses at most 80
    registers, fewer than without the cap, and spills nothing."""
    from tests.utils import sm90_compile_lines

    lines = dict(line.split(" regs ") for line in sm90_compile_lines(_COMPILE, tmp_path, 2))
    regs = {cap: int(rest.split()[0]) for cap, rest in lines.items()}
    assert regs["cap 80"] <= 80 < regs["cap None"], lines
    assert lines["cap 80"].endswith("spill 0"), lines
