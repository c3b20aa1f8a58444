"""The launch helpers of the kernel modules (``paiworld.kernels._launch``), on the CPU: what
Triton specialises a tensor on (the relation loss keys its launches on it), which launches the
cache replays through a compiled kernel, and when a forward or a backward may skip its custom
ops."""
import types

import pytest
import torch
from triton import knobs
from triton._C.libtriton import native_specialize_impl
from triton.backends.nvidia.compiler import CUDABackend

from paiworld.kernels import _launch
from paiworld.kernels._launch import (LaunchCache, autograd_function, call_op, cdiv,
                                      direct_backward, direct_forward, next_power_of_2)
from paiworld.kernels.relation_loss.launch import _launch_key


def _triton_spec(value):
    return native_specialize_impl(CUDABackend, value, False, True, True)


def test_triton_specializes_tensors_on_dtype_and_alignment_only():
    # The relation loss keys a launch on its inputs' strides and 16-byte alignment, their
    # dtypes being the plan's: two tensors alike in those must specialise alike.
    for dtype in (torch.float32, torch.bfloat16, torch.int64):
        base = torch.zeros(96, dtype=dtype)
        views = [base[i:] for i in (0, 1, 2, 4, 8, 12)] + [base[:64].view(8, 8).t()]
        for a in views:
            for b in views:
                if (a.data_ptr() % 16 == 0) == (b.data_ptr() % 16 == 0):
                    assert _triton_spec(a) == _triton_spec(b), (dtype, a.storage_offset(),
                                                                 b.storage_offset())


def test_relation_launch_key_tells_layouts_and_alignment_apart():
    x = torch.zeros(2, 40, 16)
    transposed = x.transpose(1, 2).contiguous().transpose(1, 2)
    offset = torch.zeros(x.numel() + 1)[1:].view(2, 40, 16)  # 4 bytes past an aligned start
    keys = {_launch_key(True, t, x, x) for t in (x, transposed, offset)}
    keys.add(_launch_key(False, x, x, x))
    assert len(keys) == 4
    assert _launch_key(True, x, x, x) == _launch_key(True, x.clone(), x, x)


class _Compiled:
    function, packed_metadata = "function", "packed"

    def __init__(self):
        self.launches = []

    def run(self, *args):
        self.launches.append(args)


class _JitFunction:
    """Stands in for a ``@triton.jit`` kernel ``(x, n, BLOCK, MODE)``: records JIT launches."""
    arg_names = ["x_ptr", "n", "BLOCK", "MODE"]

    def __init__(self):
        self.launches = []
        self.compiled = _Compiled()

    def __getitem__(self, grid):
        def launch(*args, **meta):
            self.launches.append((grid, args, meta))
            return self.compiled
        return launch


class _Driver:
    def get_current_device(self):
        return 3

    def get_current_stream(self, device):
        return f"stream of {device}"


@pytest.fixture
def cache_on_gpu(monkeypatch):
    monkeypatch.setattr(_launch, "interpreting", lambda: False)
    monkeypatch.setattr(_launch, "driver", types.SimpleNamespace(active=_Driver()))
    fn = _JitFunction()
    return fn, LaunchCache(fn)


def test_launch_cache_replays_seen_keys(cache_on_gpu):
    fn, launch = cache_on_gpu
    x = torch.zeros(4)
    meta = {"MODE": "fast", "BLOCK": 64, "num_warps": 4}
    launch("a", (5, 2), (x, 7), meta)
    launch("a", (5, 2), (x, 9), meta)
    assert len(fn.launches) == 1, "the second launch of key 'a' went through the JIT"
    # Positional, in the kernel's signature order: grid, stream, handles, no launch metadata or
    # hooks, then the runtime arguments and the constexpr values.
    assert fn.compiled.launches == [(5, 2, 1, "stream of 3", "function", "packed", None, None,
                                     None, x, 9, 64, "fast")]
    launch("b", (5, 2), (x, 9), meta)
    assert len(fn.launches) == 2, "a new key must take the JIT path"


def test_launch_cache_yields_to_hooks(cache_on_gpu):
    fn, launch = cache_on_gpu
    x = torch.zeros(4)
    launch("a", (1,), (x, 1), {"BLOCK": 16, "MODE": 0})

    def hook(metadata):
        return None

    knobs.runtime.launch_enter_hook.add(hook)
    try:
        launch("a", (1,), (x, 1), {"BLOCK": 16, "MODE": 0})
    finally:
        knobs.runtime.launch_enter_hook.remove(hook)
    assert len(fn.launches) == 2 and not fn.compiled.launches, \
        "with a launch hook installed the launch must go through the JIT (hooks see it)"
    launch("a", (1,), (x, 1), {"BLOCK": 16, "MODE": 0})
    assert len(fn.compiled.launches) == 1


def test_launch_cache_caches_no_missing_kernel(cache_on_gpu):
    """A launch that returns no compiled kernel (a stubbed JIT, as the host profile uses) is
    not cached: the next launch of its key takes the JIT path again."""
    fn, launch = cache_on_gpu
    fn.compiled = None
    for _ in range(2):
        launch("a", (1,), (torch.zeros(2),), {"BLOCK": 16, "MODE": 0})
    assert len(fn.launches) == 2


def test_launch_cache_caches_nothing_when_interpreting(monkeypatch):
    monkeypatch.setattr(_launch, "interpreting", lambda: True)
    fn = _JitFunction()
    launch = LaunchCache(fn)
    for n in (1, 2):
        launch("a", (1,), (torch.zeros(2), n), {"BLOCK": 16, "MODE": 0})
    assert len(fn.launches) == 2 and not fn.compiled.launches


def test_direct_backward_only_outside_graph_recording_and_tracing():
    from torch._subclasses.fake_tensor import FakeTensorMode

    g = torch.zeros(3)
    with torch.no_grad():
        assert direct_backward(g, None), "plain gradients, no graph recorded"
        with FakeTensorMode() as fake:
            fake_g = fake.from_tensor(g)
        assert not direct_backward(g, fake_g), "a fake gradient is being traced"
    with torch.enable_grad():
        assert not direct_backward(g), "create_graph records the backward: keep the custom op"


def _doubling(calls):
    """``(op, function, launch)`` of a stand-in op computing ``2 x``, recording which ran."""
    def op(x):
        calls.append("op")
        return x * 2

    def launch(x):
        calls.append("launch")
        return x.detach() * 2

    def backward(ctx, grad):
        calls.append("backward")
        return grad * 2
    return op, autograd_function("_Doubling", launch, lambda ctx, inputs, out: None,
                                 backward), launch


def test_call_op_skips_the_custom_op_only_where_nothing_is_traced():
    """Eager calls run the launcher (through the autograd Function when a gradient is
    needed, which then flows); fake tensors, a dispatch mode and vmap keep the custom op."""
    from torch._subclasses.fake_tensor import FakeTensorMode
    from torch.utils._python_dispatch import TorchDispatchMode

    calls = []
    op, function, launch = _doubling(calls)
    x = torch.ones(3, requires_grad=True)
    y = call_op(op, function, launch, (x,))
    (grad,) = torch.autograd.grad(y.sum(), x)
    assert calls == ["launch", "backward"] and torch.equal(grad, torch.full((3,), 2.0)), calls
    calls.clear()
    with torch.no_grad():
        assert call_op(op, function, launch, (x,)).grad_fn is None
    assert calls == ["launch"], calls

    class Passthrough(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            return func(*args, **(kwargs or {}))

    with FakeTensorMode() as fake:
        fake_x = fake.from_tensor(x)
    assert not direct_forward(fake_x), "a fake tensor is being traced"
    with Passthrough():
        assert not direct_forward(x), "a dispatch mode sees every op"
    assert direct_forward(x, None)
    calls.clear()
    torch.func.vmap(lambda t: call_op(op, function, launch, (t,)))(torch.ones(2, 3))
    assert calls == ["op"], calls


def test_host_integer_helpers_match_triton():
    """``cdiv`` and ``next_power_of_2`` give Triton's answers (without its constexpr call)."""
    import triton

    for a in range(1, 300):
        assert next_power_of_2(a) == triton.next_power_of_2(a), a
        for b in (1, 3, 16, 64, 128):
            assert cdiv(a, b) == triton.cdiv(a, b), (a, b)
    assert cdiv(0, 64) == 0


def test_geo_rope_launch_key_tells_specialisations_apart(monkeypatch):
    """The Geo-RoPE launcher's cache key changes with what Triton specialises on (a pointer's
    16-byte alignment, strides, dtypes, the flags) and stays equal for a repeat call."""
    import paiworld
    from paiworld.kernels.geo_rope import launch as geo_launch

    keys = []
    monkeypatch.setattr(geo_launch, "_LAUNCH", lambda key, grid, args, meta: keys.append(key))
    B, S, H, D, V = 1, 6, 2, 16, 3
    rays, pose = torch.randn(B, S, 3), torch.randn(B, V, 12)
    freqs = paiworld.geo_rope_frequencies(D)
    base = torch.randn(B * S * H * D + 8)
    q = base[:B * S * H * D].view(B, S, H, D)
    calls = {
        "repeat": (q, False),
        "unaligned": (base[1:B * S * H * D + 1].view(B, S, H, D), False),
        "strided": (torch.randn(B, S, 2 * H, D)[:, :, ::2], False),
        "half": (q.half(), False),
        "inverse": (q, True),
    }
    geo_launch.geo_rope_forward(q, None, rays, pose, *freqs, V, True, False)
    for x, inverse in calls.values():
        geo_launch.geo_rope_forward(x, None, rays, pose, *freqs, V, True, inverse)
    first, *rest = keys
    assert rest[0] == first, "a repeat call must hit the cache"
    for name, key in zip(list(calls)[1:], rest[1:]):
        assert key != first, f"{name}: same key as the first call"


def test_rotary_launch_caches_record_every_constexpr(monkeypatch):
    """On a GPU the first launch of a key records the kernel's constexpr values for replay:
    every one of each rotary kernel's constexprs is among the launcher's meta-parameters (a
    missing one would fail only there). Run here with the interpreter standing in."""
    import paiworld
    from paiworld.kernels.geo_rope import launch as geo_launch
    from paiworld.kernels.qk_norm_rope import launch as norm_launch
    from paiworld.kernels.rope import launch as rope_launch

    class Compiling:
        """The kernel run by the interpreter, returning a stand-in for the compiled kernel."""

        def __init__(self, fn):
            self._real, self.arg_names, self.fn = fn, fn.arg_names, fn.fn

        def __getitem__(self, grid):
            def launch(*args, **meta):
                self._real[grid](*args, **meta)
                return types.SimpleNamespace()
            return launch

    monkeypatch.setattr(_launch, "interpreting", lambda: False)
    caches = (geo_launch._LAUNCH, rope_launch._LAUNCH, norm_launch._FORWARD,
              norm_launch._BACKWARD)
    for cache in caches:
        monkeypatch.setattr(cache, "_compiled", {})
        monkeypatch.setattr(cache, "_fn", Compiling(cache._fn))
    B, S, H, D, V = 1, 6, 2, 16, 3
    q, k = torch.randn(B, S, H, D), torch.randn(B, S, H, D)
    geometry = (torch.randn(B, S, 3), torch.randn(B, V, 12), *paiworld.geo_rope_frequencies(D))
    w = torch.ones(D)
    geo_launch.geo_rope_forward(q, k, *geometry, V, True, False)
    rope_launch.rope_forward(q, k, torch.randn(B, S, D // 2), D, True, False)
    norm_launch.qk_norm_rope_forward(q, k, w, w, 1e-6, None, (*geometry, V), True)
    norm_launch.qk_norm_rope_backward(q, k, q, k, w, w, 1e-6, None, (*geometry, V), True)
    import inspect

    from triton.language import constexpr

    for cache in caches:
        ((_, _, consts),) = cache._compiled.values()
        params = inspect.signature(cache._fn.fn).parameters.values()
        names = [p.name for p in params if p.annotation is constexpr]
        assert len(consts) == len(names), (names, consts)
