"""Shared test helpers: realistic geometry, flash-attn-style error checks, poisoned memory."""
from __future__ import annotations

import contextlib
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

import paiworld

DEVICE = "cuda" if torch.cuda.is_available() else "cpu"
REPO = Path(__file__).resolve().parents[1]  # the repository root, for subprocesses


def _hopper() -> bool:
    return (torch.cuda.is_available() and torch.version.hip is None
            and torch.cuda.get_device_capability() == (9, 0))


# The Gluon kernels' GPU tests: they run on a compute capability 9.0 GPU only.
hopper_only = pytest.mark.skipif(not _hopper(), reason="needs a compute capability 9.0 GPU")


def random_geometry(B: int, S: int, V: int, D: int, *, dtype=torch.float32, device=DEVICE):
    """``(rays (B,S,3), pose (B,V,12), ray_freqs, pose_freqs)`` from random cameras."""
    rays = torch.nn.functional.normalize(torch.randn(B, S, 3, dtype=dtype, device=device), dim=-1)
    angles = (torch.rand(B, V, 3, dtype=dtype, device=device) - 0.5) * math.pi
    t = torch.randn(B, V, 9, dtype=dtype, device=device)
    pose = torch.cat([angles, t], dim=-1)
    ray_freqs, pose_freqs = paiworld.geo_rope_frequencies(D, dtype=dtype, device=device)
    return rays, pose, ray_freqs, pose_freqs


def _where(diff: torch.Tensor) -> str:
    flat = int(torch.nan_to_num(diff, nan=float("inf")).flatten().argmax())
    return str(tuple(int(i) for i in torch.unravel_index(torch.tensor(flat), diff.shape)))


def assert_close(name: str, actual: torch.Tensor, expected: torch.Tensor, *, atol: float,
                 rtol: float = 0.0) -> None:
    """Elementwise ``|a - e| <= atol + rtol |e|``; NaN anywhere fails; the message says where."""
    assert actual.shape == expected.shape, (
        f"{name}: shape {tuple(actual.shape)} != {tuple(expected.shape)}")
    a, e = actual.double(), expected.double()
    diff = (a - e).abs()
    bad = ~(diff <= atol + rtol * e.abs())
    if bool(bad.any()):
        at = _where(torch.where(bad, diff, torch.zeros_like(diff)) + bad.double())
        idx = tuple(int(i) for i in at.strip("()").split(",") if i.strip())
        raise AssertionError(f"{name}: {int(bad.sum())}/{bad.numel()} elements off; worst at "
                             f"{idx}: got {a[idx].item():.6g}, expected {e[idx].item():.6g} "
                             f"(atol={atol}, rtol={rtol})")


def assert_flash_close(name: str, out: torch.Tensor, ref: torch.Tensor, base: torch.Tensor, *,
                       factor: float = 2.0, atol: float = 1e-5) -> None:
    """flash-attn's rule: ``max|out - ref| <= factor * max|base - ref| + atol``.

    ``ref`` is the float64 reference, ``base`` PyTorch computing in ``out``'s dtype.
    """
    assert out.shape == ref.shape, f"{name}: shape {tuple(out.shape)} != {tuple(ref.shape)}"
    diff = (out.double() - ref.double()).abs()
    err = torch.nan_to_num(diff, nan=float("inf")).max().item()
    base_err = (base.double() - ref.double()).abs().max().item()
    bound = factor * base_err + atol
    assert err <= bound, (f"{name}: max error {err:.3e} at {_where(diff)} exceeds "
                          f"{factor} x PyTorch's {base_err:.3e} + {atol:.1e} = {bound:.3e}")


@contextlib.contextmanager
def deterministic_algorithms(on: bool):
    """``torch.use_deterministic_algorithms(on)`` inside the block, the previous setting
    after it."""
    previous = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(on)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(previous)


def poison_allocator(device: str | torch.device, nbytes: int = 1 << 26) -> None:
    """Fill a block of the CUDA caching allocator with NaN and free it, so outputs allocated
    next with ``torch.empty`` start as NaN and unwritten elements show. No-op on CPU."""
    if torch.device(device).type != "cuda":
        return
    block = torch.full((nbytes // 4,), float("nan"), device=device)
    del block


class PaiworldOpCalls(TorchDispatchMode):
    """Within the ``with`` block, ``names`` collects the ``paiworld::`` custom ops dispatched
    (the backward too, where autograd runs it on this thread, as on the CPU)."""

    def __init__(self):
        super().__init__()
        self.names: set[str] = set()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func.namespace == "paiworld":
            self.names.add(func._opname)
        return func(*args, **(kwargs or {}))


def assert_backward_paths_agree(forward, inputs, grads, names) -> None:
    """The gradients of ``forward()``'s outputs w.r.t. ``inputs`` (incoming ``grads``) taken
    eagerly, where the kernel backends' backward calls their launchers (no ``paiworld::`` op
    dispatched), and with ``create_graph`` (through the custom ops), equal bit for bit;
    ``names`` label the inputs' gradients in the messages."""
    results = []
    for create_graph in (False, True):
        outs = forward()
        with PaiworldOpCalls() as calls:
            results.append(torch.autograd.grad(outs, inputs, grads, create_graph=create_graph))
        assert bool(calls.names) == create_graph, f"create_graph={create_graph}: {calls.names}"
    for name, eager, recorded in zip(names, *results):
        assert torch.equal(eager, recorded), f"{name}: the two backward paths differ"


def compile_env() -> dict:
    """The environment of an sm_90 compile subprocess: this one's without the Triton
    interpreter (which would take over the jit functions Gluon borrows from Triton). Skips the
    test when Triton's ptxas is missing."""
    from benchmarks import ptxas_report

    if not os.path.exists(ptxas_report.ptxas_path()):
        pytest.skip(f"Triton's ptxas is missing ({ptxas_report.ptxas_path()})")
    return {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}


def ptxas_report_run(*args: str) -> tuple[subprocess.CompletedProcess, list[str]]:
    """``python -m benchmarks.ptxas_report *args`` from the repository (``compile_env``): the
    finished run and its report lines (those naming ``smem``)."""
    run = subprocess.run([sys.executable, "-m", "benchmarks.ptxas_report", *args],
                         env=compile_env(), capture_output=True, text=True, timeout=600,
                         cwd=REPO)
    return run, [line for line in run.stdout.splitlines() if "smem" in line]


def sm90_compile_lines(script: str, cwd, count: int) -> list[str]:
    """The `` regs `` lines that the compile-only ``script`` (Python source) prints, run without
    the Triton interpreter (``compile_env``) from ``cwd``, in one subprocess per core (at most
    4) at once: the script compiles the cases ``cases[COMPILE_SHARD::COMPILE_SHARDS]`` of its
    list (environment variables). Fails unless every subprocess exits cleanly and ``count``
    lines come back in all."""
    env = compile_env()
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    shards = max(1, min(4, os.cpu_count() or 1))
    runs = [subprocess.Popen([sys.executable, "-c", script], cwd=cwd, text=True,
                             env={**env, "COMPILE_SHARD": str(i), "COMPILE_SHARDS": str(shards)},
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
            for i in range(shards)]
    outputs = [run.communicate(timeout=900) for run in runs]
    report = "".join(out + err[-4000:] for out, err in outputs)
    assert all(run.returncode == 0 for run in runs), report
    lines = [line for out, _ in outputs for line in out.splitlines() if " regs " in line]
    assert len(lines) == count, report
    return lines
