"""Sweep the block shapes of the cross-view attention kernels on the GPU and print the table.

    PYTHONPATH=. python benchmarks/tune_cross_view_attention.py [--phase all] [--jobs 8]

``--phase compile`` compiles every candidate config in ``--jobs`` worker processes (they fill
Triton's disk cache); ``--phase warm`` runs every case of bench_cross_view_attention once (filling
the compile caches before ``python -m benchmarks.run``) and prints the autotuner's picks with
the registers, spills and shared memory of each compiled variant; ``--phase time`` times the
sweep one config after the other in one process: the forward kernel, the dK/dV
kernel (dQ config fixed) and the dQ kernel (dK/dV at its best), at P1 (B 8, H 40, S 3600,
D 128) and P2 (B 16, H 16, S 3072, D 64), bf16, next to SDPA cuDNN measured in the same run.
The winners feed ``_CANDIDATES`` in ``kernels/cross_view_attention.py``.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import torch
import torch.nn.functional as F

import paiworld
from paiworld.kernels import cross_view_attention as cva

SHAPES = {"P1": (8, 3, 1200, 40, 128), "P2": (16, 3, 1024, 16, 64)}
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
# Extra shapes for the auto rule (fused kernel vs Triton Geo-RoPE + SDPA), with geometry.
ROUTE_SHAPES = {"P1": SHAPES["P1"], "P2": SHAPES["P2"], "M1": (8, 3, 400, 40, 128),
                "M2": (4, 3, 1200, 16, 256), "M3": (32, 1, 113, 16, 64)}
D256 = {"fwd": (128, 64, 8, 2), "dkdv": (64, 64, 8, 2), "dq": (64, 64, 8, 2)}
DEFAULT = {"fwd": (128, 64, 4, 3), "dkdv": (64, 128, 8, 3), "dq": (128, 64, 8, 3)}
_KERNELS = {"fwd": "_attn_fwd_kernel", "dkdv": "_attn_bwd_dkdv_kernel", "dq": "_attn_bwd_dq_kernel"}


def use(configs: dict) -> None:
    """Route the launchers to fixed configs ``{kind: (BM, BN, warps, stages)}``."""
    def kernel(kind):
        bm, bn, w, s = configs[kind]
        return getattr(cva, _KERNELS[kind]), {"BLOCK_M": bm, "BLOCK_N": bn, "num_warps": w,
                                               "num_stages": s}

    cva._kernel = kernel


def inputs(name: str, geometry: bool):
    B, V, L, H, D = ROUTE_SHAPES[name]
    S = V * L
    dev = torch.device("cuda")
    q, k, v, do = (torch.randn(B, S, H, D, device=dev, dtype=torch.bfloat16) for _ in range(4))
    geo = (None,) * 4
    if geometry:
        rays = F.normalize(torch.randn(B, S, 3, device=dev), dim=-1)
        pose = torch.randn(B, V, 12, device=dev)
        geo = (rays, pose, *paiworld.geo_rope_frequencies(D, device=dev))
    return dict(q=q, k=k, v=v, do=do, geo=geo, V=V, scale=D ** -0.5,
                flops=4.0 * B * H * S * S * D)


def fwd_call(x, save=False):
    return lambda: cva.attention_forward(x["q"], x["k"], x["v"], *x["geo"], x["V"], True,
                                         x["scale"], save)


def bwd_call(x):
    out, lse, q_rot, k_rot = cva.attention_forward(x["q"], x["k"], x["v"], *x["geo"], x["V"],
                                                   True, x["scale"], True)
    if x["geo"][0] is None:
        q_rot, k_rot = x["q"], x["k"]
    return lambda: cva.attention_backward(x["do"], None, q_rot, k_rot, x["v"], out, lse,
                                          *x["geo"], x["V"], True, x["scale"])


def jobs():
    """Every (shape, kind, config) the timing phase runs, in a fixed order."""
    out = []
    for name in SHAPES:
        for kind in ("fwd", "dkdv", "dq"):
            out += [(name, kind, cfg) for cfg in SWEEP[kind]]
    return out


def run_one(x, kind, cfg, best):
    configs = dict(best)
    configs[kind] = cfg
    use(configs)
    return fwd_call(x) if kind == "fwd" else bwd_call(x)


def compile_part(part: int, parts: int) -> None:
    cache = {}
    for i, (name, kind, cfg) in enumerate(jobs()):
        if i % parts != part:
            continue
        x = cache.setdefault(name, inputs(name, False))
        try:
            run_one(x, kind, cfg, DEFAULT)()
        except Exception as err:  # out of resources etc.: the timing phase reports it
            print(f"compile {name} {kind} {cfg}: {type(err).__name__}", flush=True)
    torch.cuda.synchronize()


def warm() -> None:
    from benchmarks.bench_cross_view_attention import cases

    for case in cases(torch.device("cuda"), False):
        try:
            case.fn()
        except Exception as err:
            print(f"{case.group} | {case.name}: {type(err).__name__} {str(err)[:120]}")
    torch.cuda.synchronize()
    for kind, name in _KERNELS.items():
        tuner, _ = cva._kernel(kind)
        for key, cfg in getattr(tuner, "cache", {}).items():
            print(f"{kind} autotune {key[:3]} -> {cfg}", flush=True)
        for cache in getattr(cva, name).device_caches.values():
            for key, compiled in cache[0].items():
                print(f"{kind} warps {compiled.metadata.num_warps} stages "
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


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--phase", choices=("compile", "warm", "time", "all"), default="all")
    parser.add_argument("--jobs", type=int, default=8)
    parser.add_argument("--compile-part", type=int, default=None)
    parser.add_argument("--out", default=os.environ.get("OUT", "/tmp"))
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
        procs = [subprocess.Popen([sys.executable, __file__, "--jobs", str(args.jobs),
                                   "--compile-part", str(i)]) for i in range(args.jobs)]
        for p in procs:
            p.wait()
        print(f"# parallel compile: {time.time() - t0:.0f}s", flush=True)
        if args.phase == "compile":
            return 0
    print(f"# device {torch.cuda.get_device_name()}", flush=True)
    results = {}
    for name in SHAPES:
        x = inputs(name, False)
        fl = x["flops"]
        row = results[name] = {}
        for be in ("CUDNN_ATTENTION", "FLASH_ATTENTION"):
            row[f"sdpa {be} fwd"] = sdpa_ms(x, be, False)
            row[f"sdpa {be} fwd+bwd"] = sdpa_ms(x, be, True)
        print(name, {k: f"{v:.3f} ms" for k, v in row.items()}, flush=True)
        best = dict(DEFAULT)
        for kind in ("fwd", "dkdv", "dq"):
            timings = {}
            for cfg in SWEEP[kind]:
                try:
                    timings[cfg] = ms(run_one(x, kind, cfg, best))
                except Exception as err:
                    print(f"  {kind} {cfg}: {type(err).__name__} {str(err)[:80]}", flush=True)
                    continue
                rate = fl / timings[cfg] / 1e9 * (1 if kind == "fwd" else 2.5)
                print(f"  {name} {kind} {cfg}: {timings[cfg]:.3f} ms "
                      f"({'fwd' if kind == 'fwd' else 'bwd'} {rate:.0f} TFLOP/s)", flush=True)
            best[kind] = min(timings, key=timings.get)
            row[f"sweep {kind}"] = {str(c): t for c, t in timings.items()}
        row["best"] = {k: list(v) for k, v in best.items()}
        use(best)
        xg = inputs(name, True)
        row["triton plain fwd"] = ms(fwd_call(x))
        row["triton plain bwd"] = ms(bwd_call(x))
        row["triton rope fwd"] = ms(fwd_call(xg))
        row["triton rope fwd save"] = ms(fwd_call(xg, True))
        row["triton rope bwd"] = ms(bwd_call(xg))
        from paiworld.kernels.geo_rope import geo_rope_forward

        row["geo_rope k only"] = ms(lambda: geo_rope_forward(xg["k"], None, *xg["geo"], xg["V"],
                                                             True, False))
        row["geo_rope qk"] = ms(lambda: geo_rope_forward(xg["q"], xg["k"], *xg["geo"], xg["V"],
                                                         True, False))
        qt, kt, vt = (t.transpose(1, 2) for t in (x["q"], x["k"], x["v"]))
        row["sdpa default choice"] = int(torch._fused_sdp_choice(qt, kt, vt))
        for key in ("triton plain fwd", "triton plain bwd", "triton rope fwd",
                    "triton rope fwd save", "triton rope bwd", "geo_rope k only",
                    "geo_rope qk"):
            mult = 2.5 if "bwd" in key else 1.0
            extra = f" {fl * mult / row[key] / 1e9:.0f} TFLOP/s" if "triton" in key else ""
            print(f"  {name} {key}: {row[key]:.3f} ms{extra}", flush=True)
        print(f"  {name} best {best}; sdpa default backend id {row['sdpa default choice']}",
              flush=True)
    from paiworld import ops

    bests = {D: results[n]["best"] for n, (_, _, _, _, D) in SHAPES.items()}
    for name, (B, V, L, H, D) in ROUTE_SHAPES.items():
        use({k: tuple(v) for k, v in bests.get(D, D256).items()} if D in bests else D256)
        x = inputs(name, True)
        q, k, v = (t.detach().requires_grad_() for t in (x["q"], x["k"], x["v"]))
        kw = dict(num_views=V, rays=x["geo"][0], pose=x["geo"][1])
        row = results.setdefault(name, {})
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
                continue
        print(f"  route {name} B{B} S{V * L} H{H} D{D}: " + ", ".join(
            f"{key[6:]} {val:.3f}" for key, val in row.items() if key.startswith("route")),
            flush=True)
    with open(os.path.join(args.out, "tune_cross_view_attention.json"), "w") as f:
        json.dump(results, f, indent=1)
    print(f"# total {time.time() - t0:.0f}s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
