"""The demo's top layer: ``main`` (flags, the process group under ``torchrun``, teardown)
and the run it drives (``_run``): build the data and the model, train, sample and, on rank 0
alone, score the samples and write the run directory (``_run_dir``): ``checkpoint.pt``
(``_save_checkpoint``), the plots and ``metrics.json``, then print the report.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict

import torch

from paiworld import distributed as pdist
from paiworld.data import VIEW_NAMES

from .cli import _check_world_size, parse_args
from .clips import _build_data
from .console import _log, _report
from .evaluation import _evaluate, _sample_held_out
from .model import _build_model, _distribute
from .plots import _write_plots
from .training import _checkpoint_state, _train

__all__ = ["main", "_run", "_run_dir", "_save_checkpoint"]


def _run_dir(out: str | None) -> str:
    if out is None:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        out = os.path.join("runs", stamp)
        n = 1
        while os.path.exists(out):
            n += 1
            out = os.path.join("runs", f"{stamp}-{n}")
    os.makedirs(out, exist_ok=True)
    return out


def main(argv=None) -> dict | None:
    """Run the demo with command-line ``argv`` (default ``sys.argv[1:]``).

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
        all ranks together), ``data_seconds``, ``train_seconds``, ``total_seconds`` (wall),
        ``cpu_seconds`` (this process's CPU time), ``steps``, ``device``, ``world_size``,
        ``out_dir``, ``checkpoint``, ``metrics``, ``loss_plot``, ``samples_plot`` (None when
        matplotlib is missing); None on the other ranks.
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


def _run(args, env: pdist.DistributedEnv) -> dict | None:
    """One rank's run after the flag checks: data, model, training and sampling on every rank;
    rank 0 alone then scores, writes the run directory, reports and returns the summary."""
    t_start, cpu_start = time.perf_counter(), time.process_time()
    device = env.device
    main_process = pdist.is_main_process()
    out_dir = _run_dir(args.out) if main_process else None
    torch.manual_seed(args.seed)   # the same on every rank: the same model, clips and noise

    ranks = (f" x {env.world_size} ranks (frame-parallel, FSDP2)" if env.distributed else "")
    _log(args, f"paiworld demo: {args.train_clips} training clips of {len(VIEW_NAMES)} views x "
               f"{args.frames} frames at {args.image_size}x{args.image_size} px on {device}"
               f"{ranks}; cross-view {'on' if args.cross_view else 'off'}, "
               f"REPA {'on' if args.repa else 'off'}")
    t0 = time.perf_counter()
    data = _build_data(args, device)
    data_seconds = time.perf_counter() - t0
    _log(args, f"rendered and encoded the data in {data_seconds:.1f}s (latent grid "
               f"{tuple(data['train']['latent'].shape[-2:])}, token grid {data['token_grid']}, "
               f"codec scale {data['codec'].scale:.3f})")

    config, model, repa = _build_model(args, data, device)
    _log(args, f"MultiViewDiT: {sum(p.numel() for p in model.parameters()) / 1e6:.2f}M "
               f"parameters, dim {config.dim}, depth {config.depth}, heads {config.num_heads}, "
               f"cross-view layers {list(config.cross_view_layers)}, spatial-concat period "
               f"{config.spatial_concat_period}, REPA layer {config.repa_layer}")
    _distribute(model, repa, device)
    history, optimizer, scheduler, train_seconds = _train(args, model, repa, data, device)
    latents = _sample_held_out(args, model, data, device)
    state = _checkpoint_state(model, repa, optimizer)
    if not main_process:
        return None
    samples, score, score_gt, sample_l1 = _evaluate(args, latents, data)

    checkpoint = _save_checkpoint(args, out_dir, state, scheduler, config, data)
    loss_plot, samples_plot = _write_plots(args, out_dir, history, data["held_out"]["rgb"],
                                           samples)

    tail = max(1, args.steps // 10)

    def final(key):
        values = history.get(key)
        return sum(values[-tail:]) / len(values[-tail:]) if values else None

    tokens = (args.batch_size * args.frames * len(VIEW_NAMES) * data["token_grid"][0]
              * data["token_grid"][1])
    summary = {
        "final_loss": final("loss"),
        "final_flow": final("flow"),
        "final_repa_spatial": final("repa_spatial"),
        "final_repa_temporal": final("repa_temporal"),
        "consistency_samples": score.error,
        "consistency_ground_truth": score_gt.error,
        "consistency_coverage": score.coverage,
        "sample_l1": sample_l1,
        "tokens_per_second": tokens * args.steps / train_seconds,
        "data_seconds": data_seconds,
        "train_seconds": train_seconds,
        "steps": args.steps,
        "device": str(device),
        "world_size": env.world_size,
        "out_dir": out_dir,
        "checkpoint": checkpoint,
        "metrics": os.path.join(out_dir, "metrics.json"),
        "loss_plot": loss_plot,
        "samples_plot": samples_plot,
        "total_seconds": time.perf_counter() - t_start,
        "cpu_seconds": time.process_time() - cpu_start,
    }
    with open(summary["metrics"], "w") as f:
        json.dump({"summary": summary, "args": vars(args), "model_config": asdict(config),
                   "history": history}, f, indent=1)
    _report(args, summary)
    return summary


def _save_checkpoint(args, out_dir: str, state: dict, scheduler, config, data) -> str:
    """Write ``checkpoint.pt`` to ``out_dir``: ``state`` (``_checkpoint_state``), the
    scheduler, the model, scene and codec configs, the flags and the step; returns its path."""
    checkpoint = os.path.join(out_dir, "checkpoint.pt")
    torch.save({
        **state,
        "scheduler": scheduler.state_dict(),
        "model_config": asdict(config),
        "scene_config": asdict(data["scene_cfg"]),
        "codec": {"patch_size": data["codec"].patch_size, "scale": data["codec"].scale},
        "args": vars(args),
        "step": args.steps,
    }, checkpoint)
    return checkpoint
