"""The PAIWorld ablation: what geometry-aware cross-view attention and Latent 3D-REPA add.

    python -m paiworld.experiments.ablation [--preset cpu|gpu] [--seeds N] [--out DIR]

Four rows, each trained and scored over ``--seeds`` seeds with the demo's run
(``paiworld.demo.main``), every row on the same backbone: flat multi-view token concatenation
(``MultiViewDiTConfig(flat_views=True)``: the attention spans the tokens of all views with
3D RoPE positions and a view embedding, no camera geometry):

1. ``flat``: the backbone alone;
2. ``+CVA``: plus cross-view layers and periodic spatial-concat blocks with Geo-RoPE;
3. ``+REPA``: plus the 0.5 x Latent 3D-REPA loss against the offline 3D teacher;
4. ``+CVA+REPA``: both.

The task makes views exchange information (``--task view`` of the demo): one view's whole
clip is given as context, the other views only their first frame, so their motion is seen
only through the context view. Scores on the held-out clips, over the generated views and
frames (``paiworld.demo.scores``): depth-warp consistency of each generated view with the
other views and with the context view (lower is better), PSNR and SSIM against the ground
truth (higher is better).

The output directory gets one demo run directory per row and seed (``<row>/seed<k>``:
``flat``, ``cva``, ``repa``, ``cva-repa``),
``records.jsonl`` (a line per finished run, written as it finishes: a grid cut short and run
again with the same ``--out`` keeps those runs and trains only the rest), ``results.json`` (every
run's scores and settings), ``table.md`` (mean and spread per row),
``chart.png`` (bars of the means with each seed's value as a dot) and ``samples.png``
(the rows' samples of the same held-out clip, side by side).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import torch

from paiworld import demo

from .ablation_report import METRICS, write_chart, write_samples, write_table

__all__ = ["PRESETS", "ROWS", "build_parser", "main", "run_grid", "summarize"]

# (name, run directory, demo flags): the grid's rows, in the order of the paper's table.
ROWS: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("flat", "flat", ("--no-cross-view", "--no-repa")),
    ("+CVA", "cva", ("--cross-view", "--no-repa")),
    ("+REPA", "repa", ("--no-cross-view", "--repa")),
    ("+CVA+REPA", "cva-repa", ("--cross-view", "--repa")),
)
_TASK = ("--backbone", "flat", "--task", "view", "--context-frames", "1")

# Demo flags per preset. "cpu" is a smoke size (seconds a run on two cores: it checks the
# pipeline, its numbers say nothing); "gpu" is sized so the 12 runs of three seeds finish in
# a few minutes on one data-centre GPU.
PRESETS: dict[str, tuple[str, ...]] = {
    "cpu": ("--steps", "30", "--batch-size", "2", "--frames", "3", "--image-size", "32",
            "--train-clips", "8", "--eval-clips", "1", "--dim", "32", "--depth", "4",
            "--heads", "2", "--sample-steps", "4", "--lr", "2e-3"),
    "gpu": ("--steps", "300", "--batch-size", "8", "--frames", "4", "--image-size", "32",
            "--train-clips", "96", "--eval-clips", "8", "--dim", "256", "--depth", "4",
            "--heads", "4", "--sample-steps", "16", "--lr", "1e-3"),
}


def build_parser() -> argparse.ArgumentParser:
    """The ablation's command line."""
    p = argparse.ArgumentParser(
        prog="python -m paiworld.experiments.ablation",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description="The 2 x 2 ablation over cross-view attention and Latent 3D-REPA on a flat "
                    "multi-view backbone, over several seeds.")
    p.add_argument("--preset", choices=tuple(PRESETS), default="cpu",
                   help="run size: 'cpu' (a smoke test) or 'gpu' (sized for one data-centre GPU)")
    p.add_argument("--seeds", type=int, default=3, help="seeds per row (0, 1, ...)")
    p.add_argument("--out", default=None, help="output directory; unset: runs/ablation-<stamp>")
    p.add_argument("--device", choices=("cpu", "cuda"), default=None,
                   help="unset: cuda if available, else cpu")
    p.add_argument("--quiet", action="store_true", help="print only the table")
    return p


def _demo_argv(preset: str, flags: tuple[str, ...], seed: int, out: str,
               device: str | None) -> list[str]:
    argv = [*PRESETS[preset], *_TASK, *flags, "--seed", str(seed), "--out", out, "--quiet"]
    return argv + (["--device", device] if device else [])


def _run_record(preset: str, row: str, seed: int, summary: dict) -> dict:
    scores, truth = summary["view_scores"]["samples"], summary["view_scores"]["ground_truth"]
    record = {"row": row, "seed": seed, "preset": preset,
              "train_seconds": summary["train_seconds"], "final_flow": summary["final_flow"],
              "out_dir": summary["out_dir"],
              "ground_truth": {key: truth[key]["mean"] if truth[key] is not None else None
                               for key, _, _ in METRICS}}
    for key, _, _ in METRICS:
        record[key] = scores[key]["mean"] if scores[key] is not None else None
        record[f"{key}_per_view"] = (scores[key]["per_view"] if scores[key] is not None
                                     else None)
    return record


def run_grid(preset: str, seeds: int, out: str, device: str | None = None,
             log=print) -> tuple[list[dict], dict]:
    """Train and score every row at seeds ``0 .. seeds-1``.

    Returns ``(records, ground_truth)``: one dict per run (row, seed, the mean scores of
    ``METRICS`` and their per-view lists, training seconds, final flow loss, run directory)
    and the ground truth's own scores (the floor of the consistency scores).
    """
    path = os.path.join(out, "records.jsonl")
    done = {(r["row"], r["seed"]): r for r in _finished_runs(path, preset)}
    records = []
    for seed in range(seeds):
        for row, name, flags in ROWS:
            if (row, seed) in done:
                records.append(done[row, seed])
                continue
            run_dir = os.path.join(out, name, f"seed{seed}")
            t0 = time.perf_counter()
            summary = demo.main(_demo_argv(preset, flags, seed, run_dir, device))
            records.append(_run_record(preset, row, seed, summary))
            with open(path, "a") as f:  # kept if cut short
                f.write(json.dumps(records[-1]) + "\n")
            log(f"{row:>10} seed {seed}: " + ", ".join(
                f"{key} {records[-1][key]:.4f}" for key, _, _ in METRICS
                if records[-1][key] is not None) + f" ({time.perf_counter() - t0:.0f}s)")
    return records, records[0]["ground_truth"]


def _finished_runs(path: str, preset: str) -> list[dict]:
    """The runs ``records.jsonl`` at ``path`` holds (none if it does not exist); a ``ValueError``
    if they were run at another preset."""
    if not os.path.exists(path):
        return []
    with open(path) as f:
        runs = [json.loads(line) for line in f if line.strip()]
    other = {r.get("preset") for r in runs} - {preset}
    if other:
        raise ValueError(f"{path} holds runs of preset {sorted(map(str, other))}, not "
                         f"{preset!r}: use another --out")
    return runs


def summarize(records: list[dict]) -> dict:
    """Per row and metric: ``{"mean", "std", "values"}`` over the seeds (std 0 for one seed)."""
    table = {}
    for row, _, _ in ROWS:
        runs = [r for r in records if r["row"] == row]
        table[row] = {}
        for key, _, _ in METRICS:
            values = [r[key] for r in runs if r[key] is not None]
            if values:
                table[row][key] = {"mean": statistics.fmean(values),
                                   "std": statistics.stdev(values) if len(values) > 1 else 0.0,
                                   "values": values}
    return table


def main(argv=None) -> dict:
    """Run the ablation; returns ``{"records", "table", "ground_truth", "files"}``."""
    args = build_parser().parse_args(argv)
    if args.seeds < 1:
        build_parser().error(f"--seeds must be >= 1, got {args.seeds}")
    out = args.out or os.path.join("runs", time.strftime("ablation-%Y%m%d-%H%M%S"))
    os.makedirs(out, exist_ok=True)
    log = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    t0 = time.perf_counter()
    records, ground_truth = run_grid(args.preset, args.seeds, out, args.device, log)
    table = summarize(records)
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    card = torch.cuda.get_device_name() if device == "cuda" else "cpu"
    meta = {"preset": args.preset, "seeds": args.seeds, "device": card,
            "seconds": time.perf_counter() - t0, "demo_flags": list(PRESETS[args.preset] + _TASK)}
    files = {"results": os.path.join(out, "results.json"),
             "table": write_table(out, table, ground_truth, meta),
             "chart": write_chart(out, records, table, [row for row, _, _ in ROWS]),
             "samples": write_samples(out, records, [row for row, _, _ in ROWS])}
    with open(files["results"], "w") as f:
        json.dump({"meta": meta, "records": records, "table": table,
                   "ground_truth": ground_truth}, f, indent=1)
    with open(files["table"]) as f:
        sys.stdout.write(f.read())
    return {"records": records, "table": table, "ground_truth": ground_truth, "files": files}


if __name__ == "__main__":
    main()
