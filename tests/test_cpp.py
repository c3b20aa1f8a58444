"""The cpp backend (``csrc/`` + ``paiworld._cpp``): build, cache and the no-compiler path; parity
with paiworld.reference (float32 or float64 tight, half precision the flash-attn way) for
Geo-RoPE, RoPE from precomputed angles and the relation loss, gradients, strided inputs and
broadcast angles, NaN propagation, determinism per thread count, torch.library registration.

The build tests (slow) build twice into an empty cache at once (the file lock lets one
compile while the other waits); the in-process tests load the default cache's build, made on
first use as a user's first call makes it.
"""
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

import paiworld
from paiworld import reference
from tests.utils import REPO, assert_close, assert_flash_close, random_geometry

CPU = torch.device("cpu")


def _run_python(args, env, timeout):
    return subprocess.run([sys.executable, *args], cwd=REPO, env={**os.environ, **env},
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="session")
def cache_build(tmp_path_factory):
    """Two concurrent ``python -m paiworld._cpp build`` into one empty cache directory."""
    if shutil.which(os.environ.get("CXX", "c++").split()[0]) is None:
        pytest.skip("no C++ compiler on this machine")
    cache = tmp_path_factory.mktemp("paiworld_cache")
    env = {**os.environ, "PAIWORLD_CACHE_DIR": str(cache)}
    procs = [subprocess.Popen([sys.executable, "-m", "paiworld._cpp", "build"], cwd=REPO, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    results = []
    for p in procs:
        out, err = p.communicate(timeout=900)
        results.append(SimpleNamespace(rc=p.returncode, out=out, err=err))
    return SimpleNamespace(cache=cache, results=results)


@pytest.fixture(scope="session")
def cpp():
    """The cpp backend loaded in this process from the default cache (built there on first
    use, as a user's first call builds it; the build tests use a cache of their own)."""
    from paiworld import _cpp

    reason = _cpp.unavailable_reason()
    if reason is not None and reason.startswith(("no C++ compiler", "ninja is not installed")):
        pytest.skip(reason)
    assert reason is None, reason
    return _cpp.load()


# ---------------------------------------------------------------------------- build & cache


@pytest.mark.slow
def test_build_from_empty_cache_under_lock(cache_build):
    for r in cache_build.results:
        assert r.rc == 0, f"build failed (rc={r.rc}):\n{r.err[-3000:]}"
    dirs = {r.out.strip() for r in cache_build.results}
    assert len(dirs) == 1, f"the two builds report different directories: {dirs}"
    built = Path(dirs.pop())
    assert built.parent == cache_build.cache / "cpp"
    assert f"torch-{torch.__version__}" in built.name, built.name
    assert f"paiworld-{paiworld.__version__}" in built.name, built.name
    assert (built / "paiworld_cpp.so").is_file() and (built / "build.ok").is_file()
    compiled = [r for r in cache_build.results if "compiling" in r.err]
    assert len(compiled) == 1, ("exactly one of two concurrent builds must compile, the other "
                                f"wait on the lock; compiled: {len(compiled)}")


@pytest.mark.slow
def test_cached_load_is_quiet(cache_build, cpp):
    code = ("import torch, paiworld\n"
            "from paiworld import _cpp\n"
            "assert _cpp.unavailable_reason() is None, _cpp.unavailable_reason()\n"
            "from tests.utils import random_geometry\n"
            "x = torch.randn(1, 6, 2, 8)\n"
            "y = paiworld.ops.geo_rope(x, *random_geometry(1, 6, 2, 8, device='cpu'), "
            "num_views=2, backend='cpp')\n")
    r = _run_python(["-c", code], {"PAIWORLD_CACHE_DIR": str(cache_build.cache)}, 300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout == "" and r.stderr == "", f"cached load printed:\n{r.stdout}{r.stderr}"


@pytest.mark.slow
def test_truncated_cached_library_is_rebuilt(cache_build, tmp_path):
    """A cached library cut short (a build killed while writing it, a full disk) is rebuilt
    on the next use, under ``backend="auto"`` too, instead of crashing the importing process."""
    cache = tmp_path / "cache"
    shutil.copytree(cache_build.cache, cache)
    (built,) = (cache / "cpp").glob("*/paiworld_cpp.so")
    data = built.read_bytes()
    built.write_bytes(data[: len(data) // 2])
    code = ("import torch, paiworld\n"
            "from tests.utils import random_geometry\n"
            "x = torch.randn(1, 6, 2, 8)\n"
            "g = random_geometry(1, 6, 2, 8, device='cpu')\n"
            "out = paiworld.ops.geo_rope(x, *g, num_views=2)\n"
            "ref = paiworld.reference.geo_rope(x, *g, num_views=2)\n"
            "assert torch.allclose(out, ref, atol=1e-6)\n"
            "assert paiworld._cpp.unavailable_reason() is None\n")
    r = _run_python(["-c", code], {"PAIWORLD_CACHE_DIR": str(cache)}, 900)
    assert r.returncode == 0, f"exit {r.returncode}:\n{r.stderr[-3000:]}"
    assert "compiling" in r.stderr, "the truncated library was not rebuilt"
    assert built.stat().st_size > len(data) // 2, "the library is still the truncated one"


_FALLBACK_CHECK = """
import torch, paiworld
from paiworld import _cpp, reference
from paiworld.ops import BackendUnavailableError
from tests.utils import random_geometry
reason = _cpp.unavailable_reason()
assert reason is not None and {expected!r} in reason, reason
assert "cpp" not in paiworld.ops.available_backends("geo_rope", "cpu")
assert _cpp.main(["build"]) == 1  # `python -m paiworld._cpp build` fails with the reason
x = torch.randn(1, 6, 2, 8)
g = random_geometry(1, 6, 2, 8, device="cpu")
try:
    paiworld.ops.geo_rope(x, *g, num_views=2, backend="cpp")
except BackendUnavailableError as err:
    assert {expected!r} in str(err), str(err)
else:
    raise AssertionError("backend='cpp' did not raise BackendUnavailableError")
torch.testing.assert_close(paiworld.ops.geo_rope(x, *g, num_views=2),
                           reference.geo_rope(x, *g, num_views=2), rtol=0, atol=0)
f, t, a = torch.randn(1, 9, 4), torch.randn(1, 9, 3), torch.tensor([[0, 4]])
torch.testing.assert_close(paiworld.ops.relation_loss(f, t, a), reference.relation_loss(f, t, a),
                           rtol=0, atol=0)
"""


@pytest.mark.slow
@pytest.mark.parametrize("cxx, expected", [("/nonexistent/bin/c++", "no C++ compiler found"),
                                           ("false", "build failed")])
def test_no_usable_compiler_falls_back(tmp_path, cxx, expected):
    r = _run_python(["-c", _FALLBACK_CHECK.format(expected=expected)],
                    {"PAIWORLD_CACHE_DIR": str(tmp_path), "CXX": cxx}, 300)
    assert r.returncode == 0, r.stderr[-3000:]


# ------------------------------------------------------------------------------ Geo-RoPE


# (B, S, H, D, V, interleaved): odd S, D = 32/80/128/256, V = 1/3/5, both layouts.
GEO_CASES = [
    (2, 113, 3, 32, 1, True),
    (1, 3 * 37, 2, 80, 3, False),
    (2, 3 * 40, 4, 128, 3, True),
    (1, 113, 2, 128, 1, False),
    (1, 5 * 7, 2, 256, 5, True),
    (2, 3 * 16, 2, 80, 3, True),
]


def _case_id(case):
    B, S, H, D, V, il = case
    return f"B{B}-S{S}-H{H}-D{D}-V{V}-{'inter' if il else 'half'}"


@pytest.mark.parametrize("case", GEO_CASES, ids=_case_id)
def test_geo_rope_qk_float32(cpp, case):
    B, S, H, D, V, il = case
    q = torch.randn(B, S, H, D, requires_grad=True)
    k = torch.randn(B, S, H, D, requires_grad=True)
    g = random_geometry(B, S, V, D, device=CPU)
    q_out, k_out = paiworld.ops.geo_rope_qk(q, k, *g, num_views=V, interleaved=il, backend="cpp")
    q_ref, k_ref = reference.geo_rope_qk(q, k, *g, num_views=V, interleaved=il)
    assert_close("q_rot", q_out, q_ref, atol=1e-5, rtol=1e-5)
    assert_close("k_rot", k_out, k_ref, atol=1e-5, rtol=1e-5)
    wq, wk = torch.randn_like(q_ref), torch.randn_like(k_ref)
    grads = torch.autograd.grad((q_out * wq).sum() + (k_out * wk).sum(), (q, k))
    grads_ref = torch.autograd.grad((q_ref * wq).sum() + (k_ref * wk).sum(), (q, k))
    for name, a, e in zip(("dq", "dk"), grads, grads_ref):
        assert_close(name, a, e, atol=1e-5, rtol=1e-5)
    x_out = paiworld.ops.geo_rope(q, *g, num_views=V, interleaved=il, backend="cpp")
    assert torch.equal(x_out, q_out), "geo_rope and geo_rope_qk disagree on q"


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
@pytest.mark.parametrize("case", [GEO_CASES[1], GEO_CASES[2]], ids=_case_id)
def test_geo_rope_half_precision_flash_style(cpp, case, dtype):
    B, S, H, D, V, il = case
    x = torch.randn(B, S, H, D).to(dtype).requires_grad_()
    g = random_geometry(B, S, V, D, device=CPU)
    g64 = [t.double() for t in g]
    x64 = x.detach().double().requires_grad_()
    out = paiworld.ops.geo_rope(x, *g, num_views=V, interleaved=il, backend="cpp")
    base = reference.geo_rope(x, *g, num_views=V, interleaved=il)
    ref64 = reference.geo_rope(x64, *g64, num_views=V, interleaved=il)
    assert out.dtype == dtype
    assert_flash_close("x_rot", out, ref64, base)
    w = torch.randn(out.shape, dtype=torch.float64)
    (dx,) = torch.autograd.grad((out.double() * w).sum(), x)
    (dx_base,) = torch.autograd.grad((base.double() * w).sum(), x)
    (dx_ref,) = torch.autograd.grad((ref64 * w).sum(), x64)
    assert_flash_close("dx", dx, dx_ref, dx_base, factor=3.0)


def test_geo_rope_strided_inputs(cpp):
    B, S, H, D, V = 2, 3 * 11, 3, 80, 3
    qkv = torch.randn(B, S, 3, H, D)
    q, k = qkv[:, :, 0], qkv[:, :, 1]
    rays_base, pose_base, rf, pf = random_geometry(B, S, V, D, device=CPU)
    rays = torch.cat([rays_base, torch.randn(B, S, 2)], -1)[..., :3]  # strided rays
    pose = pose_base.transpose(1, 2).contiguous().transpose(1, 2)      # strided pose
    g = (rays, pose, rf, pf)
    gc = (rays_base, pose_base, rf, pf)
    for il in (True, False):
        q_out, k_out = paiworld.ops.geo_rope_qk(q, k, *g, num_views=V, interleaved=il,
                                                backend="cpp")
        q_c, k_c = paiworld.ops.geo_rope_qk(q.contiguous(), k.contiguous(), *gc, num_views=V,
                                            interleaved=il, backend="cpp")
        assert torch.equal(q_out, q_c) and torch.equal(k_out, k_c), "qkv slices differ"
        # channel stride != 1 (D is not the innermost dimension in memory)
        x = torch.randn(B, S, D, H).transpose(2, 3).requires_grad_()
        y = paiworld.ops.geo_rope(x, *g, num_views=V, interleaved=il, backend="cpp")
        assert torch.equal(y, paiworld.ops.geo_rope(x.detach().contiguous(), *gc, num_views=V,
                                                    interleaved=il, backend="cpp"))
        grad_out = torch.randn(B, S, D, H).transpose(2, 3)  # non-contiguous incoming gradient
        (dx,) = torch.autograd.grad(y, x, grad_out)
        (dx_ref,) = torch.autograd.grad(reference.geo_rope(x, *gc, num_views=V, interleaved=il),
                                        x, grad_out)
        assert_close("dx (strided)", dx, dx_ref, atol=1e-5, rtol=1e-5)


def test_geo_rope_float64_geometry_and_tokens(cpp):
    B, S, H, D, V = 1, 3 * 5, 2, 32, 3
    g64 = random_geometry(B, S, V, D, dtype=torch.float64, device=CPU)
    x = torch.randn(B, S, H, D)
    assert_close("f32 tokens, f64 geometry",
                 paiworld.ops.geo_rope(x, *g64, num_views=V, backend="cpp"),
                 reference.geo_rope(x, *g64, num_views=V), atol=1e-5, rtol=1e-5)
    x64 = torch.randn(B, S, H, D, dtype=torch.float64, requires_grad=True)
    out = paiworld.ops.geo_rope(x64, *g64, num_views=V, backend="cpp")
    assert out.dtype == torch.float64
    assert_close("f64", out, reference.geo_rope(x64, *g64, num_views=V), atol=1e-12, rtol=1e-12)
    fn = lambda t: cpp.geo_rope(t, *g64, num_views=V, interleaved=False)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (x64,))
    assert torch.autograd.gradgradcheck(fn, (x64,))


def test_geo_rope_nan_in_nan_out(cpp):
    B, S, H, D, V = 1, 2 * 6, 2, 32, 2
    g = random_geometry(B, S, V, D, device=CPU)
    x = torch.randn(B, S, H, D)
    x[0, 3, 1, 10] = float("nan")  # interleaved pair 5 = channels (10, 11)
    out = paiworld.ops.geo_rope(x, *g, num_views=V, backend="cpp")
    expected = torch.zeros_like(out, dtype=torch.bool)
    expected[0, 3, 1, 10:12] = True
    assert torch.equal(out.isnan(), expected), "NaN spread beyond (or vanished from) its pair"
    rays = g[0].clone()
    rays[0, 4, 0] = float("nan")  # ray component 0 feeds ray pairs 0, 3, 6 (of D/4 = 8)
    out = paiworld.ops.geo_rope(torch.randn(B, S, H, D), rays, *g[1:], num_views=V,
                                backend="cpp")
    assert torch.equal(out.isnan(), reference.geo_rope(torch.randn(B, S, H, D), rays, *g[1:],
                                                       num_views=V).isnan())


# ------------------------------------------------------------------------------------ RoPE


# (B, S, H, D, R, interleaved): odd S and H, D = 32/80/128/256, R < D and R = D (None: the
# default), R = 2, both layouts.
ROPE_CASES = [
    (2, 113, 3, 32, None, True),
    (1, 37, 5, 80, 32, False),
    (2, 41, 4, 128, None, False),
    (1, 19, 3, 256, 128, True),
    (2, 23, 1, 80, 32, True),
    (1, 17, 2, 256, 256, False),
    (2, 9, 3, 32, 2, False),
]


def _rope_id(case):
    B, S, H, D, R, il = case
    return f"B{B}-S{S}-H{H}-D{D}-R{D if R is None else R}-{'inter' if il else 'half'}"


def _rope_angles(B, S, R, dtype=torch.float32):
    """``(B, S, R/2)`` angles of random positions in ``[0, 4S)`` and the usual base-10000
    ladder, so they reach thousands of radians as long sequences do."""
    inv_freq = 10000.0 ** (-torch.arange(0, R, 2, dtype=torch.float64) / R)
    pos = torch.randint(0, 4 * S, (B, S, 1)).double()
    return (pos * inv_freq).to(dtype)


def _rope_kwargs(case):
    *_, R, il = case
    return dict(interleaved=il, rotary_dim=R)


@pytest.mark.parametrize("case", ROPE_CASES, ids=_rope_id)
def test_rope_qk_float64(cpp, case):
    B, S, H, D, R, il = case
    kw = _rope_kwargs(case)
    q = torch.randn(B, S, H, D, dtype=torch.float64, requires_grad=True)
    k = torch.randn(B, S, H, D, dtype=torch.float64, requires_grad=True)
    angles = _rope_angles(B, S, D if R is None else R, torch.float64)
    q_out, k_out = cpp.rope_qk(q, k, angles, **kw)
    q_ref, k_ref = reference.rope_qk(q, k, angles, **kw)
    assert q_out.dtype == torch.float64 and q_out.is_contiguous()
    assert_close("q_rot", q_out, q_ref, atol=1e-12, rtol=1e-12)
    assert_close("k_rot", k_out, k_ref, atol=1e-12, rtol=1e-12)
    wq, wk = torch.randn_like(q_ref), torch.randn_like(k_ref)
    grads = torch.autograd.grad((q_out * wq).sum() + (k_out * wk).sum(), (q, k))
    grads_ref = torch.autograd.grad((q_ref * wq).sum() + (k_ref * wk).sum(), (q, k))
    for name, a, e in zip(("dq", "dk"), grads, grads_ref):
        assert_close(name, a, e, atol=1e-12, rtol=1e-12)
    assert torch.equal(cpp.rope(q, angles, **kw), q_out), "rope and rope_qk disagree on q"


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32], ids=str)
@pytest.mark.parametrize("case", ROPE_CASES[:5], ids=_rope_id)
def test_rope_flash_style(cpp, case, dtype):
    B, S, H, D, R, il = case
    kw = _rope_kwargs(case)
    x = torch.randn(B, S, H, D).to(dtype).requires_grad_()
    angles = _rope_angles(B, S, D if R is None else R)
    x64 = x.detach().double().requires_grad_()
    out = cpp.rope(x, angles, **kw)
    base = reference.rope(x, angles, **kw)
    ref64 = reference.rope(x64, angles.double(), **kw)
    assert out.dtype == dtype and out.shape == x.shape
    assert_flash_close("x_rot", out, ref64, base)
    w = torch.randn(out.shape, dtype=torch.float64)
    (dx,) = torch.autograd.grad((out.double() * w).sum(), x)
    (dx_base,) = torch.autograd.grad((base.double() * w).sum(), x)
    (dx_ref,) = torch.autograd.grad((ref64 * w).sum(), x64)
    assert_flash_close("dx", dx, dx_ref, dx_base, factor=3.0)
    q_out, k_out = cpp.rope_qk(x, x.detach().flip(1), angles, **kw)
    assert torch.equal(q_out, out)
    assert_flash_close("k_rot", k_out, reference.rope(x64.detach().flip(1), angles.double(), **kw),
                       reference.rope(x.detach().flip(1), angles, **kw))


@pytest.mark.parametrize("il", [True, False], ids=["inter", "half"])
def test_rope_strided_inputs_and_broadcast_angles(cpp, il):
    B, S, H, D, R = 2, 29, 3, 80, 32
    kw = dict(interleaved=il, rotary_dim=R)
    qkv = torch.randn(B, S, 3, H, D)
    q, k = qkv[:, :, 0], qkv[:, :, 1]                             # slices of a packed qkv
    a1 = _rope_angles(1, S, R)
    a_strided = torch.cat([a1, torch.randn(1, S, 5)], -1)[..., :R // 2]  # sliced last dim
    a_strided = a_strided.transpose(1, 2).contiguous().transpose(1, 2)   # pair stride S
    expanded = a1.expand(B, S, R // 2)                                # batch stride 0
    assert expanded.stride(0) == 0
    q_c, k_c = cpp.rope_qk(q.contiguous(), k.contiguous(), expanded.contiguous(), **kw)
    for angles in (a1, expanded, a_strided.expand(B, S, R // 2)):
        q_out, k_out = cpp.rope_qk(q, k, angles, **kw)
        assert torch.equal(q_out, q_c) and torch.equal(k_out, k_c), "strided inputs differ"
    assert_close("q_rot vs reference", q_c, reference.rope(q, a1, **kw), atol=1e-5, rtol=1e-5)
    # channel stride != 1 (D is not the innermost dimension in memory)
    x = torch.randn(B, S, D, H).transpose(2, 3).requires_grad_()
    y = cpp.rope(x, expanded, **kw)
    assert torch.equal(y, cpp.rope(x.detach().contiguous(), expanded.contiguous(), **kw))
    grad_out = torch.randn(B, S, D, H).transpose(2, 3)  # non-contiguous incoming gradient
    (dx,) = torch.autograd.grad(y, x, grad_out)
    (dx_ref,) = torch.autograd.grad(reference.rope(x, a1, **kw), x, grad_out)
    assert_close("dx (strided)", dx, dx_ref, atol=1e-5, rtol=1e-5)


def test_rope_mixed_token_and_angle_dtypes(cpp):
    B, S, H, D = 2, 11, 3, 32
    angles32 = _rope_angles(B, S, D)
    x64 = torch.randn(B, S, H, D, dtype=torch.float64)
    assert_close("f64 tokens, f32 angles", cpp.rope(x64, angles32),
                 reference.rope(x64, angles32), atol=1e-12, rtol=1e-12)
    x = torch.randn(B, S, H, D)
    out = cpp.rope(x, angles32.double(), interleaved=False)
    assert out.dtype == torch.float32
    assert_close("f32 tokens, f64 angles", out,
                 reference.rope(x, angles32.double(), interleaved=False), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("il", [True, False], ids=["inter", "half"])
@pytest.mark.parametrize("R", [8, 16], ids=lambda r: f"R{r}")
def test_rope_gradcheck_float64(cpp, il, R):
    B, S, H, D = 1, 3, 2, 16  # small: gradcheck calls the op twice per input element
    angles = _rope_angles(1, S, R, torch.float64)
    x = torch.randn(B, S, H, D, dtype=torch.float64, requires_grad=True)
    y = torch.randn(B, S, H, D, dtype=torch.float64, requires_grad=True)
    fn = lambda t: cpp.rope(t, angles, interleaved=il, rotary_dim=R)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (x,))
    assert torch.autograd.gradgradcheck(fn, (x,))
    fn_qk = lambda a, b: cpp.rope_qk(a, b, angles, interleaved=il, rotary_dim=R)  # noqa: E731
    assert torch.autograd.gradcheck(fn_qk, (x, y))
    assert torch.autograd.gradgradcheck(fn_qk, (x, y))


@pytest.mark.parametrize("used", ["q", "k"])
def test_rope_qk_unused_output_gets_no_gradient(cpp, used):
    B, S, H, D = 1, 7, 3, 32
    angles = _rope_angles(B, S, D)
    q = torch.randn(B, S, H, D, requires_grad=True)
    k = torch.randn(B, S, H, D, requires_grad=True)
    q_out, k_out = cpp.rope_qk(q, k, angles)
    out, x, other = (q_out, q, k) if used == "q" else (k_out, k, q)
    w = torch.randn_like(out)
    g_used, g_other = torch.autograd.grad((out * w).sum(), (x, other), allow_unused=True)
    assert g_other is None, "the unused output's input got a gradient"
    (g_ref,) = torch.autograd.grad((reference.rope(x, angles) * w).sum(), x)
    assert_close(f"d{used}", g_used, g_ref, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("il", [True, False], ids=["inter", "half"])
def test_rope_nan_locality_and_exact_pass_through(cpp, il):
    B, S, H, D, R = 1, 6, 2, 80, 32
    angles = _rope_angles(B, S, R)
    x = torch.randn(B, S, H, D)
    x[0, 2, 1, 5] = float("nan")   # a rotated channel: only its pair goes NaN
    x[0, 4, 0, 50] = float("nan")  # a pass-through channel: stays where it is
    out = cpp.rope(x, angles, interleaved=il, rotary_dim=R)
    expected = torch.zeros_like(out, dtype=torch.bool)
    expected[0, 2, 1, [4, 5] if il else [5, 5 + R // 2]] = True
    expected[0, 4, 0, 50] = True
    assert torch.equal(out.isnan(), expected), "NaN spread beyond (or vanished from) its pair"
    assert torch.equal(out.isnan(), reference.rope(x, angles, interleaved=il,
                                                   rotary_dim=R).isnan())
    bad = angles.clone()
    bad[0, 3, 7] = float("nan")    # a NaN angle: pair 7 of token 3, every head
    out = cpp.rope(torch.randn(B, S, H, D), bad, interleaved=il, rotary_dim=R)
    assert torch.equal(out.isnan(), reference.rope(torch.randn(B, S, H, D), bad, interleaved=il,
                                                   rotary_dim=R).isnan())
    assert int(out.isnan().sum()) == 2 * H
    # Pass-through channels are copied as stored: any bit pattern (NaN payloads, subnormals).
    for dtype, int_dtype in ((torch.float16, torch.int16), (torch.bfloat16, torch.int16),
                             (torch.float32, torch.int32)):
        bits = torch.randint(-2 ** 15, 2 ** 15, (B, S, H, 2 * D), dtype=torch.int16)
        raw = bits.view(dtype)[..., :D]  # strided when 2-byte
        y = cpp.rope(raw, angles, interleaved=il, rotary_dim=R)
        assert torch.equal(y[..., R:].view(int_dtype), raw[..., R:].view(int_dtype)), (
            f"pass-through channels changed ({dtype})")


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_rope_bitwise_independent_of_thread_count(cpp, threads):
    B, S, H, D = 2, 301, 4, 64
    gen = torch.Generator().manual_seed(0)
    q, k = (torch.randn(B, S, H, D, generator=gen) for _ in range(2))
    angles = _rope_angles(1, S, D)
    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        expected = cpp.rope_qk(q, k, angles, interleaved=False)
        torch.set_num_threads(threads)
        got = cpp.rope_qk(q, k, angles, interleaved=False)
    finally:
        torch.set_num_threads(previous)
    assert all(torch.equal(a, b) for a, b in zip(got, expected))


@pytest.mark.parametrize("bad, message", [
    (dict(rotary_dim=31), "rotary_dim must be even"),
    (dict(rotary_dim=34), "rotary_dim must be even"),
    (dict(rotary_dim=0), "rotary_dim must be even"),
    (dict(angles=torch.zeros(1, 5, 8)), "angles must be"),
    (dict(angles=torch.zeros(3, 6, 16)), "angles must be"),
    (dict(angles=torch.zeros(1, 6, 16, dtype=torch.float16)), "float32 or float64"),
    (dict(x=torch.zeros(2, 6, 2, 32, dtype=torch.int32)), "tokens must be float16"),
    (dict(x=torch.zeros(2, 6, 32)), "tokens must be (B, S, H, D)"),
], ids=["R-odd", "R-over-D", "R-zero", "angles-S", "angles-B", "angles-f16", "x-int", "x-3d"])
def test_rope_rejects_bad_inputs(cpp, bad, message):
    args = dict(x=torch.zeros(2, 6, 2, 32), angles=torch.zeros(1, 6, 16), rotary_dim=None)
    args.update(bad)
    with pytest.raises(RuntimeError, match=re.escape(message)):
        cpp.rope(args["x"], args["angles"], rotary_dim=args["rotary_dim"])


def test_rope_torch_compile_fullgraph(cpp):
    B, S, H, D, R = 1, 9, 2, 80, 32
    angles = _rope_angles(1, S, R)
    q = torch.randn(B, S, H, D, requires_grad=True)
    k = torch.randn(B, S, H, D, requires_grad=True)

    def step(q, k):
        qr, kr = cpp.rope_qk(q, k, angles, interleaved=False, rotary_dim=R)
        return (qr * kr).sum() + cpp.rope(q, angles, rotary_dim=R).square().sum()

    compiled = torch.compile(step, backend="aot_eager", fullgraph=True)
    eager_out = step(q, k)
    eager_grads = torch.autograd.grad(eager_out, (q, k))
    out = compiled(q, k)
    grads = torch.autograd.grad(out, (q, k))
    assert torch.equal(out, eager_out)
    for name, a, b in zip(("dq", "dk"), grads, eager_grads):
        assert torch.equal(a, b), f"compiled {name} differs from eager"



# ---------------------------------------------------------------------------- relation loss


# (G, M, C1, C2, K, beta): M not a multiple of the 128-row block, several groups, K > M.
RL_CASES = [
    (1, 300, 64, 48, 37, 1.0),
    (3, 129, 32, 32, 16, 0.0),
    (2, 1000, 80, 24, 128, 0.25),
    (1, 5, 8, 8, 12, 1.0),
]


def _rl_id(case):
    G, M, C1, C2, K, beta = case
    return f"G{G}-M{M}-C{C1}x{C2}-K{K}-beta{beta}"


def _relation_inputs(G, M, C1, C2, K, dtype=torch.float32):
    f_model = torch.randn(G, M, C1).to(dtype).requires_grad_()
    f_teacher = torch.randn(G, M, C2).to(dtype)
    anchors = torch.randint(0, M, (G, K))
    return f_model, f_teacher, anchors


def _loss_and_grad(fn, f_model, f_teacher, anchors, beta):
    loss = fn(f_model, f_teacher, anchors, beta=beta)
    (grad,) = torch.autograd.grad(loss, f_model)
    return loss, grad


def _cpp_loss(f_model, f_teacher, anchors, beta):
    return paiworld.ops.relation_loss(f_model, f_teacher, anchors, beta=beta, backend="cpp")


@pytest.mark.parametrize("case", RL_CASES, ids=_rl_id)
def test_relation_loss_float32(cpp, case):
    *shape, beta = case
    f_model, f_teacher, anchors = _relation_inputs(*shape)
    loss, grad = _loss_and_grad(_cpp_loss, f_model, f_teacher, anchors, beta)
    loss_ref, grad_ref = _loss_and_grad(reference.relation_loss, f_model, f_teacher, anchors,
                                        beta)
    assert loss.dtype == torch.float32 and loss.shape == ()
    assert_close("loss", loss, loss_ref, atol=1e-7, rtol=1e-5)
    assert_close("grad f_model", grad, grad_ref, atol=1e-5 * grad_ref.abs().max().item(),
                 rtol=1e-4)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_relation_loss_half_precision_flash_style(cpp, dtype):
    f_model, f_teacher, anchors = _relation_inputs(2, 333, 48, 40, 64, dtype)
    f64 = f_model.detach().double().requires_grad_()
    loss, grad = _loss_and_grad(_cpp_loss, f_model, f_teacher, anchors, 1.0)
    loss_base, grad_base = _loss_and_grad(reference.relation_loss, f_model, f_teacher, anchors,
                                          1.0)
    loss_ref, grad_ref = _loss_and_grad(reference.relation_loss, f64, f_teacher.double(),
                                        anchors, 1.0)
    assert loss.dtype == torch.float32 and grad.dtype == dtype
    assert_flash_close("loss", loss, loss_ref, loss_base, atol=1e-7)
    assert_flash_close("grad f_model", grad, grad_ref, grad_base, factor=3.0, atol=1e-9)


def test_relation_loss_strided_and_mixed_dtypes(cpp):
    G, M, C1, C2, K = 2, 200, 32, 24, 50
    f_model = torch.randn(G, M, 2 * C1)[..., ::2].requires_grad_()       # channel stride 2
    f_teacher = torch.randn(G, C2, M, dtype=torch.float64).transpose(1, 2)  # f64, stride M
    anchors = torch.randint(0, M, (K, G)).t()                             # strided anchors
    loss, grad = _loss_and_grad(_cpp_loss, f_model, f_teacher, anchors, 0.5)
    loss_ref, grad_ref = _loss_and_grad(reference.relation_loss, f_model, f_teacher, anchors,
                                        0.5)
    assert_close("loss", loss, loss_ref, atol=1e-7, rtol=1e-5)
    assert_close("grad f_model", grad, grad_ref, atol=1e-5 * grad_ref.abs().max().item(),
                 rtol=1e-4)


def test_relation_loss_float64_gradcheck(cpp):
    f_model, f_teacher, anchors = _relation_inputs(2, 7, 5, 4, 3, torch.float64)
    anchors[0, 2] = anchors[0, 0]  # a repeated anchor
    for beta in (1.0, 0.3):
        assert torch.autograd.gradcheck(
            lambda f: cpp.relation_loss(f, f_teacher, anchors, beta=beta), (f_model,))


def test_relation_loss_zero_and_nan_rows(cpp):
    f_model, f_teacher, anchors = _relation_inputs(1, 150, 16, 12, 20)
    with torch.no_grad():
        f_model[0, 5] = 0.0           # a zero row that is also an anchor
        f_model[0, 9] = 1e-14         # a norm below the clamp
    anchors[0, 3] = 5
    loss, grad = _loss_and_grad(_cpp_loss, f_model, f_teacher, anchors, 1.0)
    loss_ref, grad_ref = _loss_and_grad(reference.relation_loss, f_model, f_teacher, anchors,
                                        1.0)
    assert bool(loss.isfinite()) and bool(grad.isfinite().all()), "clamped norms gave inf/NaN"
    assert_close("loss", loss, loss_ref, atol=1e-7, rtol=1e-5)
    assert_close("grad f_model", grad, grad_ref, atol=1e-5 * grad_ref.abs().max().item(),
                 rtol=1e-4)
    nan_model = f_model.detach().clone()
    nan_model[0, 7, 3] = float("nan")  # not an anchor: NaN in its row and the anchor rows
    anchors[0] = torch.where(anchors[0] == 7, 8, anchors[0])
    nan_model.requires_grad_()
    loss, grad = _loss_and_grad(_cpp_loss, nan_model, f_teacher, anchors, 1.0)
    loss_ref, grad_ref = _loss_and_grad(reference.relation_loss, nan_model, f_teacher, anchors,
                                        1.0)
    assert bool(loss.isnan()) and bool(loss_ref.isnan())
    assert torch.equal(grad.isnan(), grad_ref.isnan()), "NaN gradient pattern differs"


# ---------------------------------------------------------------- threads, dispatch, compile


@pytest.mark.parametrize("threads", [1, 2])
def test_bitwise_deterministic_per_thread_count(cpp, threads):
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        f_model, f_teacher, anchors = _relation_inputs(3, 700, 64, 48, 96)
        B, S, H, D, V = 2, 3 * 50, 4, 64, 3
        q = torch.randn(B, S, H, D, requires_grad=True)
        k = torch.randn(B, S, H, D, requires_grad=True)
        g = random_geometry(B, S, V, D, device=CPU)
        runs = []
        for _ in range(3):
            loss, grad = _loss_and_grad(_cpp_loss, f_model, f_teacher, anchors, 1.0)
            qo, ko = paiworld.ops.geo_rope_qk(q, k, *g, num_views=V, backend="cpp")
            dq, dk = torch.autograd.grad((qo * ko).sum(), (q, k))
            runs.append((loss, grad, qo, ko, dq, dk))
        for run in runs[1:]:
            for name, a, b in zip(("loss", "grad", "q_rot", "k_rot", "dq", "dk"), runs[0], run):
                assert torch.equal(a, b), f"{name} differs between runs at {threads} threads"
    finally:
        torch.set_num_threads(previous)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=str)
@pytest.mark.parametrize("shape", [(3, 3000, 64, 48, 96), (1, 4100, 40, 24, 300),
                                   (2, 200, 16, 8, 2500), (1, 100, 16, 8, 40)],
                         ids=lambda s: "G{}-M{}-C{}x{}-K{}".format(*s))
def test_relation_loss_bitwise_independent_of_thread_count(cpp, shape, dtype):
    """Loss and gradient are bitwise equal at 1, 2 and 3 threads: the reduction order depends
    on the shape alone (many row blocks per group, several groups, K > M, a single block)."""
    G, M, C1, C2, K = shape
    f_model, f_teacher, anchors = _relation_inputs(G, M, C1, C2, K, dtype)
    anchors[:, 1] = anchors[:, 0]  # repeated anchors add onto one row
    previous = torch.get_num_threads()
    results = {}
    try:
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            results[threads] = _loss_and_grad(_cpp_loss, f_model, f_teacher, anchors, 0.5)
    finally:
        torch.set_num_threads(previous)
    loss1, grad1 = results[1]
    for threads in (2, 3):
        loss, grad = results[threads]
        assert torch.equal(loss, loss1), f"loss differs between 1 and {threads} threads"
        assert torch.equal(grad, grad1), (
            f"grad differs between 1 and {threads} threads in "
            f"{int((grad != grad1).sum())}/{grad.numel()} elements")


def test_auto_picks_cpp_on_cpu(cpp):
    from paiworld.ops._backends import default_backend

    for op in ("geo_rope", "geo_rope_qk", "relation_loss"):
        assert "cpp" in paiworld.ops.available_backends(op, CPU)
        assert default_backend(op, CPU, torch.float32) == "cpp"
    B, S, H, D, V = 1, 3 * 9, 2, 32, 3
    q, k, v = (torch.randn(B, S, H, D) for _ in range(3))
    g = random_geometry(B, S, V, D, device=CPU)
    kwargs = dict(num_views=V, rays=g[0], pose=g[1], ray_freqs=g[2], pose_freqs=g[3])
    out = paiworld.ops.cross_view_attention(q, k, v, backend="cpp", **kwargs)
    assert_close("cross_view_attention (cpp)", out,
                 reference.cross_view_attention(q, k, v, **kwargs), atol=1e-5, rtol=1e-5)
    assert torch.equal(paiworld.ops.cross_view_attention(q, k, v, **kwargs), out)


def _opcheck_cases():
    B, S, H, D, V = 1, 2 * 5, 2, 16, 2
    g = random_geometry(B, S, V, D, device=CPU)
    x = torch.randn(B, S, H, D, requires_grad=True)
    y = torch.randn(B, S, H, D, requires_grad=True)
    f_model = torch.randn(2, 20, 8, requires_grad=True)
    f_teacher, anchors = torch.randn(2, 20, 6), torch.randint(0, 20, (2, 5))
    angles = torch.randn(1, S, 6)
    return {
        "geo_rope_cpp": (x, *g, V, True),
        "geo_rope_backward_cpp": (x, *g, V, False),
        "geo_rope_qk_cpp": (x, y, *g, V, False),
        "geo_rope_qk_backward_cpp": (x, y, *g, V, True),
        "rope_cpp": (x, angles, True, 12),
        "rope_backward_cpp": (x, angles.expand(B, S, 6), False, 12),
        "rope_qk_cpp": (x, y, angles, False, 12),
        "rope_qk_backward_cpp": (x, y, angles, True, 12),
        "relation_loss_cpp": (f_model, f_teacher, anchors, 0.5, True),
        "relation_loss_cpp (no grad)": (f_model.detach(), f_teacher, anchors, 0.5, False),
    }


@pytest.mark.parametrize("name", list(_opcheck_cases()))
def test_opcheck(cpp, name):
    op = getattr(torch.ops.paiworld, name.split()[0]).default
    torch.library.opcheck(op, _opcheck_cases()[name])


def test_torch_compile_fullgraph(cpp):
    B, S, H, D, V = 1, 3 * 6, 2, 32, 3
    g = random_geometry(B, S, V, D, device=CPU)
    q = torch.randn(B, S, H, D, requires_grad=True)
    k = torch.randn(B, S, H, D, requires_grad=True)
    f_model, f_teacher, anchors = _relation_inputs(1, 40, 8, 6, 5)

    def step(q, k, f_model):
        qr, kr = paiworld.ops.geo_rope_qk(q, k, *g, num_views=V, backend="cpp")
        return (qr * kr).sum() + paiworld.ops.relation_loss(f_model, f_teacher, anchors,
                                                            backend="cpp")

    compiled = torch.compile(step, backend="aot_eager", fullgraph=True)
    eager_out = step(q, k, f_model)
    eager_grads = torch.autograd.grad(eager_out, (q, k, f_model))
    out = compiled(q, k, f_model)
    grads = torch.autograd.grad(out, (q, k, f_model))
    assert torch.equal(out, eager_out)
    for name, a, b in zip(("dq", "dk", "df"), grads, eager_grads):
        assert torch.equal(a, b), f"compiled {name} differs from eager"
