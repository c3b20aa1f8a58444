"""The ``"cpp"`` backend: C++ CPU kernels of ``csrc/``, built on first use, as torch.library ops.

Build. The extension is compiled by ``torch.utils.cpp_extension.load`` (ninja) the first time
the backend is asked for, or ahead of time with::

    python -m paiworld._cpp build

It is cached in ``$PAIWORLD_CACHE_DIR/cpp/<key>`` (default ``~/.cache/paiworld/cpp/<key>``),
where the key names the paiworld, torch and Python versions and the CPU capability and ends
with a hash of the sources and compiler flags, so any change rebuilds into a new directory.
Concurrent builds are serialised by an ``fcntl`` lock; a cached load imports the library
directly (no compiler, no ninja, no output). Without a usable compiler, ``import paiworld``
still works: ``unavailable_reason()`` says why, ``backend="auto"`` falls back to the
reference, and ``backend="cpp"`` raises ``paiworld.ops.BackendUnavailableError``.

Ops. ``paiworld::geo_rope_cpp`` and ``paiworld::geo_rope_qk_cpp`` with their backward ops
``paiworld::geo_rope_backward_cpp`` / ``paiworld::geo_rope_qk_backward_cpp`` (the rotation by
``-theta``, whose own backward is the rotation by ``+theta``: twice differentiable), and
``paiworld::relation_loss_cpp``, which returns the loss and, when asked, its gradient with
respect to ``f_model`` computed in the same pass (the backward formula scales it by the
upstream gradient). All have fake kernels and autograd formulas, so autograd and
``torch.compile`` see opaque ops. ``load()`` returns this module, whose ``geo_rope``,
``geo_rope_qk`` and ``relation_loss`` have the signatures of ``paiworld.reference``.
float16, bfloat16, float32 and float64 tokens are supported (math in float32, float64 for
float64).
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import os
import platform
import shlex
import shutil
import sys
import threading
from pathlib import Path
from types import ModuleType

import torch

if __name__ == "__main__":
    # Run as a script, this file would define the ops a second time once paiworld imports it
    # as paiworld._cpp; hand over to that module instead.
    from paiworld._cpp import main

    raise SystemExit(main(sys.argv[1:]))

__all__ = [
    "unavailable_reason",
    "load",
    "build_dir",
    "main",
    "geo_rope",
    "geo_rope_qk",
    "relation_loss",
]

_EXT_NAME = "paiworld_cpp"
_SOURCES = ("geo_rope.cpp", "relation_loss.cpp", "bindings.cpp")
_HEADERS = ("paiworld_cpu.h",)
_MARKER = "build.ok"


# ----------------------------------------------------------------------------- build & load


def _source_dir() -> Path:
    """``csrc/``: ``paiworld/csrc`` in an installed wheel, the repository's in a source tree."""
    here = Path(__file__).resolve().parent
    for candidate in (here / "csrc", here.parent / "csrc"):
        if all((candidate / f).is_file() for f in _SOURCES + _HEADERS):
            return candidate
    raise FileNotFoundError(f"the C++ sources {_SOURCES + _HEADERS} are not installed "
                            f"(looked in {here / 'csrc'} and {here.parent / 'csrc'})")


def _cflags() -> list[str]:
    """-O3; OpenMP (at::parallel_for's threads and ``omp simd`` reductions); no FMA contraction
    (products round like the eager reference's); no errno and no FP traps, as PyTorch builds,
    so branches on floats if-convert and the loops vectorise; and the vector ISA PyTorch itself
    dispatches to on this CPU (part of the cache key)."""
    flags = ["-O3", "-fopenmp", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math"]
    if platform.machine().lower() in ("x86_64", "amd64"):
        capability = torch.backends.cpu.get_cpu_capability()
        if capability in ("AVX2", "AVX512"):
            flags += ["-mavx2", "-mfma", "-mf16c"]
        if capability == "AVX512":
            flags += ["-mavx512f", "-mavx512bw", "-mavx512vl", "-mavx512dq"]
    return flags


def _key() -> str:
    from paiworld import __version__

    digest = hashlib.sha256()
    src = _source_dir()
    for name in sorted(_SOURCES + _HEADERS):
        digest.update(name.encode() + b"\0" + (src / name).read_bytes() + b"\0")
    digest.update(" ".join(_cflags()).encode())
    capability = torch.backends.cpu.get_cpu_capability().lower()
    py = f"{sys.version_info.major}{sys.version_info.minor}"
    return (f"paiworld-{__version__}_torch-{torch.__version__}_py{py}_{capability}_"
            f"{digest.hexdigest()[:16]}")


def build_dir() -> Path:
    """Where this paiworld, torch and source version's extension is (or will be) built."""
    root = os.environ.get("PAIWORLD_CACHE_DIR")
    if root:
        base = Path(root).expanduser()
    else:
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "paiworld"
    return base / "cpp" / _key()


def _toolchain_problem() -> str | None:
    cxx = os.environ.get("CXX", "c++")
    argv = shlex.split(cxx)
    if not argv or shutil.which(argv[0]) is None:
        return (f"no C++ compiler found (CXX={cxx!r} is not an executable); install g++ or "
                "clang++, or point CXX at one")
    if shutil.which("ninja") is None:
        return "ninja is not installed (pip install ninja)"
    return None


@contextlib.contextmanager
def _file_lock(path: Path):
    """An exclusive ``flock`` on ``path``: one process builds, the others wait for it."""
    import fcntl

    with open(path, "a") as handle:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


def _import_library(path: Path) -> ModuleType:
    import importlib.util

    spec = importlib.util.spec_from_file_location(_EXT_NAME, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class _Unavailable(Exception):
    """The cpp backend cannot be built or loaded here; the message says why."""


def _compile(directory: Path) -> ModuleType:
    from torch.utils import cpp_extension

    src = _source_dir()
    print(f"paiworld: compiling the C++ CPU kernels into {directory} (once per version, "
          "about a minute)", file=sys.stderr, flush=True)
    try:
        module = cpp_extension.load(
            name=_EXT_NAME,
            sources=[str(src / f) for f in _SOURCES],
            extra_cflags=_cflags(),
            extra_ldflags=["-fopenmp"],
            build_directory=str(directory),
            verbose=False,
        )
    except Exception as err:  # the compiler's own message, shortened to its end
        message = str(err).strip()
        if len(message) > 4000:
            message = "..." + message[-4000:]
        raise _Unavailable(f"build failed: {message}") from err
    tmp = directory / (_MARKER + ".tmp")
    tmp.write_text(f"{_key()}\n")
    os.replace(tmp, directory / _MARKER)
    return module


def _load_extension() -> ModuleType:
    directory = build_dir()
    library = directory / f"{_EXT_NAME}.so"
    marker = directory / _MARKER
    if marker.is_file() and library.is_file():
        return _import_library(library)
    problem = _toolchain_problem()
    if problem is not None:
        raise _Unavailable(problem)
    directory.mkdir(parents=True, exist_ok=True)
    with _file_lock(directory.parent / f"{directory.name}.lock"):
        if marker.is_file() and library.is_file():  # another process built it meanwhile
            return _import_library(library)
        return _compile(directory)


@dataclasses.dataclass
class _State:
    """The outcome of the process's first build-or-load attempt, kept for its lifetime."""

    resolved: bool = False
    module: ModuleType | None = None
    reason: str | None = None


_state = _State()
_state_lock = threading.Lock()


def unavailable_reason() -> str | None:
    """Why the cpp backend cannot run here, or None when it can.

    The first call builds the extension if it is not cached (about a minute), then loads it;
    the answer is kept for the life of the process.
    """
    if not _state.resolved:
        with _state_lock:
            if not _state.resolved:
                try:
                    _state.module = _load_extension()
                except _Unavailable as err:
                    _state.reason = str(err)
                except Exception as err:  # a broken cache or environment: report, don't raise
                    _state.reason = f"could not load the C++ extension: {type(err).__name__}: {err}"
                _state.resolved = True
    return _state.reason


def load() -> ModuleType:
    """This module, once the extension is built and loaded: it exposes ``geo_rope``,
    ``geo_rope_qk`` and ``relation_loss`` with the signatures of ``paiworld.reference``.

    Raises ``paiworld.ops.BackendUnavailableError`` when the backend cannot run here.
    """
    reason = unavailable_reason()
    if reason is not None:
        from paiworld.ops import BackendUnavailableError

        raise BackendUnavailableError(f"the cpp backend is unavailable: {reason}")
    return sys.modules[__name__]


def _ext() -> ModuleType:
    load()
    return _state.module


def main(argv: list[str] | None = None) -> int:
    """``python -m paiworld._cpp build``: build (or find) the extension, print where it is."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m paiworld._cpp",
                                     description="Build the paiworld C++ CPU kernels ahead of use.")
    parser.add_argument("command", choices=["build"])
    parser.parse_args(argv)
    reason = unavailable_reason()
    if reason is not None:
        print(f"paiworld: the cpp backend is unavailable: {reason}", file=sys.stderr)
        return 1
    print(build_dir())
    return 0


# ----------------------------------------------------------------------------- Geo-RoPE ops


def _acc_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


@torch.library.custom_op("paiworld::geo_rope_cpp", mutates_args=(), device_types="cpu")
def _geo_rope_op(x: torch.Tensor, rays: torch.Tensor, pose: torch.Tensor,
                 ray_freqs: torch.Tensor, pose_freqs: torch.Tensor, num_views: int,
                 interleaved: bool) -> torch.Tensor:
    return _ext().geo_rope(x, rays, pose, ray_freqs, pose_freqs, num_views, interleaved, False)


@torch.library.custom_op("paiworld::geo_rope_backward_cpp", mutates_args=(), device_types="cpu")
def _geo_rope_backward_op(grad: torch.Tensor, rays: torch.Tensor, pose: torch.Tensor,
                          ray_freqs: torch.Tensor, pose_freqs: torch.Tensor, num_views: int,
                          interleaved: bool) -> torch.Tensor:
    return _ext().geo_rope(grad, rays, pose, ray_freqs, pose_freqs, num_views, interleaved, True)


@_geo_rope_op.register_fake
@_geo_rope_backward_op.register_fake
def _geo_rope_fake(x, rays, pose, ray_freqs, pose_freqs, num_views, interleaved):
    return torch.empty_like(x, memory_format=torch.contiguous_format)


def _geo_rope_setup(ctx, inputs, output):
    _, rays, pose, ray_freqs, pose_freqs, num_views, interleaved = inputs
    ctx.save_for_backward(rays, pose, ray_freqs, pose_freqs)
    ctx.num_views, ctx.interleaved = num_views, interleaved


def _geo_rope_grad(ctx, grad):
    # d/dx R(theta) x = R(theta)^T = R(-theta): the backward op; its backward is R(+theta).
    g = _geo_rope_backward_op(grad, *ctx.saved_tensors, ctx.num_views, ctx.interleaved)
    return g, None, None, None, None, None, None


def _geo_rope_backward_grad(ctx, grad):
    g = _geo_rope_op(grad, *ctx.saved_tensors, ctx.num_views, ctx.interleaved)
    return g, None, None, None, None, None, None


_geo_rope_op.register_autograd(_geo_rope_grad, setup_context=_geo_rope_setup)
_geo_rope_backward_op.register_autograd(_geo_rope_backward_grad, setup_context=_geo_rope_setup)


@torch.library.custom_op("paiworld::geo_rope_qk_cpp", mutates_args=(), device_types="cpu")
def _geo_rope_qk_op(q: torch.Tensor, k: torch.Tensor, rays: torch.Tensor, pose: torch.Tensor,
                    ray_freqs: torch.Tensor, pose_freqs: torch.Tensor, num_views: int,
                    interleaved: bool) -> tuple[torch.Tensor, torch.Tensor]:
    return _ext().geo_rope_qk(q, k, rays, pose, ray_freqs, pose_freqs, num_views, interleaved,
                              False)


@torch.library.custom_op("paiworld::geo_rope_qk_backward_cpp", mutates_args=(),
                         device_types="cpu")
def _geo_rope_qk_backward_op(grad_q: torch.Tensor, grad_k: torch.Tensor, rays: torch.Tensor,
                             pose: torch.Tensor, ray_freqs: torch.Tensor,
                             pose_freqs: torch.Tensor, num_views: int,
                             interleaved: bool) -> tuple[torch.Tensor, torch.Tensor]:
    return _ext().geo_rope_qk(grad_q, grad_k, rays, pose, ray_freqs, pose_freqs, num_views,
                              interleaved, True)


@_geo_rope_qk_op.register_fake
@_geo_rope_qk_backward_op.register_fake
def _geo_rope_qk_fake(q, k, rays, pose, ray_freqs, pose_freqs, num_views, interleaved):
    return (torch.empty_like(q, memory_format=torch.contiguous_format),
            torch.empty_like(k, memory_format=torch.contiguous_format))


def _geo_rope_qk_setup(ctx, inputs, output):
    _, _, rays, pose, ray_freqs, pose_freqs, num_views, interleaved = inputs
    ctx.save_for_backward(rays, pose, ray_freqs, pose_freqs)
    ctx.num_views, ctx.interleaved = num_views, interleaved


def _geo_rope_qk_grad(ctx, grad_q, grad_k):
    gq, gk = _geo_rope_qk_backward_op(grad_q, grad_k, *ctx.saved_tensors, ctx.num_views,
                                      ctx.interleaved)
    return gq, gk, None, None, None, None, None, None


def _geo_rope_qk_backward_grad(ctx, grad_q, grad_k):
    gq, gk = _geo_rope_qk_op(grad_q, grad_k, *ctx.saved_tensors, ctx.num_views,
                             ctx.interleaved)
    return gq, gk, None, None, None, None, None, None


_geo_rope_qk_op.register_autograd(_geo_rope_qk_grad, setup_context=_geo_rope_qk_setup)
_geo_rope_qk_backward_op.register_autograd(_geo_rope_qk_backward_grad,
                                           setup_context=_geo_rope_qk_setup)


# ------------------------------------------------------------------------ relation-loss ops


@torch.library.custom_op("paiworld::relation_loss_cpp", mutates_args=(), device_types="cpu")
def _relation_loss_op(f_model: torch.Tensor, f_teacher: torch.Tensor, anchors: torch.Tensor,
                      beta: float, compute_grad: bool) -> tuple[torch.Tensor, torch.Tensor]:
    return _ext().relation_loss(f_model, f_teacher, anchors, beta, compute_grad)


@_relation_loss_op.register_fake
def _relation_loss_fake(f_model, f_teacher, anchors, beta, compute_grad):
    dtype = _acc_dtype(f_model.dtype)
    grad_shape = f_model.shape if compute_grad else (0,)
    return f_model.new_empty((), dtype=dtype), f_model.new_empty(grad_shape, dtype=dtype)


def _relation_loss_setup(ctx, inputs, output):
    f_model, _, _, _, compute_grad = inputs
    ctx.save_for_backward(output[1])
    ctx.dtype, ctx.has_grad = f_model.dtype, compute_grad


def _relation_loss_grad(ctx, grad_loss, _grad_of_grad):
    # The kernel computed d loss / d f_model in the forward pass (no M x K matrix is kept, no
    # tile is recomputed); the chain rule only scales it by the upstream gradient.
    if not ctx.has_grad:
        raise RuntimeError("paiworld::relation_loss_cpp ran with compute_grad=False, so it has "
                           "no gradient; call paiworld._cpp.relation_loss with grad enabled")
    (grad_unit,) = ctx.saved_tensors
    return (grad_unit * grad_loss).to(ctx.dtype), None, None, None, None


_relation_loss_op.register_autograd(_relation_loss_grad, setup_context=_relation_loss_setup)


# ------------------------------------------------------------- the backend's public functions


def geo_rope(x: torch.Tensor, rays: torch.Tensor, pose: torch.Tensor, ray_freqs: torch.Tensor,
             pose_freqs: torch.Tensor, *, num_views: int, interleaved: bool = True) -> torch.Tensor:
    """Geo-RoPE of ``x`` on the CPU (``paiworld::geo_rope_cpp``); gradients flow to ``x`` only.

    Args:
        x: ``(B, S, H, D)`` float16/bfloat16/float32/float64 CPU tensor, any strides.
        rays: ``(B, S, 3)``, pose: ``(B, num_views, 12)``, ray_freqs / pose_freqs: ``(D/4,)``,
            float32/float64 (converted to the compute dtype).
        num_views: ``V``; interleaved: pair layout, as ``paiworld.reference.geo_rope``.

    Returns:
        ``(B, S, H, D)`` contiguous, ``x.dtype``.
    """
    return _geo_rope_op(x, rays, pose, ray_freqs, pose_freqs, num_views, interleaved)


def geo_rope_qk(q: torch.Tensor, k: torch.Tensor, rays: torch.Tensor, pose: torch.Tensor,
                ray_freqs: torch.Tensor, pose_freqs: torch.Tensor, *, num_views: int,
                interleaved: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Geo-RoPE of q and k in one pass (``paiworld::geo_rope_qk_cpp``).

    Args:
        q, k: ``(B, S, H, D)``, same shape and dtype, any strides (e.g. slices of a packed
            qkv tensor). Other arguments as ``geo_rope``.

    Returns:
        ``(q_rot, k_rot)``, contiguous, in the input dtype.
    """
    return _geo_rope_qk_op(q, k, rays, pose, ray_freqs, pose_freqs, num_views, interleaved)


def relation_loss(f_model: torch.Tensor, f_teacher: torch.Tensor, anchors: torch.Tensor, *,
                  beta: float = 1.0) -> torch.Tensor:
    """Relation loss on the CPU (``paiworld::relation_loss_cpp``), blocked over rows.

    When ``f_model`` requires grad (and grad mode is on), the kernel computes the gradient in
    the same pass and keeps it, ``(G, M, C1)`` float32, until the backward.

    Args:
        f_model: ``(G, M, C1)`` float16/bfloat16/float32/float64, any strides; gets the
            gradient, anchor rows included.
        f_teacher: ``(G, M, C2)``, a constant. anchors: ``(G, K)`` int64 in ``[0, M)``.
        beta: SmoothL1 threshold (0 is L1).

    Returns:
        0-d float32 loss (float64 for float64 ``f_model``).
    """
    compute_grad = torch.is_grad_enabled() and f_model.requires_grad
    loss, _ = _relation_loss_op(f_model, f_teacher, anchors, float(beta), compute_grad)
    return loss
