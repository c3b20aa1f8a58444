"""The launch cache of the kernel modules (``kernels/_launch.py``), on the CPU: its key against
Triton's own specialisation, and which launches it replays through a compiled kernel."""
import types

import pytest
import torch
from triton import knobs
from triton._C.libtriton import native_specialize_impl
from triton.backends.nvidia.compiler import CUDABackend

from paiworld.kernels import _launch
from paiworld.kernels._launch import LaunchCache, specialization_key

_INTS = (0, 1, 2, 3, 15, 16, 17, 32, 48, 1024, 2 ** 31 - 16, 2 ** 31 - 1, 2 ** 31, 2 ** 32,
         -1, -16, -(2 ** 31), -(2 ** 31) - 16)


def _tensors():
    base = torch.zeros(64)
    return (base, base[1:], base[4:], base.to(torch.bfloat16), base.to(torch.bfloat16)[8:],
            base.to(torch.bfloat16)[3:], base.to(torch.int64)[2:])


def _triton_spec(value):
    return native_specialize_impl(CUDABackend, value, False, True, True)


@pytest.mark.parametrize("values", [_INTS, _tensors()], ids=["ints", "tensors"])
def test_specialization_key_is_as_fine_as_triton(values):
    # Two values with one key must specialise alike, or a replayed launch would run a kernel
    # compiled for the other one.
    for a in values:
        for b in values:
            if specialization_key(a) == specialization_key(b):
                assert _triton_spec(a) == _triton_spec(b), (a, b)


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


def test_launch_cache_caches_nothing_when_interpreting(monkeypatch):
    monkeypatch.setattr(_launch, "interpreting", lambda: True)
    fn = _JitFunction()
    launch = LaunchCache(fn)
    for n in (1, 2):
        launch("a", (1,), (torch.zeros(2), n), {"BLOCK": 16, "MODE": 0})
    assert len(fn.launches) == 2 and not fn.compiled.launches
