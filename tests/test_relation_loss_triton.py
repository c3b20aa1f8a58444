"""Triton relation loss (Latent 3D-REPA) against the float64 reference.

On CPU the kernels run through the Triton interpreter (tests/conftest.py), float32 and float16
only (the interpreter's bfloat16 ``tl.dot`` is wrong). Accuracy follows flash-attn's rule: the
kernel's error against the float64 reference is at most 2x (3x for gradients) the error of
PyTorch computing in the input dtype, plus a small atol. Gradients are taken for an upstream
gradient near ``G*M*K`` (so their entries are O(1/|f|) and the atol means something): a power of
two, capped at 2**15, so it is exact in every dtype and no float16 base overflows.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import pytest
import torch
import torch.nn.functional as F

from benchmarks import ptxas_report
from paiworld import ops, reference
from paiworld.kernels._target import Target, target_of
from paiworld.kernels.relation_loss import op as _registers_relation_ops  # noqa: F401
from paiworld.kernels.relation_loss.tiles import relation_loss_tiles
from paiworld.reference.relation_loss import NORM_EPS
from tests.utils import (DEVICE, assert_close, assert_flash_close, poison_allocator,
                         ptxas_report_run)

pytest.importorskip("triton")


def _kernel_loss(f_model, f_teacher, anchors, *, beta=1.0, tiles=None):
    """The triton backend's function itself (``tiles`` passes other tiles than the default)."""
    from paiworld.kernels.relation_loss.op import relation_loss

    return relation_loss(f_model, f_teacher, anchors, beta=beta, tiles=tiles)


def _triton_loss(f_model, f_teacher, anchors, *, beta=1.0):
    return ops.relation_loss(f_model, f_teacher, anchors, beta=beta, backend="triton")


def _tiles(f_model, K, target=None):
    G, M, C1 = f_model.shape
    return relation_loss_tiles(G, M, C1, K, f_model.dtype, f_model.dtype,
                               target or target_of(f_model.device))


def _features(G, M, C1, C2, dtype, *, device=DEVICE):
    """Model features correlated with a random projection of the teacher's, so the relation
    differences span both SmoothL1 branches at the betas used below."""
    f_teacher = torch.randn(G, M, C2, device=device)
    mix = torch.randn(C2, C1, device=device) / C2 ** 0.5
    f_model = 0.7 * f_teacher @ mix + 0.5 * torch.randn(G, M, C1, device=device)
    return f_model.to(dtype), f_teacher.to(dtype)


def _anchors(G, M, K, *, repeat=False, device=DEVICE):
    if repeat:  # with replacement: repeats likely, plus one certain repeat per group
        a = torch.randint(0, M, (G, K), device=device)
        if K > 1:
            a[:, -1] = a[:, 0]
        return a
    return torch.stack([torch.randperm(M, device=device)[:K] for _ in range(G)])


def _torch_in_dtype(f_model, f_teacher, anchors, beta):
    """The relation loss with every op in the inputs' dtype (flash-attn's ``upcast=False``)."""
    def relation(f):
        fn = F.normalize(f, dim=-1, eps=NORM_EPS)
        an = torch.gather(fn, 1, anchors.unsqueeze(-1).expand(-1, -1, fn.shape[-1]))
        return fn @ an.transpose(1, 2)

    return F.smooth_l1_loss(relation(f_model), relation(f_teacher), beta=beta)


def _loss_and_grad(fn, f_model, f_teacher, anchors, beta):
    f = f_model.detach().clone().requires_grad_()
    loss = fn(f, f_teacher, anchors, beta=beta)
    G, M, _ = f.shape
    upstream = 2.0 ** min(round(math.log2(G * M * anchors.shape[1])), 15)
    (grad,) = torch.autograd.grad(loss, f, torch.tensor(upstream, device=f.device,
                                                         dtype=loss.dtype))
    return loss.detach(), grad


def _triton(f_model, f_teacher, anchors, beta, tiles=None):
    poison_allocator(f_model.device)
    if tiles is None:
        return _loss_and_grad(_triton_loss, f_model, f_teacher, anchors, beta)
    return _loss_and_grad(functools.partial(_kernel_loss, tiles=tiles), f_model, f_teacher,
                          anchors, beta)


def _assert_repeats(first, f_model, f_teacher, anchors, beta, *, calls=1, label="",
                    tiles=None):
    """``calls`` more runs give the ``(loss, grad)`` of ``first`` bitwise."""
    loss_a, grad_a = first
    for _ in range(calls):
        loss_b, grad_b = _triton(f_model, f_teacher, anchors, beta, tiles)
        assert torch.equal(loss_a, loss_b), (
            f"{label}loss differs: {loss_a.item()!r} vs {loss_b.item()!r}")
        assert torch.equal(grad_a, grad_b), (
            f"{label}gradient differs at {int((grad_a != grad_b).sum())} of {grad_a.numel()} "
            f"entries")


def _check(f_model, f_teacher, anchors, beta, *, rows=None, tiles=None):
    """Loss and gradient of the kernel against float64, with PyTorch-in-dtype as the base."""
    loss, grad = _triton(f_model, f_teacher, anchors, beta, tiles)
    ref_loss, ref_grad = _loss_and_grad(reference.relation_loss, f_model.double(),
                                        f_teacher.double(), anchors, beta)
    if f_model.dtype == torch.float32:
        base_fn = reference.relation_loss
    else:
        base_fn = _torch_in_dtype
    base_loss, base_grad = _loss_and_grad(base_fn, f_model, f_teacher, anchors, beta)
    assert loss.dtype == torch.float32 and loss.shape == ()
    assert grad.dtype == f_model.dtype and grad.shape == f_model.shape
    assert_flash_close("loss", loss, ref_loss, base_loss.float(), atol=1e-6)
    sel = slice(None) if rows is None else rows
    assert_flash_close("grad", grad[sel], ref_grad[sel], base_grad[sel], factor=3.0, atol=1e-5)
    return loss, grad


# (G, M, C1, C2, K, dtype, beta, repeat): G = 1 and 3, odd M, K = 1 / 7 / 20 / 64, C1 != C2,
# each SmoothL1 branch. Under the interpreter the row kernel holds h in registers up to 32 slots:
# K <= 32 <= C1 keeps h in the gradient's buffer (in place), K = 64 streams it from a buffer of
# its own, and K = 20 > C1 = 16 holds it in registers but from its own buffer.
CASES = [
    (1, 111, 80, 48, 7, torch.float32, 1.0, True),
    (3, 111, 80, 48, 64, torch.float32, 0.1, False),
    (3, 111, 72, 40, 64, torch.float16, 0.0, True),
    (1, 111, 40, 96, 1, torch.float16, 1.0, False),
    (3, 37, 32, 130, 7, torch.float32, 0.0, True),
    (1, 200, 65, 33, 64, torch.float16, 0.3, True),
    (2, 50, 16, 24, 20, torch.float32, 0.5, True),
]


@pytest.mark.parametrize("G,M,C1,C2,K,dtype,beta,repeat", CASES)
def test_matches_reference(G, M, C1, C2, K, dtype, beta, repeat):
    f_model, f_teacher = _features(G, M, C1, C2, dtype)
    _check(f_model, f_teacher, _anchors(G, M, K, repeat=repeat), beta)


# The GPU rule splits only grids under one program per multiprocessor, at thousands of rows:
# test_gpu_anchor_share_split covers it at the benchmark shapes.
_INTERPRETER_SPLIT = pytest.mark.skipif(torch.cuda.is_available(),
                                        reason="the interpreter's split of small shapes")


@pytest.mark.slow
@_INTERPRETER_SPLIT
@pytest.mark.parametrize("G,M,C1,C2,K,dtype,in_grad", [
    (1, 211, 80, 48, 7, torch.float32, True),
    (2, 300, 128, 40, 5, torch.float16, True),
    (3, 200, 80, 48, 64, torch.float32, False),
])
def test_anchor_share_split_over_rows(G, M, C1, C2, K, dtype, in_grad):
    """The anchor share with its rows split over two programs (partials in the gradient
    buffer's free columns, the last program adding them): the plan splits, and loss and
    gradient match the reference and repeat bitwise."""
    f_model, f_teacher = _features(G, M, C1, C2, dtype)
    tiles = _tiles(f_model, K)
    assert tiles.share_split == 2 and (K <= C1 and tiles.resident) == in_grad, tiles
    anchors = _anchors(G, M, K, repeat=True)
    _assert_repeats(_check(f_model, f_teacher, anchors, 0.5), f_model, f_teacher, anchors, 0.5)


@pytest.mark.slow
@pytest.mark.parametrize("G,M,K,dtype", [(1, 211, 7, torch.float32), (2, 300, 5, torch.float16)],
                         ids=["fp32-split", "fp16-split"])
def test_compensated_anchor_share(G, M, K, dtype):
    """The anchor share's Kahan-compensated row sum (what long row ranges take) on a small
    shape: loss and gradient as the reference, and repeats bitwise."""
    f_model, f_teacher = _features(G, M, 80, 48, dtype)
    tiles = dataclasses.replace(_tiles(f_model, K), share_compensated=True)
    anchors = _anchors(G, M, K, repeat=True)
    first = _check(f_model, f_teacher, anchors, 0.5, tiles=tiles)
    _assert_repeats(first, f_model, f_teacher, anchors, 0.5, calls=1, tiles=tiles)


def test_long_row_ranges_are_compensated():
    """The tiles compensate the anchor share's sums for fp32 features whose sums run over more
    than 64 steps (the most rows the grids hold), not for short ones, nor for 16-bit features
    (the benchmark shapes, the most rows)."""
    gpu = Target(gpu=True, tma=True, multiprocessors=132)

    def compensated(G, M, C, K, dtype):
        return relation_loss_tiles(G, M, C, K, dtype, dtype, gpu).share_compensated

    assert compensated(1, 1 << 21, 8, 4, torch.float32)
    assert not compensated(8, 2048, 64, 4, torch.float32)
    for G, M, C, K in [(1, 28800, 1024, 512), (8, 3600, 1024, 256), (1, 1 << 21, 8, 4)]:
        assert not compensated(G, M, C, K, torch.bfloat16), (G, M, C, K)


def test_heavily_repeated_anchors():
    """Every slot of group 0 is the same row; group 1 has repeats scattered among others."""
    G, M, C1, C2, K = 2, 50, 48, 24, 12
    f_model, f_teacher = _features(G, M, C1, C2, torch.float32)
    anchors = torch.tensor([[7] * K, [3, 9, 3, 40, 9, 9, 0, 3, 41, 0, 5, 40]], device=DEVICE)
    _check(f_model, f_teacher, anchors, 0.5)


def test_zero_rows_follow_the_clamp():
    """Zero rows (one of them an anchor) have zero cosines, no NaN; their gradient is the
    clamped normalisation's, ``dL/du / eps``, huge but finite, and matches the reference."""
    G, M, C1, C2, K = 2, 40, 48, 24, 9
    f_model, f_teacher = _features(G, M, C1, C2, torch.float32)
    anchors = _anchors(G, M, K)
    zero = torch.zeros(G, M, dtype=torch.bool, device=DEVICE)
    zero[0, anchors[0, 2]] = True
    zero[1, 5] = True
    zero[:, M - 1] = True
    f_model[zero] = 0.0
    f_teacher[0, 11] = 0.0
    f_teacher[1, anchors[1, 0]] = 0.0
    loss, grad = _check(f_model, f_teacher, anchors, 1.0, rows=~zero)
    assert torch.isfinite(loss) and torch.isfinite(grad).all()
    ref_loss, ref_grad = _loss_and_grad(reference.relation_loss, f_model.double(),
                                        f_teacher.double(), anchors, 1.0)
    assert_close("grad of zero rows", grad[zero], ref_grad[zero], atol=0.0, rtol=1e-4)


def test_non_contiguous_inputs():
    """Strided views (channel-strided model, transposed teacher, sliced anchors) are read in
    place, no copies needed."""
    G, M, C1, C2, K = 3, 37, 40, 24, 7
    f_model, f_teacher = _features(G, M, 2 * C1, C2, torch.float32)
    f_model = f_model[:, :, ::2]
    f_teacher = f_teacher.transpose(1, 2).contiguous().transpose(1, 2)
    anchors = _anchors(G, M, 2 * K)[:, ::2]
    assert not (f_model.is_contiguous() or f_teacher.is_contiguous() or anchors.is_contiguous())
    _check(f_model, f_teacher, anchors, 0.5)


@pytest.mark.parametrize("G,K", [(1, 7), pytest.param(3, 64, marks=pytest.mark.slow)])
def test_bitwise_deterministic(G, K):
    f_model, f_teacher = _features(G, 111, 80, 48, torch.float32)
    anchors = _anchors(G, 111, K, repeat=True)
    first = _triton(f_model, f_teacher, anchors, 0.5)
    _assert_repeats(first, f_model, f_teacher, anchors, 0.5)


@pytest.mark.parametrize("side", ["model", "teacher"])
def test_nan_in_gives_nan_out(side):
    f_model, f_teacher = _features(2, 37, 32, 24, torch.float32)
    (f_model if side == "model" else f_teacher)[1, 4, 3] = float("nan")
    loss, grad = _triton(f_model, f_teacher, _anchors(2, 37, 5), 1.0)
    assert torch.isnan(loss), f"loss is {loss.item()} with a NaN in f_{side}"
    assert torch.isnan(grad[1]).any(), f"no NaN in the gradient of group 1 (NaN in f_{side})"
    assert not torch.isnan(grad[0]).any(), "NaN leaked into group 0"


def test_float64_is_rejected():
    f_model, f_teacher = _features(1, 8, 16, 16, torch.float64)
    with pytest.raises(TypeError, match="^f_model: .*float64"):
        _triton_loss(f_model, f_teacher, _anchors(1, 8, 2))


def test_no_grad_mode_and_constant_teacher():
    f_model, f_teacher = _features(1, 37, 32, 24, torch.float32)
    anchors = _anchors(1, 37, 5)
    with torch.no_grad():
        loss = _triton_loss(f_model, f_teacher, anchors)
    ref = reference.relation_loss(f_model.double(), f_teacher.double(), anchors)
    assert_close("loss under no_grad", loss, ref, atol=1e-6)
    f = f_model.clone().requires_grad_()
    t = f_teacher.clone().requires_grad_()
    grad_f, grad_t = torch.autograd.grad(_kernel_loss(f, t, anchors), (f, t),
                                         allow_unused=True)
    assert grad_t is None, "the teacher is a constant and must get no gradient"
    assert grad_f is not None and torch.isfinite(grad_f).all()


@pytest.mark.slow
def test_opcheck():
    f_model, f_teacher = _features(2, 37, 32, 24, torch.float32)
    anchors = _anchors(2, 37, 5, repeat=True)
    f = f_model.clone().requires_grad_()
    fwd = torch.ops.paiworld.relation_loss_fwd.default
    torch.library.opcheck(fwd, (f_model, f_teacher, anchors, 0.5, False))
    # With with_grad the op's gradient output is scaled in place by its backward, so AOT's
    # check, which hands every output back to the caller, rejects it; relation_loss returns
    # only the loss, and test_compiles_as_one_opaque_op compiles forward + backward with AOT
    # and inductor instead.
    torch.library.opcheck(fwd, (f, f_teacher, anchors, 0.5, True),
                          test_utils=("test_schema", "test_autograd_registration",
                                      "test_faketensor"))
    _, grad = torch.ops.paiworld.relation_loss_fwd(f_model, f_teacher, anchors, 0.5, True)
    torch.library.opcheck(torch.ops.paiworld.relation_loss_bwd.default,
                          (torch.tensor(2.0, device=DEVICE), grad))


# The second case splits the anchor share's rows (its state holds the split's tickets).
@pytest.mark.parametrize("backend,dynamic,G,M,C1,K,split", [
    ("aot_eager", False, 2, 37, 32, 5, 1),
    pytest.param("inductor", True, 1, 211, 80, 7, 2,
                 marks=[_INTERPRETER_SPLIT, pytest.mark.slow])])
def test_compiles_as_one_opaque_op(backend, dynamic, G, M, C1, K, split):
    f_model, f_teacher = _features(G, M, C1, 24, torch.float32)
    anchors = _anchors(G, M, K)
    assert _tiles(f_model, K).share_split == split

    def step(f, t, a):
        return 3.0 * _triton_loss(f, t, a, beta=0.5)

    compiled = torch.compile(step, backend=backend, fullgraph=True, dynamic=dynamic)
    f = f_model.clone().requires_grad_()
    loss = compiled(f, f_teacher, anchors)
    (grad,) = torch.autograd.grad(loss, f)
    f_eager = f_model.clone().requires_grad_()
    eager = step(f_eager, f_teacher, anchors)
    (grad_eager,) = torch.autograd.grad(eager, f_eager)
    assert torch.equal(loss, eager) and torch.equal(grad, grad_eager)


def test_no_gradient_sized_temporaries():
    """Forward + backward allocate one f_model-sized tensor, the gradient (which holds h in
    between), and nothing else of that size (e.g. no zero gradients for state outputs), on the
    eager path and through the custom ops: the CPU side of the memory check below."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class Record(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.big = []

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            outs = out if isinstance(out, (tuple, list)) else (out,)
            # New tensors only: in-place ops (the interpreter's set_/copy_ of its buffers)
            # allocate nothing.
            if not str(func).startswith("paiworld.") and not func._opname.endswith("_"):
                self.big += [str(func) for o in outs
                             if isinstance(o, torch.Tensor) and o.numel() >= f.numel()]
            return out

    f_model, f_teacher = _features(2, 37, 32, 24, torch.float32)
    anchors = _anchors(2, 37, 5)
    f = f_model.clone().requires_grad_()
    with Record() as rec:
        loss = _triton_loss(f, f_teacher, anchors)
        torch.autograd.grad(loss, f)
    assert rec.big == ["aten.empty.memory_format"], f"f_model-sized tensors: {rec.big}"
    with Record() as rec:
        loss = torch.ops.paiworld.relation_loss_fwd(f, f_teacher, anchors, 1.0, True)[0]
        torch.autograd.grad(loss, f)
    assert not rec.big, f"f_model-sized tensors besides the ops': {rec.big}"


def test_second_backward_raises():
    """The backward scales the forward's gradient in place: a retained graph cannot run it
    twice."""
    f_model, f_teacher = _features(1, 37, 32, 24, torch.float32)
    f = f_model.clone().requires_grad_()
    loss = _triton_loss(f, f_teacher, _anchors(1, 37, 5))
    torch.autograd.grad(loss, f, retain_graph=True)
    with pytest.raises(RuntimeError, match="runs once per forward"):
        torch.autograd.grad(loss, f)


@pytest.mark.slow
@pytest.mark.parametrize("target,shapes", [
    ("relation_loss", ptxas_report.RELATION_BENCH_SHAPES),
    ("relation_loss_edges", ptxas_report.RELATION_EDGE_SHAPES),
])
def test_gpu_tiles_compile_for_sm90(target, shapes):
    """The fixed GPU tiles of the four kernels compile for sm_90 within a block's shared
    memory (compiled here with Triton's ptxas, nothing run): at both benchmark shapes,
    and on the paths those skip (a few slots, h in its own buffer, h streamed; each feature
    dtype), where the interpreter runs tile shapes the compiler rejects (a ``tl.dot``
    reduction under 16)."""
    run, lines = ptxas_report_run(target)
    assert run.returncode == 0 and len(lines) == 4 * len(shapes), (
        run.stdout + run.stderr[-4000:])


def test_dispatch_relation_loss():
    f_model, f_teacher = _features(3, 37, 40, 24, torch.float32)
    anchors = _anchors(3, 37, 7, repeat=True)

    def run(backend):
        return _loss_and_grad(lambda f, t, a, beta: ops.relation_loss(f, t, a, beta=beta,
                                                                      backend=backend),
                              f_model, f_teacher, anchors, 0.5)

    (loss, grad), (ref_loss, ref_grad) = run("triton"), run("reference")
    assert_close("loss", loss, ref_loss, atol=1e-6)
    assert_close("grad", grad, ref_grad, atol=1e-5, rtol=1e-4)


def test_dispatch_latent_3d_repa_loss():
    """Same generator seed, same anchors: both terms and the gradient match the reference."""
    B, T, N, C1, C2 = 2, 3, 37, 40, 24
    f_model, f_teacher = _features(B, T * N, C1, C2, torch.float32)

    def run(backend):
        gen = torch.Generator(device=DEVICE).manual_seed(1234)
        f = f_model.clone().requires_grad_()
        loss, parts = ops.latent_3d_repa_loss(f, f_teacher, num_frames=T, spatial_anchors=8,
                                              temporal_anchors=16, beta=0.5, generator=gen,
                                              backend=backend)
        (grad,) = torch.autograd.grad(loss, f)
        return loss.detach(), {k: v.detach() for k, v in parts.items()}, grad

    loss, parts, grad = run("triton")
    ref_loss, ref_parts, ref_grad = run("reference")
    assert_close("loss", loss, ref_loss, atol=1e-6)
    for key in ("spatial", "temporal"):
        assert_close(key, parts[key], ref_parts[key], atol=1e-6)
    scale = ref_grad.abs().max().item()
    assert_close("grad", grad, ref_grad, atol=1e-5 * scale, rtol=1e-4)


# ---------------------------------------------------------------------------------------------
# GPU: bfloat16 at the benchmark shapes, float16/float32 and DA3-Giant-wide teachers
# ---------------------------------------------------------------------------------------------
GPU_CASES = [
    (1, 28800, 1024, 1024, 512, torch.bfloat16, 1.0),   # temporal (8 frames x 3600 tokens)
    (8, 3600, 1024, 1024, 256, torch.bfloat16, 1.0),    # spatial (one group per frame)
    (2, 3600, 1024, 3072, 256, torch.bfloat16, 0.1),    # DA3-Giant concatenated teacher
    (1, 4099, 3072, 768, 100, torch.bfloat16, 0.0),     # wide model features, L1
    (3, 1111, 256, 384, 64, torch.float16, 0.5),
    (3, 1111, 256, 384, 64, torch.float32, 0.5),
    (1, 4099, 256, 128, 1500, torch.bfloat16, 0.5),    # h streamed in anchor blocks
]


@pytest.mark.gpu
@pytest.mark.parametrize("G,M,C1,C2,K,dtype,beta", GPU_CASES)
def test_gpu_matches_reference(G, M, C1, C2, K, dtype, beta):
    device = torch.device("cuda")
    f_model, f_teacher = _features(G, M, C1, C2, dtype, device=device)
    anchors = _anchors(G, M, K, repeat=True, device=device)
    _check(f_model, f_teacher, anchors, beta)


@pytest.mark.gpu
@pytest.mark.parametrize("G,M,K", [(1, 28800, 512), (8, 3600, 256)])
def test_gpu_extra_memory_under_a_tenth_of_f_model(G, M, K):
    """At the benchmark shapes, forward + backward allocate, beyond the inputs and the
    returned gradient, less than 10% of ``f_model``'s bytes."""
    device = torch.device("cuda")
    f_model, f_teacher = _features(G, M, 1024, 1024, torch.bfloat16, device=device)
    anchors = _anchors(G, M, K, device=device)
    f = f_model.requires_grad_()
    torch.cuda.synchronize(device)
    torch.cuda.reset_peak_memory_stats(device)
    before = torch.cuda.memory_allocated(device)
    loss = _triton_loss(f, f_teacher, anchors)
    (grad,) = torch.autograd.grad(loss, f)
    torch.cuda.synchronize(device)
    extra = torch.cuda.max_memory_allocated(device) - before - grad.numel() * grad.element_size()
    budget = 0.1 * f.numel() * f.element_size()
    assert extra < budget, f"extra peak {extra / 2**20:.2f} MiB >= {budget / 2**20:.2f} MiB"


@pytest.mark.gpu
def test_gpu_bitwise_deterministic():
    device = torch.device("cuda")
    for G, M, C, K in [(1, 28800, 1024, 512), (8, 3600, 1024, 256), (1, 4099, 256, 1500)]:
        f_model, f_teacher = _features(G, M, C, C, torch.bfloat16, device=device)
        anchors = _anchors(G, M, K, repeat=True, device=device)
        first = _triton(f_model, f_teacher, anchors, 1.0)
        _assert_repeats(first, f_model, f_teacher, anchors, 1.0, calls=3, label=f"G={G} K={K}: ")


@pytest.mark.gpu
@pytest.mark.parametrize("G,M,K,forced", [(1, 28800, 512, False), (8, 3600, 256, True)])
def test_gpu_anchor_share_split(G, M, K, forced):
    """The anchor share with its rows split over programs: the tiles split (the temporal shape
    by default; the spatial one, 8 groups of tickets, with tiles chosen for a GPU of 1024
    multiprocessors), the result matches float64 and repeats bitwise over 4 calls (the
    programs run concurrently here, unlike in the interpreter)."""
    device = torch.device("cuda")
    f_model, f_teacher = _features(G, M, 1024, 1024, torch.bfloat16, device=device)
    target = target_of(device)
    if forced:
        target = Target(gpu=True, tma=target.tma, multiprocessors=1024)
    tiles = _tiles(f_model, K, target)
    assert tiles.share_split > 1, tiles
    anchors = _anchors(G, M, K, repeat=True, device=device)
    first = _check(f_model, f_teacher, anchors, 1.0, tiles=tiles)
    _assert_repeats(first, f_model, f_teacher, anchors, 1.0, calls=3, label=f"G={G} K={K}: ",
                    tiles=tiles)


def _most_rows(G, M, C, K, dtype):
    """The row limit the launch grids give: 65535 programs of the smallest row block."""
    t = relation_loss_tiles(G, M, C, K, dtype, dtype, target_of(torch.device(DEVICE)))
    return 65535 * min(t.norm_rows, t.fwd_rows, t.row_rows)


def test_rows_past_the_grid_limit_are_a_clear_error():
    """More rows per group than the grids hold: a ValueError naming f_model, no launch."""
    M = _most_rows(1, 1 << 21, 2, 4, torch.float32) + 1
    f, t = torch.randn(1, M, 2, device=DEVICE), torch.randn(1, M, 2, device=DEVICE)
    anchors = torch.zeros(1, 4, dtype=torch.long, device=DEVICE)
    with pytest.raises(ValueError, match=r"^f_model: .* at most \d+ rows per group"):
        ops.relation_loss(f, t, anchors, backend="triton")


@pytest.mark.gpu
def test_gpu_rows_at_the_grid_limit():
    """The most rows the grids hold run, loss and gradient, as the reference."""
    M = _most_rows(1, 1 << 21, 8, 4, torch.float32)
    f = torch.randn(1, M, 8, device=DEVICE, requires_grad=True)
    t = torch.randn(1, M, 8, device=DEVICE)
    anchors = torch.randint(0, M, (1, 4), device=DEVICE)
    loss = ops.relation_loss(f, t, anchors, backend="triton")
    (grad,) = torch.autograd.grad(loss, f)
    f64 = f.detach().double().requires_grad_()
    ref = reference.relation_loss(f64, t.double(), anchors)
    (ref_grad,) = torch.autograd.grad(ref, f64)
    f32 = f.detach().clone().requires_grad_()
    base = reference.relation_loss(f32, t, anchors)
    (base_grad,) = torch.autograd.grad(base, f32)
    assert_flash_close("loss", loss, ref, base, factor=2.0, atol=1e-7)
    # Each row's gradient is about 1/M: the absolute slack is scaled to it.
    assert_flash_close("grad", grad, ref_grad, base_grad, factor=3.0, atol=1e-3 / M)
