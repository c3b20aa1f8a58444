"""The attention forward's two token paths on the GPU: tensor descriptors (TMA) against
pointer tiles, each tile with its error against a float32 reference, next to SDPA cuDNN.

    python -m benchmarks.tune_attention_paths [--jobs 8]

After a parallel compile, one process times the forward at B 8, H 40, S 3600, D 128 and
B 16, H 16, S 3072, D 64 (bf16): SDPA cuDNN, the pointer path at its first candidate and a
sweep of descriptor tiles; then Geo-RoPE on (with and without saving the rotated q) for the
best of each path; at the second shape also the descriptor path on strided layouts (packed
qkv, (B, H, S, D) transposed) and its pointer fallback (a misaligned base). It prints one
table per shape and writes ``attention_paths.json``.
"""
from __future__ import annotations

import json
import os
import time

import torch
import torch.nn.functional as F

import paiworld
from benchmarks.tune_cross_view_attention import (
    SHAPES,
    fwd_call,
    inputs,
    ms,
    parallel_compile,
    sdpa_ms,
    tiles_for,
    tool_parser,
)
from paiworld.kernels._target import target_of
from paiworld.kernels.attention import launch
from paiworld.kernels.attention.tiles import attention_tiles

# Descriptor-path tiles per shape, pruned by cross-compiling for sm_90 (registers, local and
# shared memory): 128 x 128 tiles on 4 warps spill, 128 x 128 x D 128 tiles with 4 stages pass
# the 227 KiB of shared memory, and 8 warps run only 128-row tiles (a warpgroup per 64 rows).
TMA_SWEEP = {
    "B8 H40 S3600 D128": [(128, 128, 8, 2), (128, 128, 8, 3), (128, 64, 4, 2), (128, 64, 4, 3),
                          (128, 64, 4, 4), (128, 64, 8, 2), (128, 64, 8, 3), (128, 64, 8, 4),
                          (64, 64, 4, 2), (64, 64, 4, 3), (64, 64, 4, 4), (64, 128, 4, 2),
                          (64, 128, 4, 3), (64, 128, 4, 4), (128, 32, 4, 3)],
    "B16 H16 S3072 D64": [(128, 128, 8, 2), (128, 128, 8, 3), (128, 128, 8, 4), (128, 64, 4, 2),
                          (128, 64, 4, 3), (128, 64, 4, 4), (128, 64, 8, 3), (128, 64, 8, 4),
                          (64, 64, 4, 2), (64, 64, 4, 3), (64, 64, 4, 4), (64, 128, 4, 2),
                          (64, 128, 4, 3), (64, 128, 4, 4), (128, 32, 4, 3)],
}
# The Geo-RoPE variants compiled for every descriptor tile (the best is known only after
# timing).
VARIANTS = ("plain", "rope", "rope save")


def pointer_first(name: str) -> tuple:
    """The pointer path's first candidate tile at a shape (the policy's own order)."""
    D = SHAPES[name][-1]
    return attention_tiles(D, torch.bfloat16, False, target_of(torch.device("cuda"))).fwd[0]


def jobs():
    """Every (shape, variant, path, tile) timed, in a fixed order."""
    return [(name, variant, path, tile) for name in SHAPES for variant in VARIANTS
            for path, tile in [("pointer", pointer_first(name))]
            + [("tma", t) for t in TMA_SWEEP[name]]]


def compile_part(part: int, parts: int) -> None:
    cache = {}
    for i, (name, variant, path, tile) in enumerate(jobs()):
        if i % parts != part:
            continue
        x = cache.setdefault((name, variant != "plain"), inputs(name, variant != "plain"))
        try:
            fwd_call(x, tiles_for(x, {"fwd": tile}, tma=path == "tma"), variant == "rope save")()
        except Exception as err:  # out of resources etc.: the timing reports it
            print(f"compile {name} {path} {variant} {tile}: {type(err).__name__}", flush=True)
    torch.cuda.synchronize()


def reference_out(x):
    """float32 attention of the same inputs (Geo-RoPE by the reference in float32, SDPA's
    memory-efficient backend in float32): what every tile's error is measured against."""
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


def _time_paths(name, x, ref):
    """``(rows, best)``: every path and tile of ``name`` without Geo-RoPE, timed and checked."""
    rows, timings = [], {}
    runs = [("pointer", pointer_first(name))] + [("tma", t) for t in TMA_SWEEP[name]]
    for path, tile in runs:
        call = fwd_call(x, tiles_for(x, {"fwd": tile}, tma=path == "tma"))
        try:
            err = max_err(call()[0], ref)
            timings[(path, tile)] = ms(call)
        except Exception as e:  # out of resources etc.
            print(f"  {name} {path} {tile}: {type(e).__name__} {str(e)[:100]}", flush=True)
            continue
        rows.append((path, tile, timings[(path, tile)], err))
    best = {p: min((k for k in timings if k[0] == p), key=timings.get, default=None)
            for p in ("pointer", "tma")}
    return rows, best


def _layouts(name, tile) -> dict:
    """The descriptor path's error on strided and misaligned layouts, Geo-RoPE on."""
    checks = {}
    for layout in ("packed", "bhsd", "misaligned"):
        x = inputs(name, True, "bshd" if layout == "misaligned" else layout)
        if layout == "misaligned":
            flat = torch.empty(x["q"].numel() + 1, dtype=x["q"].dtype, device=x["q"].device)
            x["q"] = flat[1:].view_as(x["q"]).copy_(x["q"])
        tiles = tiles_for(x, {"fwd": tile}, tma=True)
        path = "tma" if launch.uses_tma(x["q"], x["k"], x["v"], tiles) else "pointer"
        checks[f"{layout} ({path})"] = max_err(fwd_call(x, tiles)()[0], reference_out(x))
    return checks


def shape_report(name: str) -> dict:
    from torch.nn.attention import SDPBackend, sdpa_kernel

    B, V, L, H, D = SHAPES[name]
    x = inputs(name, False)
    ref = reference_out(x)
    with sdpa_kernel([SDPBackend.CUDNN_ATTENTION]):
        cudnn_out = F.scaled_dot_product_attention(
            x["q"].transpose(1, 2), x["k"].transpose(1, 2), x["v"].transpose(1, 2))
    cudnn = sdpa_ms(x, "CUDNN_ATTENTION", False)
    rows = [("sdpa cudnn", "", cudnn, max_err(cudnn_out.transpose(1, 2), ref))]
    del cudnn_out
    path_rows, best = _time_paths(name, x, ref)
    rows += path_rows
    del ref
    xg = inputs(name, True)
    ref_g = reference_out(xg)
    for path, key in best.items():
        if key is not None:
            for save in (False, True):
                call = fwd_call(xg, tiles_for(xg, {"fwd": key[1]}, tma=path == "tma"), save)
                rows.append((f"{path} Geo-RoPE{' save' if save else ''}", key[1], ms(call),
                             max_err(call()[0], ref_g)))
    del ref_g, xg
    print(f"\n{name} bf16 forward; cuDNN {cudnn:.3f} ms", flush=True)
    print(f"  {'path':<22} {'BM, BN, warps, stages':<22} {'ms':>7} {'TFLOP/s':>8} "
          f"{'x cuDNN':>8} {'max|err|':>9}")
    for path, tile, t, err in rows:
        print(f"  {path:<22} {str(tile):<22} {t:7.3f} {x['flops'] / t / 1e9:8.0f} "
              f"{cudnn / t:8.3f} {err:9.2e}", flush=True)
    result = {"cudnn ms": cudnn, "rows": [[p, list(c) if c else None, t, e]
                                          for p, c, t, e in rows],
              "best": {p: list(k[1]) for p, k in best.items() if k}}
    if name == "B16 H16 S3072 D64" and best["tma"] is not None:
        result["layouts"] = _layouts(name, best["tma"][1])
        print("  layouts, Geo-RoPE on, best descriptor tile: " + ", ".join(
            f"{k} max|err| {v:.2e}" for k, v in result["layouts"].items()), flush=True)
    return result


def main() -> int:
    args = tool_parser(__doc__).parse_args()
    if args.compile_part is not None:
        compile_part(args.compile_part, args.jobs)
        return 0
    t0 = time.time()
    parallel_compile("benchmarks.tune_attention_paths", args.jobs)
    print(f"# parallel compile: {time.time() - t0:.0f}s; device {torch.cuda.get_device_name()}",
          flush=True)
    results = {name: shape_report(name) for name in SHAPES}
    with open(os.path.join(args.out, "attention_paths.json"), "w") as f:
        json.dump(results, f, indent=1)
    print(f"# total {time.time() - t0:.0f}s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
