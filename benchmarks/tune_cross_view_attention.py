"""Sweep the block shapes of the cross-view attention kernels on the GPU and print the table.

    PYTHONPATH=. python benchmarks/tune_cross_view_attention.py [--phase all] [--jobs 8]

``--phase compile`` compiles every candidate config in ``--jobs`` worker processes (they fill
Triton's disk cache); ``--phase warm`` runs every case of bench_cross_view_attention once (filling
the compile caches before ``python -m benchmarks.run``) and prints the autotuner's picks with
the registers, spills and shared memory of each compiled variant; ``--phase time`` times the
sweep one config after the other in one process: the forward kernel (on the path the
launcher picks: TMA on an H100), the dK/dV kernel (dQ config fixed) and the dQ kernel (dK/dV
at its best), at P1 (B 8, H 40, S 3600, D 128) and P2 (B 16, H 16, S 3072, D 64), bf16, next
to SDPA cuDNN measured in the same run.
The winners feed ``_CANDIDATES`` in ``kernels/cross_view_attention.py``.

``--phase fwd_tma`` (one process after a parallel compile, 2-3 minutes on an H100) times
the forward at P1 and P2: SDPA cuDNN, the pointer path at its best config and a sweep of
tensor-descriptor (TMA) configs, each with its max abs error against a float32 reference on
the same inputs; then Geo-RoPE on (with and without saving the rotated q) for the best of each
path, and the TMA path on strided layouts (packed qkv, (B, H, S, D) transposed) and its pointer
fallback (misaligned base). It prints one table per shape and writes ``fwd_tma.json``.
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
# Forward on the tensor-descriptor path: (BLOCK_M, BLOCK_N, num_warps, num_stages) per shape.
# Pruned by cross-compiling for sm_90 (registers, local memory, shared memory): 128 x 128
# tiles on 4 warps spill, 128 x 128 x D 128 tiles with 4 stages pass the 227 KB of shared
# memory, and 8 warps run only 128-row tiles (one warpgroup per 64 rows).
TMA_SWEEP = {
    "P1": [(128, 128, 8, 2), (128, 128, 8, 3), (128, 64, 4, 2), (128, 64, 4, 3), (128, 64, 4, 4),
           (128, 64, 8, 2), (128, 64, 8, 3), (128, 64, 8, 4), (64, 64, 4, 2), (64, 64, 4, 3),
           (64, 64, 4, 4), (64, 128, 4, 2), (64, 128, 4, 3), (64, 128, 4, 4), (128, 32, 4, 3)],
    "P2": [(128, 128, 8, 2), (128, 128, 8, 3), (128, 128, 8, 4), (128, 64, 4, 2), (128, 64, 4, 3),
           (128, 64, 4, 4), (128, 64, 8, 3), (128, 64, 8, 4), (64, 64, 4, 2), (64, 64, 4, 3),
           (64, 64, 4, 4), (64, 128, 4, 2), (64, 128, 4, 3), (64, 128, 4, 4), (128, 32, 4, 3)],
}
# The Geo-RoPE variants compiled for every TMA config (the best is only known after timing).
TMA_VARIANTS = ("plain", "rope", "rope save")
# Extra shapes for the auto rule (fused kernel vs Triton Geo-RoPE + SDPA), with geometry.
ROUTE_SHAPES = {"P1": SHAPES["P1"], "P2": SHAPES["P2"], "M1": (8, 3, 400, 40, 128),
                "M2": (4, 3, 1200, 16, 256), "M3": (32, 1, 113, 16, 64)}
D256 = {"fwd": (128, 64, 8, 2), "dkdv": (64, 64, 8, 2), "dq": (64, 64, 8, 2)}
DEFAULT = {"fwd": (128, 64, 4, 3), "dkdv": (64, 128, 8, 3), "dq": (128, 64, 8, 3)}


def use(configs: dict, tma: bool | None = None) -> None:
    """Route the launchers to fixed configs ``{kind: (BM, BN, warps, stages)}`` (the forward's
    TMA path takes "fwd_tma", else "fwd"); ``tma`` True/False forces the forward's path where
    its inputs allow it (None: the launcher's own choice)."""
    def kernel(kind):
        key = "fwd" if kind == "fwd_tma" and kind not in configs else kind
        bm, bn, w, s = configs[key]
        return cva._KERNELS[kind], {"BLOCK_M": bm, "BLOCK_N": bn, "num_warps": w,
                                    "num_stages": s}

    cva._kernel = kernel
    # Forcing the descriptor path applies with Geo-RoPE too (the launcher's rule would not).
    cva._use_tma = _USE_TMA if tma is None else (
        lambda q, k, v, has_rope: tma and _USE_TMA(q, k, v, False))


_USE_TMA = cva._use_tma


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


def pointer_best(name: str) -> tuple:
    """The pointer path's measured best forward config for a shape (first candidate)."""
    return cva._CANDIDATES["fwd"][SHAPES[name][-1]][0]


def tma_jobs():
    """Every (shape, variant, path, config) that ``--phase fwd_tma`` times, in a fixed order."""
    return [(name, variant, path, cfg) for name in SHAPES for variant in TMA_VARIANTS
            for path, cfg in [("pointer", pointer_best(name))]
            + [("tma", c) for c in TMA_SWEEP[name]]]


def compile_part(part: int, parts: int, phase: str) -> None:
    cache = {}
    if phase == "fwd_tma":
        for i, (name, variant, path, cfg) in enumerate(tma_jobs()):
            if i % parts != part:
                continue
            x = cache.setdefault((name, variant != "plain"), inputs(name, variant != "plain"))
            use({"fwd": cfg, "fwd_tma": cfg}, tma=path == "tma")
            try:
                fwd_call(x, variant == "rope save")()
            except Exception as err:  # out of resources etc.: the timing phase reports it
                print(f"compile {name} {path} {variant} {cfg}: {type(err).__name__}",
                      flush=True)
        torch.cuda.synchronize()
        return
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
    for kind in cva._KERNELS:
        tuner, _ = cva._kernel(kind)
        for key, cfg in getattr(tuner, "cache", {}).items():
            print(f"{kind} autotune {key[:3]} -> {cfg}", flush=True)
    for fn in {id(f): f for f in cva._KERNELS.values()}.values():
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


def reference_out(x):
    """float32 attention of the same inputs (Geo-RoPE by the reference in float32, SDPA's
    memory-efficient backend in float32): what every config's error is measured against."""
    from torch.nn.attention import SDPBackend, sdpa_kernel

    q, k, v = (t.float() for t in (x["q"], x["k"], x["v"]))
    if x["geo"][0] is not None:
        q, k = paiworld.reference.geo_rope_qk(q, k, *x["geo"], num_views=x["V"])
    with sdpa_kernel([SDPBackend.EFFICIENT_ATTENTION]):
        out = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2),
                                             v.transpose(1, 2), scale=x["scale"])
    return out.transpose(1, 2)


def max_err(out, ref) -> float:
    return float(torch.nan_to_num((out.float() - ref).abs(), nan=float("inf")).max())


def fwd_tma_phase(out_dir: str) -> dict:
    """Time and check the forward's TMA configs against cuDNN and the pointer path."""
    from torch.nn.attention import SDPBackend, sdpa_kernel

    results = {}
    for name in SHAPES:
        B, V, L, H, D = SHAPES[name]
        x = inputs(name, False)
        fl = x["flops"]
        ref = reference_out(x)
        with sdpa_kernel([SDPBackend.CUDNN_ATTENTION]):
            cudnn_out = F.scaled_dot_product_attention(
                x["q"].transpose(1, 2), x["k"].transpose(1, 2), x["v"].transpose(1, 2))
        cudnn = sdpa_ms(x, "CUDNN_ATTENTION", False)
        rows = [("sdpa cudnn", "", cudnn, max_err(cudnn_out.transpose(1, 2), ref))]
        del cudnn_out
        runs = [("pointer", pointer_best(name), False)] + [("tma", c, True)
                                                            for c in TMA_SWEEP[name]]
        timings = {}
        for path, cfg, tma in runs:
            use({"fwd": cfg, "fwd_tma": cfg}, tma=tma)
            try:
                err = max_err(fwd_call(x)()[0], ref)
                timings[(path, cfg)] = ms(fwd_call(x))
            except Exception as e:  # out of resources etc.
                print(f"  {name} {path} {cfg}: {type(e).__name__} {str(e)[:100]}", flush=True)
                continue
            rows.append((path, cfg, timings[(path, cfg)], err))
        del ref
        best = {p: min((k for k in timings if k[0] == p), key=timings.get, default=None)
                for p in ("pointer", "tma")}
        xg = inputs(name, True)
        ref_g = reference_out(xg)
        for path, key in best.items():
            if key is None:
                continue
            use({"fwd": key[1], "fwd_tma": key[1]}, tma=path == "tma")
            for save in (False, True):
                label = f"{path} Geo-RoPE{' save' if save else ''}"
                err = max_err(fwd_call(xg, save)()[0], ref_g)
                rows.append((label, key[1], ms(fwd_call(xg, save)), err))
        del ref_g, xg
        print(f"\n{name}: B {B}, S {V * L}, H {H}, D {D}, bf16 forward; cuDNN {cudnn:.3f} ms; "
              f"bar 0.85x cuDNN = {cudnn / 0.85:.3f} ms", flush=True)
        print(f"  {'path':<22} {'BM, BN, warps, stages':<22} {'ms':>7} {'TFLOP/s':>8} "
              f"{'x cuDNN':>8} {'max|err|':>9}")
        for path, cfg, t, err in rows:
            print(f"  {path:<22} {str(cfg):<22} {t:7.3f} {fl / t / 1e9:8.0f} {cudnn / t:8.3f} "
                  f"{err:9.2e}", flush=True)
        results[name] = {"cudnn ms": cudnn, "rows": [[p, list(c) if c else None, t, e]
                                                     for p, c, t, e in rows],
                         "best": {p: list(k[1]) for p, k in best.items() if k}}
        if name == "P2" and best["tma"] is not None:
            use({"fwd": best["tma"][1], "fwd_tma": best["tma"][1]}, tma=True)
            checks = {}
            for layout in ("packed", "bhsd"):
                xl = inputs(name, True, layout)
                checks[f"{layout} (tma {_USE_TMA(xl['q'], xl['k'], xl['v'])})"] = max_err(
                    fwd_call(xl)()[0], reference_out(xl))
            xm = inputs(name, True)
            flat = torch.empty(xm["q"].numel() + 1, dtype=xm["q"].dtype, device=xm["q"].device)
            xm["q"] = flat[1:].view_as(xm["q"]).copy_(xm["q"])
            checks[f"misaligned q (tma {_USE_TMA(xm['q'], xm['k'], xm['v'])})"] = max_err(
                fwd_call(xm)()[0], reference_out(xm))
            print("  layouts, Geo-RoPE on, best TMA config: " + ", ".join(
                f"{k} max|err| {v:.2e}" for k, v in checks.items()), flush=True)
            results[name]["layouts"] = checks
    with open(os.path.join(out_dir, "fwd_tma.json"), "w") as f:
        json.dump(results, f, indent=1)
    return results


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--phase", choices=("compile", "warm", "time", "all", "fwd_tma"),
                        default="all")
    parser.add_argument("--jobs", type=int, default=8)
    parser.add_argument("--compile-part", type=int, default=None)
    parser.add_argument("--out", default=os.environ.get("OUT", "/tmp"))
    args = parser.parse_args()
    if args.compile_part is not None:
        compile_part(args.compile_part, args.jobs, args.phase)
        return 0
    t0 = time.time()
    if args.phase == "warm":
        warm()
        print(f"# warm {time.time() - t0:.0f}s", flush=True)
        return 0
    if args.phase in ("compile", "all", "fwd_tma"):
        procs = [subprocess.Popen([sys.executable, __file__, "--jobs", str(args.jobs),
                                   "--phase", args.phase, "--compile-part", str(i)])
                 for i in range(args.jobs)]
        for p in procs:
            p.wait()
        print(f"# parallel compile: {time.time() - t0:.0f}s", flush=True)
        if args.phase == "compile":
            return 0
    if args.phase == "fwd_tma":
        print(f"# device {torch.cuda.get_device_name()}", flush=True)
        fwd_tma_phase(args.out)
        print(f"# total {time.time() - t0:.0f}s")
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
