"""Seeded fuzzing in the OpInfo spirit: random small shapes (sizes 0 and 1 included), layouts
(transposed, sliced, expanded), dtypes and backends of every public op, each checked against
the float64 reference (flash-attn's rule, output and gradients; the base for attention is
unfused attention in the tokens' dtype) or required to raise a ValueError, TypeError or
BackendUnavailableError, with a message. On a CUDA machine the tensors are CUDA tensors. The
case list is fixed by the seeds, so a failure names its case and reproduces; shapes stay small
so the whole file runs in well under a minute on two cores.
"""
from __future__ import annotations

import random

import pytest
import torch

from paiworld import ops, reference
from paiworld.errors import BackendUnavailableError
from tests.utils import DEVICE, assert_flash_close, random_geometry

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

OPS = ("geo_rope", "geo_rope_qk", "cross_view_attention", "relation_loss", "rope", "rope_qk")
BACKENDS = {"geo_rope": ("reference", "cpp", "triton"),
            "geo_rope_qk": ("reference", "cpp", "triton"),
            "rope": ("reference", "cpp", "triton"),
            "rope_qk": ("reference", "cpp", "triton"),
            "cross_view_attention": ("reference", "cpp", "sdpa", "triton"),
            "relation_loss": ("reference", "cpp", "triton")}
DTYPES = (torch.float32, torch.float16, torch.bfloat16, torch.float64)
LAYOUTS = ("contiguous", "transposed", "sliced", "expanded")
EXPECTED_ERRORS = (ValueError, TypeError, BackendUnavailableError)
N_CASES = 192


def _layout(shape, layout, dtype, rng_torch):
    """A tensor of ``shape`` stored as ``layout``: dims 1 and 2 swapped in memory, every other
    element of a twice-wide last dim, or broadcast (stride 0) over dim 0."""
    if layout == "transposed":
        swapped = (shape[0], shape[2], shape[1], *shape[3:])
        return torch.randn(swapped, generator=rng_torch).to(DEVICE, dtype).transpose(1, 2)
    if layout == "sliced":
        wide = torch.randn(*shape[:-1], 2 * shape[-1], generator=rng_torch)
        return wide.to(DEVICE, dtype)[..., ::2]
    if layout == "expanded":
        return torch.randn(1, *shape[1:], generator=rng_torch).to(DEVICE, dtype).expand(shape)
    return torch.randn(shape, generator=rng_torch).to(DEVICE, dtype)


def _case(seed: int) -> dict:
    rng = random.Random(seed)
    op = OPS[seed % len(OPS)]
    backend = rng.choice(BACKENDS[op])
    # The Triton interpreter's bfloat16 is not the GPU's (tl.dot is wrong, and float32 ->
    # bfloat16 casts truncate instead of rounding, doubling the rounding error), so the
    # triton backend draws no bfloat16 there; its bfloat16 parity is a GPU test.
    interpreted = backend == "triton" and DEVICE == "cpu"
    dtypes = [d for d in DTYPES if not (interpreted and d == torch.bfloat16)]
    return dict(op=op, backend=backend, dtype=rng.choice(dtypes),
                layout=rng.choice(LAYOUTS), B=rng.choice((0, 1, 2)), V=rng.choice((1, 2, 3)),
                L=rng.choice((1, 2, 5)), H=rng.choice((1, 3)), D=rng.choice((4, 8, 12, 32)),
                M=rng.choice((1, 3, 17)), C1=rng.choice((1, 4, 9)), C2=rng.choice((1, 5)),
                K=rng.choice((1, 4)), geometry_grad=rng.random() < 0.3)


def _case_id(seed: int) -> str:
    c = _case(seed)
    dims = (f"G{c['B']}-M{c['M']}-C{c['C1']}x{c['C2']}-K{c['K']}" if c["op"] == "relation_loss"
            else f"B{c['B']}-V{c['V']}-L{c['L']}-H{c['H']}-D{c['D']}")
    return (f"{seed}-{c['op']}-{c['backend']}-{str(c['dtype'])[6:]}-{c['layout']}-{dims}"
            + ("-geograd" if c["geometry_grad"] else ""))


def _grads(outputs, inputs, seed):
    """Gradients of a fixed random projection of ``outputs`` to the ``inputs`` needing them."""
    g = torch.Generator().manual_seed(seed)
    loss = sum((o.double() * torch.randn(o.shape, generator=g, dtype=torch.float64)
                .to(o.device)).sum() for o in outputs)
    wanted = [t for t in inputs if t.requires_grad]
    return torch.autograd.grad(loss, wanted, allow_unused=True)


def _token_call(c, rng_torch):
    """``(fn(backend, tensors, geometry), tensors, geometry)`` of a Geo-RoPE or attention case."""
    B, V, L, H, D = c["B"], c["V"], c["L"], c["H"], c["D"]
    n = {"geo_rope": 1, "geo_rope_qk": 2, "cross_view_attention": 3, "rope": 1,
         "rope_qk": 2}[c["op"]]
    tensors = [_layout((B, V * L, H, D), c["layout"], c["dtype"], rng_torch) for _ in range(n)]
    if c["op"] in ("rope", "rope_qk"):
        R = D // 2 if c["geometry_grad"] else D     # a partial rotary width in some cases
        angles = torch.randn(1 if c["V"] == 2 else B, V * L, R // 2, generator=rng_torch)

        def rotate(backend, ts, geo):
            out = getattr(ops, c["op"])(*ts, geo[0], rotary_dim=R, interleaved=c["L"] != 2,
                                        backend=backend)
            return out if isinstance(out, tuple) else (out,)
        return rotate, tensors, [angles.to(DEVICE)]
    rays, pose, rf, pf = random_geometry(B, V * L, V, D)

    def fn(backend, ts, geo):
        if c["op"] == "cross_view_attention":
            return (ops.cross_view_attention(*ts, num_views=V, rays=geo[0], pose=geo[1],
                                             ray_freqs=geo[2], pose_freqs=geo[3],
                                             backend=backend),)
        out = getattr(ops, c["op"])(*ts, *geo, num_views=V, backend=backend)
        return out if isinstance(out, tuple) else (out,)
    return fn, tensors, [rays, pose, rf, pf]


def _relation_call(c, rng_torch):
    G, M = c["B"], c["M"]
    f = _layout((G, M, c["C1"]), c["layout"], c["dtype"], rng_torch)
    t = _layout((G, M, c["C2"]), c["layout"], c["dtype"], rng_torch)
    anchors = torch.randint(0, M, (G, c["K"]), generator=rng_torch).to(DEVICE)

    def fn(backend, ts, _geo):
        return (ops.relation_loss(ts[0], t.to(ts[0].dtype), anchors, backend=backend),)
    return fn, [f], []


def _same_dtype_attention(_backend, ts, geo):
    """PyTorch's attention in the tokens' dtype, no upcast (flash-attn's ``upcast=False``
    baseline): the error an unfused same-dtype implementation makes."""
    q, k, v = ts
    num_views = geo[1].shape[1]
    q, k = reference.geo_rope_qk(q, k, *geo, num_views=num_views)
    scores = torch.einsum("bshd,bthd->bhst", q, k) * q.shape[-1] ** -0.5
    return (torch.einsum("bhst,bthd->bshd", scores.softmax(dim=-1), v),)


def _leaves(tensors, dtype=None, grad=True):
    return [x.detach().to(dtype or x.dtype).requires_grad_(grad) for x in tensors]


@pytest.mark.parametrize("seed", range(N_CASES), ids=[_case_id(s) for s in range(N_CASES)])
def test_fuzz(seed):
    c = _case(seed)
    if c["backend"] not in ops.available_backends(c["op"], DEVICE):
        pytest.skip(f"{c['backend']} unavailable for {DEVICE} tensors here")
    rng_torch = torch.Generator().manual_seed(seed)
    fn, tensors, geo = (_relation_call if c["op"] == "relation_loss" else _token_call)(c, rng_torch)
    inputs = _leaves(tensors)
    geo_in = _leaves(geo, grad=c["geometry_grad"])
    try:
        outs = fn(c["backend"], inputs, geo_in)
        grads = _grads(outs, inputs + geo_in, seed)
    except EXPECTED_ERRORS as err:
        assert str(err), "an error without a message"
        return
    ref_in, ref_geo = _leaves(tensors, torch.float64), _leaves(geo, torch.float64,
                                                                c["geometry_grad"])
    ref_outs = fn("reference", ref_in, ref_geo)
    ref_grads = _grads(ref_outs, ref_in + ref_geo, seed)
    base_in, base_geo = _leaves(tensors), _leaves(geo, grad=c["geometry_grad"])
    base_fn = _same_dtype_attention if c["op"] == "cross_view_attention" else fn
    base_outs = base_fn("reference", base_in, base_geo)
    base_grads = _grads(base_outs, base_in + base_geo, seed)
    pairs = [(f"out{i}", o, r, b, 2.0) for i, (o, r, b) in
             enumerate(zip(outs, ref_outs, base_outs))]
    pairs += [(f"grad{i}", g, r, b, 3.0) for i, (g, r, b) in
              enumerate(zip(grads, ref_grads, base_grads))]
    for name, got, ref, base, factor in pairs:
        assert (got is None) == (ref is None), f"{name}: {got} where the reference has {ref}"
        if got is None:
            continue
        assert got.shape == ref.shape and got.dtype == base.dtype, (
            f"{name}: {tuple(got.shape)} {got.dtype}, expected {tuple(ref.shape)} {base.dtype}")
        if got.numel() and not bool(ref.isnan().all()):
            assert_flash_close(name, got, ref, base, factor=factor, atol=1e-4)
        elif got.numel():
            assert bool(got.isnan().all()), f"{name}: the reference is NaN, got {got}"
