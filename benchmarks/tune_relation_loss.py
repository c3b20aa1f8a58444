"""Sweep the tile configs of the relation-loss kernels on the GPU and print the table.

    python -m benchmarks.tune_relation_loss
    TRITON_INTERPRET=1 python -m benchmarks.tune_relation_loss --smoke

At the benchmark shapes (bf16; temporal G 1, M 28800, K 512; spatial G 8, M 3600, K 256;
C1 = C2 = 1024) every variant of ``VARIANTS`` (overrides of the kernels' tile choices)
runs forward + backward: median ms (``do_bench``), the host time to enqueue one call, the
device time per kernel (``torch.profiler``) and the largest gradient difference to the first
variant (a broken config shows there).  The eager reference and ``torch.compile`` of it are
timed in the same run.  ``--smoke`` runs tiny shapes on the CPU interpreter to check the
script itself.  The winner goes into ``kernels/relation_loss/tiles.py``.
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import functools
import time

import torch

from benchmarks import bench_relation_loss
from benchmarks.harness import measure_ceilings
from paiworld import reference
from paiworld.kernels._target import target_of
from paiworld.kernels.relation_loss.op import relation_loss
from paiworld.kernels.relation_loss.tiles import relation_loss_tiles

# name -> fields of the default ``RelationLossTiles`` replaced (``dataclasses.replace``).
VARIANTS = {
    "base": {},
    "fwd 128x64": {"fwd_slots": 64},
    "fwd 64x64 w4": {"fwd_rows": 64, "fwd_slots": 64, "fwd_warps": 4},
    "share o64": {"share_cols": 64},
    "share a128 w8": {"share_slots": 128, "share_warps": 8},
    "norms c64": {"norm_cols": 64},
    "norms c256": {"norm_cols": 256},
    "norms r64": {"norm_rows": 64},
    "share split 1": {"share_split": 1},
    "share split 2": {"share_split": 2},
    "share w8": {"share_warps": 8},
    "row o64": {"row_cols": 64},
    "row m32 w4": {"row_rows": 32, "row_warps": 4},
    "row s2": {"row_stages": 2},
    "row m64 o128 s2": {"row_rows": 64, "row_cols": 128, "row_stages": 2},
}


def _median_ms(fn, device):
    if device.type == "cuda":
        from triton.testing import do_bench

        return do_bench(fn, warmup=25, rep=100, return_mode="median")
    fn()
    t0 = time.perf_counter()
    for _ in range(3):
        fn()
    return (time.perf_counter() - t0) / 3 * 1e3


def _kernel_times(fn, device, iters=5):
    if device.type != "cuda":
        return {}
    from torch.profiler import ProfilerActivity, profile

    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        for _ in range(iters):
            fn()
        torch.cuda.synchronize()
    out = collections.defaultdict(float)
    for evt in prof.events():
        if evt.device_type == torch.autograd.DeviceType.CUDA:
            out[evt.name.split("(")[0][:28]] += evt.device_time / iters / 1e3
    return out


def _host_ms(fn, device, iters=10):
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(iters):
        fn()
    host = (time.perf_counter() - t0) / iters * 1e3
    if device.type == "cuda":
        torch.cuda.synchronize()
    return host


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="tiny shapes on the CPU")
    parser.add_argument("--only", nargs="*", help="variant names to run (default: all)")
    args = parser.parse_args()
    device = torch.device("cpu" if args.smoke else "cuda")
    dtype = torch.float32 if args.smoke else torch.bfloat16
    shapes = ([("temporal", 1, 300, 64, 48), ("spatial", 3, 100, 64, 20)] if args.smoke else
              [("temporal", 1, 28800, 1024, 512), ("spatial", 8, 3600, 1024, 256)])
    names = args.only or list(VARIANTS)
    ceilings = measure_ceilings(device, quick=args.smoke)
    lines = [f"ceilings: copy {ceilings['copy_gbps']:.0f} GB/s, {ceilings['matmul_dtype']} "
             f"matmul {ceilings['matmul_tflops']:.0f} TFLOP/s"]
    for label, G, M, C, K in shapes:
        f_model, f_teacher, anchors = bench_relation_loss._inputs(G, M, C, C, K, dtype, device)
        flops = 2.0 * M * K * (C + C) * G + 4.0 * M * K * C * G
        nbytes = 3.0 * f_model.numel() * f_model.element_size()
        lines.append(f"{label}: FLOP floor {flops / ceilings['matmul_tflops'] / 1e9:.3f} ms, "
                     f"byte floor {nbytes / ceilings['copy_gbps'] / 1e6:.3f} ms")
        peers = {"eager": reference.relation_loss,
                 "compile": torch.compile(reference.relation_loss)}
        for name, impl in peers.items():
            fn = bench_relation_loss._fwd_bwd(impl, f_model, f_teacher, anchors)
            lines.append(f"{label:9s} {name:16s} {_median_ms(fn, device):8.3f} ms")
            print(lines[-1], flush=True)
        first = None
        base = relation_loss_tiles(G, M, C, K, dtype, dtype, target_of(device))
        for name in names:
            tiles = dataclasses.replace(base, **VARIANTS[name])
            impl = functools.partial(relation_loss, tiles=tiles)
            fn = bench_relation_loss._fwd_bwd(impl, f_model, f_teacher, anchors)
            try:
                (grad,) = fn()
            except Exception as err:  # a config that does not compile must not stop the sweep
                lines.append(f"{label:9s} {name:16s} ERROR {type(err).__name__}: "
                             f"{str(err).splitlines()[0][:100] if str(err) else ''}")
                print(lines[-1], flush=True)
                continue
            if first is None:
                first = grad.float()
            diff = (grad.float() - first).abs().max().item() / first.abs().max().item()
            ms = _median_ms(fn, device)
            host = f"{_host_ms(fn, device):6.3f}"
            if device.type == "cuda":
                torch.cuda.synchronize()
                torch.cuda.reset_peak_memory_stats()
                before = torch.cuda.memory_allocated()
                fn()
                torch.cuda.synchronize()
                extra = (torch.cuda.max_memory_allocated() - before) / 2**20 - grad.numel() * \
                    grad.element_size() / 2**20
                host += f" +{extra:.1f}MiB"
            kernels = " ".join(f"{k.strip('_')[:14]}={v:.3f}" for k, v in
                               sorted(_kernel_times(fn, device).items(), key=lambda kv: -kv[1]))
            lines.append(f"{label:9s} {name:16s} {ms:8.3f} ms host {host} "
                         f"rel.diff {diff:.1e} | {kernels}")
            print(lines[-1], flush=True)
    print("\n=== relation loss sweep ===")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
