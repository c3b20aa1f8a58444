"""The ``sample`` sub-command on a saved run:

    python -m paiworld.demo sample RUN_DIR_OR_CHECKPOINT [--clips N] [--sample-steps K]
        [--seed S] [--out DIR] [--device cpu|cuda] [--quiet]

It rebuilds the DiT from the checkpoint's ``model_config`` and weights, the codec from its
``codec`` entry and the scenes from its ``scene_config`` (no training clip is rendered),
renders the held-out clips of the seed (default: the run's, so the run's held-out clips and
noise: its samples again), samples them with Euler steps as the run does (context frames
from the ground truth), and writes ``samples.png``, ``samples_<view>.gif`` and
``scores.json`` (the cross-view consistency of the samples and of the ground truth, and the
samples' mean abs error) to ``--out`` (default ``<run dir>/sample-<timestamp>``). One
process (not under ``torchrun``).
"""
from __future__ import annotations

import argparse
import json
import os
import time

import torch

from paiworld.data import PatchCodec, SceneConfig
from paiworld.nn import MultiViewDiT, MultiViewDiTConfig

from .checkpoint import read_checkpoint
from .cli import build_sample_parser, parse_sample_args
from .clips import _grids, _held_out_clips, _prepare
from .console import _bars_enabled, _log, _report_scores, progress
from .evaluation import _evaluate, _sample_held_out
from .plots import _write_gifs, _write_samples_plot
from .run import _run_dir

__all__ = ["main"]


def _run_args(saved: dict, args: argparse.Namespace) -> argparse.Namespace:
    """The run's flags with the sample command's choices (clips, steps, seed, device)."""
    def pick(value, key):
        return value if value is not None else saved[key]

    # A checkpoint whose flags lack these runs with their defaults.
    defaults = {"backbone": "per-view", "task": "frames", "context_view": None}
    return argparse.Namespace(**{**defaults, **saved, "eval_clips": pick(args.clips, "eval_clips"),
                                 "sample_steps": pick(args.sample_steps, "sample_steps"),
                                 "seed": pick(args.seed, "seed"), "device": args.device,
                                 "quiet": args.quiet})


def _held_out_data(ckpt: dict, run: argparse.Namespace, device: torch.device) -> dict:
    """The held-out clips of ``run``'s seed, encoded with the checkpoint's codec; the dict
    ``_sample_held_out`` and ``_evaluate`` read."""
    scene_cfg = SceneConfig(**ckpt["scene_config"])
    H, W = scene_cfg.image_size
    codec = PatchCodec(**ckpt["codec"])
    latent_grid, _, token_grid = _grids(H, ckpt["model_config"]["patch_size"])
    with progress(run.eval_clips, _bars_enabled(run), "render", "clip") as bar:
        clips = _held_out_clips(run.eval_clips, scene_cfg, run.seed, device, bar)
    held_out = _prepare(clips, codec, None, token_grid, latent_grid, run.context_frames,
                        device)
    return dict(held_out=held_out, codec=codec, image_hw=(H, W), token_grid=token_grid)


def main(argv=None) -> dict:
    """Run the ``sample`` sub-command with its flags ``argv`` (default ``sys.argv[2:]``).

    Returns the summary (also written to ``scores.json``): ``consistency_samples``,
    ``consistency_ground_truth``, ``consistency_coverage``, ``sample_l1`` (as a training
    run's), ``clips``, ``sample_steps``, ``seed``, ``step`` (the checkpoint's), ``checkpoint``,
    ``device``, ``out_dir``, ``samples_plot`` (None without matplotlib), ``sample_gifs``
    (None without PIL), ``scores``, ``total_seconds``. Bad flags, a missing or unreadable
    checkpoint and a launch under ``torchrun`` exit through ``parser.error``.
    """
    args = parse_sample_args(argv)
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        build_sample_parser().error("sample runs in one process, not under torchrun")
    try:
        ckpt = read_checkpoint(args.checkpoint)
    except ValueError as exc:
        build_sample_parser().error(str(exc))
    t_start = time.perf_counter()
    run = _run_args(ckpt["args"], args)
    device = torch.device(args.device)
    torch.manual_seed(run.seed)
    out_dir = _run_dir(args.out, root=os.path.dirname(os.path.abspath(args.checkpoint)),
                       prefix="sample-")
    data = _held_out_data(ckpt, run, device)
    model = MultiViewDiT(MultiViewDiTConfig(**ckpt["model_config"])).to(device)
    model.load_state_dict(ckpt["model"])
    _log(run, f"sampling {run.eval_clips} held-out clips (seed {run.seed}) with "
              f"{run.sample_steps} Euler steps on {device} from {args.checkpoint} (step "
              f"{ckpt.get('step')})")
    latents = _sample_held_out(run, model, data, device)
    samples, scores = _evaluate(run, latents, data)
    truth = data["held_out"]["rgb"]
    summary = {
        **scores,
        "clips": run.eval_clips,
        "sample_steps": run.sample_steps,
        "seed": run.seed,
        "step": ckpt.get("step"),
        "checkpoint": args.checkpoint,
        "device": str(device),
        "out_dir": out_dir,
        "samples_plot": _write_samples_plot(out_dir, truth, samples, run.context_frames),
        "sample_gifs": _write_gifs(out_dir, truth, samples, run.context_frames),
        "scores": os.path.join(out_dir, "scores.json"),
    }
    summary["total_seconds"] = time.perf_counter() - t_start
    with open(summary["scores"], "w") as f:
        json.dump(summary, f, indent=1)
    _report_scores(run, summary)
    files = ["scores.json"] + (["samples.png"] if summary["samples_plot"] else []) + (
        ["samples_<view>.gif"] if summary["sample_gifs"] else [])
    _log(run, f"output directory: {out_dir} ({', '.join(files)})")
    return summary
