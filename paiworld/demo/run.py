"""The demo's top layer: ``main`` (flags, the process group under ``torchrun``, teardown)
and the run it drives (``_run``): build the data (or load it from the data cache) and the
model (with ``--resume``, the checkpoint's weights), train, sample and, on rank 0 alone,
score the samples and write the run directory (``_run_dir``): ``checkpoint.pt``
(``_save_checkpoint``), the plots, the GIFs and ``metrics.json``, then print the report.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict

import torch

from paiworld import distributed as pdist
from paiworld.data import VIEW_NAMES

from .cache import atomic_save
from .checkpoint import CHECKPOINT, _restore_weights, read_checkpoint
from .cli import _check_world_size, parse_args
from .clips import _build_data
from .console import _log, _report
from .evaluation import _evaluate, _sample_held_out
from .model import _build_model, _distribute
from .plots import _write_gifs, _write_plots
from .training import _checkpoint_state, _train

__all__ = ["main", "_run", "_run_dir", "_save_checkpoint"]


def _run_dir(out: str | None, root: str = "runs", prefix: str = "") -> str:
    """Create and return ``out``, or (None) a new ``<root>/<prefix><timestamp>[-n]``."""
    if out is None:
        stamp = prefix + time.strftime("%Y%m%d-%H%M%S")
        out = os.path.join(root, stamp)
        n = 1
        while os.path.exists(out):
            n += 1
            out = os.path.join(root, f"{stamp}-{n}")
    os.makedirs(out, exist_ok=True)
    return out


def main(argv=None) -> dict | None:
    """Run the training demo with command-line ``argv`` (default ``sys.argv[1:]``).

    Under ``torchrun`` every rank calls it: it joins the process group from torchrun's
    environment (``paiworld.distributed.init_distributed``), trains and samples with the other
    ranks, and at the end meets them at a barrier and destroys the group.

    Returns:
        on rank 0 (the only rank in a plain run), the summary dict: ``final_loss``,
        ``final_flow``, ``final_repa_spatial``, ``final_repa_temporal`` (means over the last
        10% of steps; REPA parts None without REPA), ``consistency_samples``,
        ``consistency_ground_truth`` (mean abs photometric error of depth-warped views over
        the generated frames), ``consistency_coverage``, ``sample_l1`` (mean abs error of the
        samples to the ground truth on generated frames), ``tokens_per_second`` (whole clips,
        all ranks together, over this run's steps), ``data_seconds``, ``train_seconds``,
        ``total_seconds`` (wall), ``cpu_seconds`` (this process's CPU time), ``steps`` (the
        total), ``resumed_from`` (the checkpoint's step, None without ``--resume``),
        ``warmup``, ``data_cache`` (the cache files loaded, by kind; None where built),
        ``device``, ``world_size``, ``out_dir``, ``checkpoint``, ``metrics``, ``loss_plot``,
        ``samples_plot`` (None when matplotlib is missing), ``sample_gifs`` (the
        ``samples_<view>.gif`` paths; None without PIL); None on the other ranks.
    """
    args = parse_args(argv)
    env = pdist.init_distributed(args.device)
    try:
        _check_world_size(args, env.world_size)
        summary = _run(args, env)
    except BaseException:
        pdist.shutdown_distributed(wait=False)
        raise
    pdist.shutdown_distributed()
    return summary


def _log_start(args, env) -> None:
    ranks = (f" x {env.world_size} ranks (frame-parallel, FSDP2)" if env.distributed else "")
    _log(args, f"paiworld demo: {args.train_clips} training clips of {len(VIEW_NAMES)} views x "
               f"{args.frames} frames at {args.image_size}x{args.image_size} px on {env.device}"
               f"{ranks}; cross-view {'on' if args.cross_view else 'off'}, "
               f"REPA {'on' if args.repa else 'off'}")


def _log_data(args, data, data_seconds) -> None:
    names = {"clips": "clips", "teacher": "teacher features"}
    cached = {names[kind]: path for kind, path in data["cached"].items() if path}
    how = (f"loaded the {' and '.join(cached)} from the data cache "
           f"({os.path.dirname(next(iter(cached.values())))}) and encoded the data" if cached
           else "rendered and encoded the data")
    _log(args, f"{how} in {data_seconds:.1f}s (latent grid "
               f"{tuple(data['train']['latent'].shape[-2:])}, token grid {data['token_grid']}, "
               f"codec scale {data['codec'].scale:.3f})")


def _log_model(args, config, model, resume) -> None:
    resumed = (f"; resuming at step {resume['step']} of {args.steps} from {args.resume}"
               if resume is not None else "")
    _log(args, f"MultiViewDiT: {sum(p.numel() for p in model.parameters()) / 1e6:.2f}M "
               f"parameters, dim {config.dim}, depth {config.depth}, heads {config.num_heads}, "
               f"cross-view layers {list(config.cross_view_layers)}, spatial-concat period "
               f"{config.spatial_concat_period}, REPA layer {config.repa_layer}{resumed}")


def _run(args, env: pdist.DistributedEnv) -> dict | None:
    """One rank's run after the flag checks: data, model, training and sampling on every rank;
    rank 0 alone then scores, writes the run directory, reports and returns the summary."""
    t_start, cpu_start = time.perf_counter(), time.process_time()
    device = env.device
    main_process = pdist.is_main_process()
    resume = read_checkpoint(args.resume, for_resume=True) if args.resume else None
    out_dir = _run_dir(args.out) if main_process else None
    torch.manual_seed(args.seed)   # the same on every rank: the same model, clips and noise

    _log_start(args, env)
    t0 = time.perf_counter()
    data = _build_data(args, device)
    data_seconds = time.perf_counter() - t0
    _log_data(args, data, data_seconds)

    config, model, repa = _build_model(args, data, device)
    if resume is not None:
        if asdict(config) != resume["model_config"]:
            raise ValueError(f"--resume {args.resume}: the flags build {asdict(config)}, the "
                             f"checkpoint holds {resume['model_config']}")
        _restore_weights(resume, model, repa)
    _log_model(args, config, model, resume)
    _distribute(model, repa, device)
    history, optimizer, scheduler, train_seconds, rng = _train(args, model, repa, data, device,
                                                               resume=resume)
    latents = _sample_held_out(args, model, data, device)
    state = _checkpoint_state(model, repa, optimizer)
    if not main_process:
        return None
    samples, scores = _evaluate(args, latents, data)

    checkpoint = _save_checkpoint(args, out_dir, {**state, "history": history, "rng": rng},
                                  scheduler, config, data)
    loss_plot, samples_plot = _write_plots(args, out_dir, history, data["held_out"]["rgb"],
                                           samples)
    gifs = _write_gifs(out_dir, data["held_out"]["rgb"], samples, args.context_frames)
    start = resume["step"] if resume is not None else 0
    tokens = (args.batch_size * args.frames * len(VIEW_NAMES) * data["token_grid"][0]
              * data["token_grid"][1])
    summary = {
        **_final_losses(history, args.steps),
        **scores,
        "tokens_per_second": tokens * (args.steps - start) / train_seconds,
        "data_seconds": data_seconds,
        "train_seconds": train_seconds,
        "steps": args.steps,
        "resumed_from": start if resume is not None else None,
        "warmup": args.warmup,
        "data_cache": data["cached"],
        "device": str(device),
        "world_size": env.world_size,
        "out_dir": out_dir,
        "checkpoint": checkpoint,
        "metrics": os.path.join(out_dir, "metrics.json"),
        "loss_plot": loss_plot,
        "samples_plot": samples_plot,
        "sample_gifs": gifs,
        "total_seconds": time.perf_counter() - t_start,
        "cpu_seconds": time.process_time() - cpu_start,
    }
    with open(summary["metrics"], "w") as f:
        json.dump({"summary": summary, "args": vars(args), "model_config": asdict(config),
                   "history": history}, f, indent=1)
    _report(args, summary)
    return summary


def _final_losses(history: dict, steps: int) -> dict:
    """``final_<part>``: each loss part's mean over the last 10% of steps (None if absent)."""
    tail = max(1, steps // 10)

    def final(key):
        values = history.get(key)
        return sum(values[-tail:]) / len(values[-tail:]) if values else None

    return {f"final_{key}": final(key)
            for key in ("loss", "flow", "repa_spatial", "repa_temporal")}


def _save_checkpoint(args, out_dir: str, state: dict, scheduler, config, data) -> str:
    """Write ``checkpoint.pt`` to ``out_dir`` (atomically): ``state`` (``_checkpoint_state``
    plus ``history`` and ``rng``), the scheduler, the model, scene and codec configs, the
    flags and the step; returns its path."""
    checkpoint = os.path.join(out_dir, CHECKPOINT)
    atomic_save({
        **state,
        "scheduler": scheduler.state_dict(),
        "model_config": asdict(config),
        "scene_config": asdict(data["scene_cfg"]),
        "codec": {"patch_size": data["codec"].patch_size, "scale": data["codec"].scale},
        "args": vars(args),
        "step": args.steps,
    }, checkpoint)
    return checkpoint
