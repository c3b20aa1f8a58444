"""Sweep the block shapes of the cross-view attention kernels on the GPU and print the table.

    python -m benchmarks.tune_cross_view_attention [--phase all] [--jobs 8]

``--phase compile`` compiles every candidate of the sweep in ``--jobs`` worker processes
(they fill Triton's disk cache); ``--phase warm`` runs every case of
``bench_cross_view_attention`` once (filling the compile caches before
``python -m benchmarks.run``) and prints the autotuner's picks with the registers, spills and
shared memory of each compiled variant; ``--phase time`` times the sweep one tile after the
other in one process: the forward kernel (on the path the tile policy picks), the dK/dV kernel
(dQ tile fixed) and the dQ kernel (dK/dV at its best), at B 8, H 40, S 3600, D 128 and B 16,
H 16, S 3072, D 64, bf16, next to SDPA cuDNN and flash measured in the same run; then the
fused kernels against Triton Geo-RoPE + SDPA (``backend="sdpa"``) at more shapes, which is
what the ``"auto"`` rule of ``paiworld.ops`` decides on. ``--phase all`` is compile, then
time. The winners feed ``kernels/attention/tiles.py``; ``benchmarks/tune_attention_paths.py``
compares the forward's descriptor (TMA) and pointer paths.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time

import torch
import torch.nn.functional as F

import paiworld
from paiworld import ops
from paiworld.kernels._target import target_of
from paiworld.kernels.attention import launch
from paiworld.kernels.attention.tiles import attention_tiles
from paiworld.kernels.geo_rope.launch import geo_rope_forward

# (B, V, L, H, D) by name.
SHAPES = {"B8 H40 S3600 D128": (8, 3, 1200, 40, 128), "B16 H16 S3072 D64": (16, 3, 1024, 16, 64)}
# Extra shapes for the routes (fused kernel vs Triton Geo-RoPE + SDPA), with geometry.
ROUTE_SHAPES = {**SHAPES, "B8 H40 S1200 D128": (8, 3, 400, 40, 128),
                "B4 H16 S3600 D256": (4, 3, 1200, 16, 256),
                "B32 H16 S113 D64": (32, 1, 113, 16, 64)}
# (BLOCK_M, BLOCK_N, num_warps, num_stages); for dkdv BLOCK_N is the program's key block.
SWEEP = {
    "fwd": [(128, 128, 8, 2), (128, 128, 8, 3), (128, 64, 4, 3), (128, 64, 4, 4),
            (128, 64, 8, 3), (128, 64, 8, 4), (64, 64, 4, 3), (128, 128, 4, 2), (64, 128, 4, 3)],
    "dkdv": [(64, 128, 8, 3), (64, 128, 8, 2), (64, 128, 8, 4), (32, 128, 4, 3),
             (32, 128, 8, 3), (64, 64, 4, 3), (64, 64, 4, 2), (32, 64, 4, 3), (128, 128, 8, 2),
             (64, 128, 4, 2)],
    "dq": [(128, 64, 8, 3), (128, 64, 8, 2), (128, 64, 8, 4), (64, 64, 4, 3), (128, 32, 4, 3),
           (128, 32, 8, 4), (128, 128, 8, 2), (64, 128, 4, 2), (64, 32, 4, 4)],
}
# The tiles the other kernels of a pass keep while one kernel is swept.
DEFAULT = {"fwd": (128, 64, 4, 3), "dkdv": (64, 128, 8, 3), "dq": (128, 64, 8, 3)}


def tiles_for(x, picks: dict, tma: bool | None = None):
    """The default tiles of ``x``'s problem with one fixed tile per kernel (``picks``: kind ->
    tile; the forward's pick serves both of its paths); ``tma`` forces the forward's path where
    the inputs allow it (Geo-RoPE included), None keeps the policy's."""
    base = attention_tiles(x["q"].shape[-1], x["q"].dtype, x["geo"][0] is not None,
                           target_of(x["q"].device))
    fixed = {kind: (tile,) for kind, tile in picks.items()}
    if "fwd" in picks:
        fixed["fwd_tma"] = (picks["fwd"],)
    return dataclasses.replace(base, **fixed, **({} if tma is None else {"tma": tma}))


def inputs(name: str, geometry: bool, layout: str = "bshd"):
    """Random bf16 q, k, v, dout ``(B, S, H, D)`` (``layout`` "packed": slices of one
    (B, S, 3, H, D) qkv; "bhsd": transposed views of (B, H, S, D) tensors), geometry if asked."""
    B, V, L, H, D = ROUTE_SHAPES[name]
    S = V * L
    dev = torch.device("cuda")
    if layout == "packed":
        q, k, v = torch.randn(B, S, 3, H, D, device=dev, dtype=torch.bfloat16).unbind(2)
    elif layout == "bhsd":
        q, k, v = (torch.randn(B, H, S, D, device=dev, dtype=torch.bfloat16).transpose(1, 2)
                   for _ in range(3))
    else:
        q, k, v = (torch.randn(B, S, H, D, device=dev, dtype=torch.bfloat16) for _ in range(3))
    do = torch.randn(B, S, H, D, device=dev, dtype=torch.bfloat16)
    geo = (None,) * 4
    if geometry:
        rays = F.normalize(torch.randn(B, S, 3, device=dev), dim=-1)
        pose = torch.randn(B, V, 12, device=dev)
        geo = (rays, pose, *paiworld.geo_rope_frequencies(D, device=dev))
    return dict(q=q, k=k, v=v, do=do, geo=geo, V=V, scale=D ** -0.5,
                flops=4.0 * B * H * S * S * D)


def fwd_call(x, tiles=None, save=False):
    return lambda: launch.attention_forward(x["q"], x["k"], x["v"], *x["geo"], x["V"], True,
                                            x["scale"], save, tiles)


def bwd_call(x, tiles=None):
    out, lse, q_rot, k_rot = launch.attention_forward(x["q"], x["k"], x["v"], *x["geo"], x["V"],
                                                      True, x["scale"], True, tiles)
    if x["geo"][0] is None:
        q_rot, k_rot = x["q"], x["k"]
    return lambda: launch.attention_backward(x["do"], None, q_rot, k_rot, x["v"], out, lse,
                                             *x["geo"], x["V"], True, x["scale"], tiles)


def run_one(x, kind, tile, best):
    tiles = tiles_for(x, {**best, kind: tile})
    return fwd_call(x, tiles) if kind == "fwd" else bwd_call(x, tiles)


def jobs():
    """Every (shape, kind, tile) the timing phase runs, in a fixed order."""
    return [(name, kind, tile) for name in SHAPES for kind in ("fwd", "dkdv", "dq")
            for tile in SWEEP[kind]]


def compile_part(part: int, parts: int) -> None:
    cache = {}
    for i, (name, kind, tile) in enumerate(jobs()):
        if i % parts != part:
            continue
        x = cache.setdefault(name, inputs(name, False))
        try:
            run_one(x, kind, tile, DEFAULT)()
        except Exception as err:  # out of resources etc.: the timing phase reports it
            print(f"compile {name} {kind} {tile}: {type(err).__name__}", flush=True)
    torch.cuda.synchronize()


def tool_parser(doc: str) -> argparse.ArgumentParser:
    """The arguments both attention sweeps take: worker processes for the parallel compile,
    the worker's part (set by the sweep for its workers), and the output directory."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=8)
    parser.add_argument("--compile-part", type=int, default=None)
    parser.add_argument("--out", default=os.environ.get("OUT", "/tmp"))
    return parser


def parallel_compile(phase_module: str, jobs_: int) -> None:
    """``--compile-part i`` of ``phase_module`` in ``jobs_`` processes at once."""
    procs = [subprocess.Popen([sys.executable, "-m", phase_module, "--jobs", str(jobs_),
                               "--compile-part", str(i)]) for i in range(jobs_)]
    for p in procs:
        p.wait()


def warm() -> None:
    from benchmarks.bench_cross_view_attention import cases

    for case in cases(torch.device("cuda"), False):
        try:
            case.fn()
        except Exception as err:
            print(f"{case.group} | {case.name}: {type(err).__name__} {str(err)[:120]}")
    torch.cuda.synchronize()
    for name, (_, _, _, _, D) in ROUTE_SHAPES.items():
        for rope in (False, True):
            tiles = attention_tiles(D, torch.bfloat16, rope, target_of(torch.device("cuda")))
            for kind in ("fwd", "fwd_tma", "dkdv", "dq"):
                tuner, _ = launch._launchable(kind, getattr(tiles, kind))
                for key, cfg in getattr(tuner, "cache", {}).items():
                    print(f"{name} {kind} autotune {key[:3]} -> {cfg}", flush=True)
    for fn in {id(f): f for f in launch._KERNELS.values()}.values():
        for cache in fn.device_caches.values():
            for key, compiled in cache[0].items():
                print(f"{fn.__name__} warps {compiled.metadata.num_warps} stages "
                      f"{compiled.metadata.num_stages} regs {compiled.n_regs} spills "
                      f"{compiled.n_spills} smem {compiled.metadata.shared} "
                      f"{str(key)[-150:]}", flush=True)


def ms(fn):
    from triton.testing import do_bench

    return float(do_bench(fn, warmup=25, rep=100, return_mode="median"))


def sdpa_ms(x, backend, backward):
    from torch.nn.attention import SDPBackend, sdpa_kernel

    q, k, v = (t.detach().requires_grad_(backward) for t in (x["q"], x["k"], x["v"]))

    def fn():
        with sdpa_kernel([getattr(SDPBackend, backend)]):
            out = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2),
                                                 v.transpose(1, 2))
        if backward:
            torch.autograd.grad(out, (q, k, v), x["do"].transpose(1, 2))

    return ms(fn)


def sweep_shape(name: str) -> dict:
    """Time every tile of ``SWEEP`` at ``name`` (each kernel with the others at their best so
    far), the best tiles with and without Geo-RoPE, and SDPA in the same process."""
    x = inputs(name, False)
    fl = x["flops"]
    row = {}
    for be in ("CUDNN_ATTENTION", "FLASH_ATTENTION"):
        row[f"sdpa {be} fwd"] = sdpa_ms(x, be, False)
        row[f"sdpa {be} fwd+bwd"] = sdpa_ms(x, be, True)
    print(name, {k: f"{v:.3f} ms" for k, v in row.items()}, flush=True)
    best = dict(DEFAULT)
    for kind in ("fwd", "dkdv", "dq"):
        timings = {}
        for tile in SWEEP[kind]:
            try:
                timings[tile] = ms(run_one(x, kind, tile, best))
            except Exception as err:
                print(f"  {kind} {tile}: {type(err).__name__} {str(err)[:80]}", flush=True)
                continue
            rate = fl / timings[tile] / 1e9 * (1 if kind == "fwd" else 2.5)
            print(f"  {name} {kind} {tile}: {timings[tile]:.3f} ms "
                  f"({'fwd' if kind == 'fwd' else 'bwd'} {rate:.0f} TFLOP/s)", flush=True)
        best[kind] = min(timings, key=timings.get)
        row[f"sweep {kind}"] = {str(c): t for c, t in timings.items()}
    row["best"] = {k: list(v) for k, v in best.items()}
    xg = inputs(name, True)
    plain, rope = tiles_for(x, best), tiles_for(xg, best)
    row["triton plain fwd"] = ms(fwd_call(x, plain))
    row["triton plain bwd"] = ms(bwd_call(x, plain))
    row["triton rope fwd"] = ms(fwd_call(xg, rope))
    row["triton rope fwd save"] = ms(fwd_call(xg, rope, True))
    row["triton rope bwd"] = ms(bwd_call(xg, rope))
    row["geo_rope k only"] = ms(lambda: geo_rope_forward(xg["k"], None, *xg["geo"], xg["V"],
                                                         True, False))
    row["geo_rope qk"] = ms(lambda: geo_rope_forward(xg["q"], xg["k"], *xg["geo"], xg["V"],
                                                     True, False))
    for key in [k for k in row if k.startswith(("triton", "geo_rope"))]:
        mult = 2.5 if "bwd" in key else 1.0
        extra = f" {fl * mult / row[key] / 1e9:.0f} TFLOP/s" if "triton" in key else ""
        print(f"  {name} {key}: {row[key]:.3f} ms{extra}", flush=True)
    print(f"  {name} best {best}", flush=True)
    return row


def route_shape(name: str) -> dict:
    """The fused kernels (``backend="triton"``) against Triton Geo-RoPE + SDPA
    (``backend="sdpa"``), both with their default tiles, forward and forward+backward."""
    B, V, L, H, D = ROUTE_SHAPES[name]
    x = inputs(name, True)
    q, k, v = (t.detach().requires_grad_() for t in (x["q"], x["k"], x["v"]))
    kw = dict(num_views=V, rays=x["geo"][0], pose=x["geo"][1])
    row = {}
    for route in ("triton", "sdpa"):
        def f(route=route):
            with torch.no_grad():
                return ops.cross_view_attention(q, k, v, backend=route, **kw)

        def fb(route=route):
            return torch.autograd.grad(ops.cross_view_attention(q, k, v, backend=route, **kw),
                                       (q, k, v), x["do"])

        try:
            row[f"route {route} fwd"] = ms(f)
            row[f"route {route} fwd+bwd"] = ms(fb)
        except Exception as err:
            print(f"  {name} route {route}: {type(err).__name__} {str(err)[:120]}")
    print(f"  route {name}: " + ", ".join(f"{key[6:]} {val:.3f}" for key, val in row.items()),
          flush=True)
    return row


def main() -> int:
    parser = tool_parser(__doc__)
    parser.add_argument("--phase", choices=("compile", "warm", "time", "all"), default="all")
    args = parser.parse_args()
    if args.compile_part is not None:
        compile_part(args.compile_part, args.jobs)
        return 0
    t0 = time.time()
    if args.phase == "warm":
        warm()
        print(f"# warm {time.time() - t0:.0f}s", flush=True)
        return 0
    if args.phase in ("compile", "all"):
        parallel_compile("benchmarks.tune_cross_view_attention", args.jobs)
        print(f"# parallel compile: {time.time() - t0:.0f}s", flush=True)
        if args.phase == "compile":
            return 0
    print(f"# device {torch.cuda.get_device_name()}", flush=True)
    results = {name: sweep_shape(name) for name in SHAPES}
    for name in ROUTE_SHAPES:
        results.setdefault(name, {}).update(route_shape(name))
    with open(os.path.join(args.out, "tune_cross_view_attention.json"), "w") as f:
        json.dump(results, f, indent=1)
    print(f"# total {time.time() - t0:.0f}s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
