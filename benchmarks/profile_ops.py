"""Where an op's time goes on the GPU: per-kernel device time, host launch time, and the median.

    python -m benchmarks.profile_ops relation_loss attention rotary attention_masked \
        gluon_backward auto_rope             # all: the default (gluon_backward on sm_90 only)
    python -m benchmarks.profile_ops --host relation_loss      # + the host side in detail

For each target (a fwd+bwd call at the benchmark shape) it prints the median time from
``do_bench``, the host time one call takes to enqueue its launches (no synchronisation: when
this is close to the median, launch overhead, not the kernels, sets the time), and the device
time of every kernel from ``torch.profiler``, per call. ``--host`` adds the host cost of the
pieces a call is made of (an allocation, a small torch op, empty Triton launches, an autograd
round trip), the host time with Triton's launches stubbed out (what PyTorch, autograd and the
launchers' own Python cost; the difference is Triton's argument binding and launch) and a
cProfile of the real calls.
Diagnostic only; the numbers that go into ``RESULTS.md`` come from ``python -m benchmarks.run``.
"""
from __future__ import annotations

import argparse
import collections
import contextlib
import time

import torch
import triton
import triton.language as tl
from torch.profiler import ProfilerActivity, profile
from triton.runtime.jit import JITFunction
from triton.testing import do_bench

from benchmarks import bench_cross_view_attention, bench_geo_rope, bench_relation_loss


def _relation_targets(device):
    from paiworld.kernels.relation_loss.op import relation_loss

    out = {}
    for label, G, M, C, K in (("temporal", 1, 28800, 1024, 512), ("spatial", 8, 3600, 1024, 256)):
        f_model, f_teacher, anchors = bench_relation_loss._inputs(G, M, C, C, K, torch.bfloat16,
                                                                  device)
        out[f"relation_loss {label}"] = bench_relation_loss._fwd_bwd(relation_loss, f_model,
                                                                     f_teacher, anchors)
    return out


def _attention_targets(device):
    from paiworld.kernels.attention.op import cross_view_attention

    B, S, H, D, V = 8, 3600, 40, 128, 3
    q, k, v = (torch.randn(B, S, H, D, device=device, dtype=torch.bfloat16, requires_grad=True)
               for _ in range(3))
    dout = torch.randn_like(q)

    def fwd():
        with torch.no_grad():
            return cross_view_attention(q, k, v, num_views=V)

    def fwd_bwd():
        out = cross_view_attention(q, k, v, num_views=V)
        return torch.autograd.grad(out, (q, k, v), dout)

    shape = f"B{B} H{H} S{S} D{D}"
    return {f"attention fwd {shape}": fwd, f"attention fwd+bwd {shape}": fwd_bwd}


def _rotary_targets(device):
    """The rotary benchmarks' backward cases: the Geo-RoPE q+k backward alone (one graph
    replayed, as ``bench_geo_rope`` times it) and the fused RMSNorm + RoPE forward+backward."""
    from paiworld import ops
    from paiworld.kernels.geo_rope.op import geo_rope_qk

    q, k, geo = bench_geo_rope._inputs(8, 3, 1200, 40, 128, torch.bfloat16, device, False)
    geo_bwd = bench_geo_rope._backward_fn(geo_rope_qk, q, k, geo, 3, True)
    q, k = (x.detach().requires_grad_() for x in (q, k))
    weights = [torch.ones(128, device=device, requires_grad=True) for _ in range(2)]
    grads = [torch.randn_like(q) for _ in range(2)]

    def norm_rope_fwd_bwd():
        out = ops.qk_norm_rope(q, k, *weights, rays=geo[0], pose=geo[1], num_views=3,
                               backend="triton")
        return torch.autograd.grad(out, (q, k, *weights), grads)

    shape = "B8 S3600 H40 D128"
    return {f"geo_rope_qk bwd {shape}": geo_bwd,
            f"qk_norm_rope Geo-RoPE fwd+bwd {shape}": norm_rope_fwd_bwd}


def _masked_attention_targets(device):
    """Block-causal frames (the masks benchmark's shape: B 1, 8 frames x 3600 tokens, H 40 /
    H_kv 8, D 128), forward+backward, masked and full: which kernel loses the density."""
    from paiworld.kernels.attention.op import cross_view_attention

    S, H, H_kv, D = 8 * 3600, 40, 8, 128
    q = torch.randn(1, S, H, D, device=device, dtype=torch.bfloat16, requires_grad=True)
    k, v = (torch.randn(1, S, H_kv, D, device=device, dtype=torch.bfloat16, requires_grad=True)
            for _ in range(2))
    dout = torch.randn_like(q)

    def fwd_bwd(**mask):
        def run():
            out = cross_view_attention(q, k, v, num_views=1, **mask)
            return torch.autograd.grad(out, (q, k, v), dout)
        return run

    shape = f"B1 H{H}/{H_kv} S{S} D{D}"
    return {f"causal frames fwd+bwd {shape}": fwd_bwd(group_size=3600, causal_groups=True),
            f"full fwd+bwd {shape}": fwd_bwd()}


def _gluon_backward_targets(device):
    """The Gluon backward (ws, B 8, H 40, S 3600, D 128, q and k given rotated) with dq and dk
    turned back by Geo-RoPE in its epilogues, followed by the Geo-RoPE kernel instead
    (``tune_attention_gluon_backward.geo_rope_backwards``), and without Geo-RoPE: which kernel
    carries the differences. Nothing on other cards."""
    if torch.cuda.get_device_capability(device) != (9, 0):
        return {}
    from benchmarks.tune_attention_gluon_backward import geo_rope_backwards
    from paiworld.kernels.attention_gluon.backward_launch import gluon_attention_backward
    from paiworld.kernels.attention_gluon.launch import gluon_attention_forward

    B, S, H, D = 8, 3600, 40, 128
    q, k, v, dout = (torch.randn(B, S, H, D, device=device, dtype=torch.bfloat16)
                     for _ in range(4))
    out, lse = gluon_attention_forward(q, k, v, D ** -0.5)
    epilogue, then_kernel = geo_rope_backwards(q, k, v, dout, out, lse, D ** -0.5)
    shape = f"B{B} H{H} S{S} D{D}"
    return {f"gluon bwd, Geo-RoPE in the epilogues {shape}": epilogue,
            f"gluon bwd, then the Geo-RoPE kernel {shape}": then_kernel,
            f"gluon bwd, no Geo-RoPE {shape}": lambda: gluon_attention_backward(
                dout, q, k, v, out, lse, D ** -0.5)}


def _auto_rope_targets(device):
    """Forward+backward through autograd at the cross-view benchmark's two head dims (3 views,
    bf16): its peers ``auto`` and the Triton backend with Geo-RoPE, the Triton backend and SDPA
    cuDNN without it: which kernels carry the differences (the rotation's passes, copies, the
    backward's own kernels)."""
    out = {}
    for B, S, H, D in ((8, 3600, 40, 128), (16, 3072, 16, 64)):
        q, k, geo = bench_geo_rope._inputs(B, 3, S // 3, H, D, torch.bfloat16, device, False)
        q, k, v = (x.requires_grad_() for x in (q, k, torch.randn_like(q)))
        dout = torch.randn_like(q)
        peers = bench_cross_view_attention._peers(device, 3, geo)
        for name in ("auto + Geo-RoPE", "triton fused + Geo-RoPE", "triton plain (no rope)",
                     "sdpa cudnn (no rope)"):
            def fwd_bwd(fn=peers[name], q=q, k=k, v=v, dout=dout):
                return torch.autograd.grad(fn(q, k, v), (q, k, v), dout)
            out[f"{name} fwd+bwd B{B} H{H} S{S} D{D}"] = fwd_bwd
    return out


TARGETS = {"relation_loss": _relation_targets, "attention": _attention_targets,
           "rotary": _rotary_targets, "attention_masked": _masked_attention_targets,
           "gluon_backward": _gluon_backward_targets, "auto_rope": _auto_rope_targets}


def host_ms(fn, iters: int = 10) -> float:
    """Host milliseconds one call takes to return, without synchronising inside the loop."""
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(iters):
        fn()
    host = (time.perf_counter() - t0) * 1e3 / iters
    torch.cuda.synchronize()
    return host


@contextlib.contextmanager
def triton_launches_stubbed():
    """Every Triton launch returns at once, enqueueing nothing (outputs stay unwritten): the JIT
    path, and the launch caches' replays, which take the JIT path meanwhile."""
    from paiworld.kernels import _launch

    run = JITFunction.run
    JITFunction.run = lambda self, *args, grid, warmup, **kwargs: None
    try:
        with _launch.jit_launches_only():
            yield
    finally:
        JITFunction.run = run


def host_profile(name, fn, iters: int = 20, top: int = 25) -> None:
    """cProfile of ``iters`` calls: where the host time of enqueueing the launches goes."""
    import cProfile
    import pstats

    fn()
    with triton_launches_stubbed():
        stubbed = host_ms(fn, iters)
    print(f"\n## {name}: host {host_ms(fn, iters):.3f} ms/call, {stubbed:.3f} ms/call with the "
          f"Triton launches stubbed")
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(iters):
        fn()
    prof.disable()
    torch.cuda.synchronize()
    print(f"\n## {name}: host profile of {iters} calls (tottime, top {top})")
    pstats.Stats(prof).sort_stats("tottime").print_stats(top)


@triton.jit
def _noop_kernel(x_ptr, n):
    """Writes nothing (the program exits at once): launches of it cost only host time."""
    if n < 0:
        tl.store(x_ptr, 0.0)


@triton.jit
def _noop_kernel_wide(p0, p1, p2, p3, p4, p5, p6, p7, n0, n1, n2, n3, n4, n5, n6, n7, n8, n9,
                      n10, n11, n12, n13, n14, n15, x0, x1, x2, B0: tl.constexpr,
                      B1: tl.constexpr, B2: tl.constexpr):
    """As ``_noop_kernel`` with 27 arguments and 3 constexprs, about what each relation-loss
    kernel takes."""
    if n0 < 0:
        tl.store(p0, 0.0)


def _enter_exit(ctx) -> None:
    with ctx:
        pass


def host_pieces(iters: int = 200) -> None:
    """Host microseconds of the pieces a fused op's call is made of, on this machine."""
    dev = torch.device("cuda")
    x = torch.zeros(1024, device=dev)
    wide = dict(B0=128, B1=64, B2=32)
    wide_args = (*([x] * 8), *range(1, 17), 1.0, 0.5, 2.0)
    # The compiled kernel that the JIT launch resolves to, launched without the JIT's argument
    # binding, specialisation and cache lookup (what a launch cache in the launchers would skip).
    compiled = _noop_kernel_wide[(1,)](*wide_args, **wide)
    stream = torch.cuda.current_stream().cuda_stream
    direct = (1, 1, 1, stream, compiled.function, compiled.packed_metadata, None, None, None,
              *wide_args, *wide.values())
    pieces = {
        "torch.empty (1024 fp32)": lambda: torch.empty(1024, device=dev),
        "x.sum() (1024 fp32)": lambda: x.sum(),
        "triton launch, 2 args": lambda: _noop_kernel[(1,)](x, 1),
        "triton launch, 27 args + 3 constexpr": lambda: _noop_kernel_wide[(1,)](
            *wide_args, **wide),
        "CompiledKernel.run of the same, direct": lambda: compiled.run(*direct),
        "torch.cuda.device(x.device) enter + exit": lambda: _enter_exit(torch.cuda.device(
            x.device)),
    }

    class _Noop(torch.autograd.Function):
        @staticmethod
        def forward(ctx, t):
            return t.sum()

        @staticmethod
        def backward(ctx, g):
            return g.expand(1024)

    leaf = torch.zeros(1024, device=dev, requires_grad=True)
    pieces["autograd.Function (sum) + autograd.grad"] = lambda: torch.autograd.grad(
        _Noop.apply(leaf), leaf)
    print("\n## host pieces (us per call, no synchronisation)")
    for name, fn in pieces.items():
        print(f"  {host_ms(fn, iters) * 1e3:8.1f} us  {name}")


def profile_one(name, fn, iters: int = 10) -> None:
    fn()
    torch.cuda.synchronize()
    median = do_bench(fn, warmup=25, rep=100, return_mode="median")
    host = host_ms(fn, iters)
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        for _ in range(iters):
            fn()
        torch.cuda.synchronize()
    per_kernel = collections.defaultdict(lambda: [0, 0.0])
    for evt in prof.events():
        if evt.device_type == torch.autograd.DeviceType.CUDA:
            per_kernel[evt.name][0] += 1
            per_kernel[evt.name][1] += evt.device_time
    busy = sum(t for _, t in per_kernel.values()) / iters / 1e3
    print(f"\n## {name}: median {median:.3f} ms, host enqueue {host:.3f} ms/call, "
          f"kernels busy {busy:.3f} ms/call")
    for kname, (calls, us) in sorted(per_kernel.items(), key=lambda kv: -kv[1][1]):
        print(f"  {us / iters / 1e3:8.3f} ms  {calls / iters:5.1f}x  {kname[:90]}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("targets", nargs="*", default=list(TARGETS))
    parser.add_argument("--host", action="store_true", help="also cProfile the host side")
    args = parser.parse_args()
    device = torch.device("cuda")
    if args.host:
        host_pieces()
    for target in args.targets:
        for name, fn in TARGETS[target](device).items():
            profile_one(name, fn)
            if args.host:
                host_profile(name, fn)


if __name__ == "__main__":
    main()
