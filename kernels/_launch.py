"""Launch helpers shared by the kernel modules."""
from __future__ import annotations

import contextlib

import torch
from torch.utils._python_dispatch import _get_current_dispatch_mode
from triton import knobs
from triton.runtime import driver

from ._interpreter import interpreting

__all__ = ["MAX_GRID_YZ", "LOG2E", "cdiv", "next_power_of_2", "device_guard", "direct_backward",
           "direct_forward", "tma_addressable", "autograd_function", "call_op", "LaunchCache",
           "launch_key", "jit_launches_only"]

# CUDA caps grid axes 1 and 2 at 65535 programs.
MAX_GRID_YZ = 65535
# log2(e): the attention kernels' softmax runs in base 2 (exp(x) = 2^(x log2 e)).
LOG2E = 1.4426950408889634


# Host-side integer helpers in plain Python: triton.cdiv and triton.next_power_of_2 are
# constexpr functions, whose host calls cost microseconds each on a launch's critical path.
def cdiv(a: int, b: int) -> int:
    """``ceil(a / b)`` for positive ``b``."""
    return -(-a // b)


def next_power_of_2(n: int) -> int:
    """The smallest power of two ``>= n`` (1 for ``n <= 1``)."""
    return 1 << max(0, n - 1).bit_length()


def device_guard(t: torch.Tensor) -> contextlib.AbstractContextManager:
    """Make ``t``'s GPU current for a launch (Triton launches on the current device, which may
    be another one); a no-op for CPU tensors (the interpreter)."""
    return torch.cuda.device(t.device) if t.device.type == "cuda" else contextlib.nullcontext()


def tma_addressable(x: torch.Tensor) -> bool:
    """The TMA unit can copy boxes of x: 16-byte aligned base and (nonzero) strides, last 1."""
    size = x.element_size()
    return (x.data_ptr() % 16 == 0 and x.stride(-1) == 1
            and all(st > 0 and st * size % 16 == 0 for st in x.stride()[:-1]))


def direct_forward(*tensors: torch.Tensor | None) -> bool:
    """An op may skip its custom op (for an ``autograd.Function``, or the launcher itself when
    no gradient is needed): nothing is being traced (``torch.compile``'s Dynamo, or a dispatch
    mode such as FakeTensor's or ``make_fx``'s proxies), no functorch transform (``vmap``,
    ``grad``) is active, and every tensor is a plain tensor (no subclass such as DTensor or a
    functional tensor). The custom op's dispatch is most of a small op's host time; the direct
    path computes the same thing."""
    return (_untraced_plain(tensors) and _get_current_dispatch_mode() is None
            and not torch._C._are_functorch_transforms_active())


def direct_backward(*grads: torch.Tensor | None) -> bool:
    """A custom op's backward may call its launchers directly instead of the (differentiable,
    traceable) custom ops: no graph is being recorded for a higher-order gradient
    (``create_graph`` is off, so grad mode is off inside the backward), nothing is being traced
    (``torch.compile``'s Dynamo, or AOTAutograd, whose ``grads`` are fake or functional tensor
    subclasses) and every incoming gradient is a plain tensor. The direct call skips the custom
    op's dispatch, a large part of a small backward's host time."""
    return not torch.is_grad_enabled() and _untraced_plain(grads)


def _untraced_plain(tensors) -> bool:
    """Dynamo is not tracing, and every tensor (None aside) is a plain ``torch.Tensor``. Asked
    first: under Dynamo the other checks (the dispatch stack) cannot be traced."""
    return (not torch.compiler.is_compiling()
            and all(t is None or type(t) is torch.Tensor for t in tensors))


def autograd_function(name: str, launch, setup_context, backward) -> type:
    """An ``autograd.Function`` doing what a custom op with ``register_autograd(backward,
    setup_context=setup_context)`` over ``launch`` does: ``launch(*inputs)``, then
    ``setup_context(ctx, inputs, output)``; ``backward(ctx, *grads)``."""
    def forward(ctx, *inputs):
        output = launch(*inputs)
        setup_context(ctx, inputs, output)
        return output
    return type(name, (torch.autograd.Function,),
                {"forward": staticmethod(forward), "backward": staticmethod(backward)})


def call_op(op, function: type, launch, inputs: tuple):
    """``op(*inputs)`` (a custom op), or where ``direct_forward`` allows the same without the
    op's dispatch: ``function`` (its ``autograd_function``) when a tensor input requires grad
    and grad mode is on, else ``launch(*inputs)``."""
    tensors = [t for t in inputs if isinstance(t, torch.Tensor)]
    if not direct_forward(*tensors):
        return op(*inputs)
    if torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
        return function.apply(*inputs)
    return launch(*inputs)


class LaunchCache:
    """Repeat launches of one ``@triton.jit`` kernel, sent straight to the compiled kernel.

    ``fn[grid](*args, **meta)`` binds and specialises every argument and builds Triton's cache
    key on each call, tens of microseconds of host time for a kernel of a few dozen arguments
    (``python -m benchmarks.profile_ops --host`` measures it). A launch whose ``key`` was seen
    before skips that and calls the compiled kernel's launcher directly.

    The caller's ``key`` must fix everything Triton specialises on that can change between its
    calls: the tensors' dtypes and 16-byte data alignment, and every integer argument's value as
    far as ``== 1`` and ``% 16 == 0`` (the values themselves will do), plus the grid and
    ``meta``. Launches while a launch hook is installed (profilers), inside
    ``jit_launches_only`` and in the interpreter take the JIT path, with nothing cached for the
    interpreter or for a launch that returns no compiled kernel.
    """

    def __init__(self, fn):
        self._fn = fn
        self._compiled: dict = {}

    def __call__(self, key, grid: tuple, args: tuple, meta: dict) -> None:
        """Launch ``fn[grid](*args, **meta)``; ``args`` are positional, in signature order,
        and ``meta`` holds the constexpr parameters that follow them (plus launch options)."""
        entry = self._compiled.get(key)
        if entry is None or _jit_only or not _hooks_idle():
            kernel = self._fn[grid](*args, **meta)
            if entry is None and kernel is not None and not interpreting():
                if hasattr(kernel, "result"):  # an asynchronous compile's future
                    kernel = kernel.result()
                # The launcher takes every parameter positionally, constexprs included (it skips
                # them); their values follow the runtime arguments in signature order.
                consts = tuple(meta[name] for name in self._fn.arg_names[len(args):])
                self._compiled[key] = (kernel, (*grid, 1, 1)[:3], consts)
            return
        kernel, (g0, g1, g2), consts = entry
        stream = driver.active.get_current_stream(driver.active.get_current_device())
        kernel.run(g0, g1, g2, stream, kernel.function, kernel.packed_metadata, None, None, None,
                   *args, *consts)


def launch_key(pointers: tuple, ints: tuple, *fixed) -> tuple:
    """A ``LaunchCache`` key: the device of ``pointers[0]``, every pointer argument's dtype and
    16-byte alignment, the integer arguments' values and ``fixed`` (whatever sets the
    meta-parameters and the grid: shapes, tiles, flags). Float arguments need no entry."""
    return (pointers[0].device, tuple((t.dtype, t.data_ptr() % 16 == 0) for t in pointers),
            ints, fixed)


_jit_only = 0  # open jit_launches_only blocks


@contextlib.contextmanager
def jit_launches_only():
    """Within the block every ``LaunchCache`` launch goes through ``fn[grid]`` (Triton's JIT), so
    tools that replace ``JITFunction.run`` (compile-only reports, stubbed host timing) see every
    launch, replays included."""
    global _jit_only
    _jit_only += 1
    try:
        yield
    finally:
        _jit_only -= 1


def _hooks_idle() -> bool:
    """No launch hook is installed (Triton 3.6 keeps them in chains, empty by default): the
    launch needs neither the launch metadata nor the hook calls."""
    enter, exit_ = knobs.runtime.launch_enter_hook, knobs.runtime.launch_exit_hook
    return (type(enter) is knobs.HookChain and not enter.calls
            and type(exit_) is knobs.HookChain and not exit_.calls)
