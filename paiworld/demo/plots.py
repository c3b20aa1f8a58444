"""The run directory's figures, ``loss.png`` (loss parts per step and their moving average)
and ``samples.png`` (sampled frames under the ground truth). matplotlib (the ``demo``
extra) is imported only here and only when plotting, with the Agg backend; without it the
figures are skipped with a note on stderr.
"""
from __future__ import annotations

import os
import sys

import torch

from paiworld.data import VIEW_NAMES

__all__ = ["_load_pyplot", "_plot_losses", "_plot_samples", "_write_plots"]


def _load_pyplot():
    try:
        import matplotlib
    except ImportError:
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _plot_losses(plt, history: dict, path: str) -> None:
    fig, ax = plt.subplots(figsize=(7, 4))
    steps = history["step"]
    for key, label in (("loss", "total"), ("flow", "flow matching"),
                       ("repa_spatial", "REPA spatial"), ("repa_temporal", "REPA temporal")):
        values = history.get(key)
        if not values:
            continue
        line, = ax.plot(steps, values, alpha=0.25, linewidth=0.8)
        k = max(1, len(values) // 25)
        smooth = [sum(values[max(0, i - k + 1):i + 1]) / len(values[max(0, i - k + 1):i + 1])
                  for i in range(len(values))]
        ax.plot(steps, smooth, color=line.get_color(), label=label, linewidth=1.6)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("training loss (faint: per step; solid: moving average)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_samples(plt, truth: torch.Tensor, samples: torch.Tensor, context_frames: int,
                  path: str, max_clips: int = 2) -> None:
    """Rows: per clip and view, ground truth then sample; columns: frames."""
    B, V, _, T = truth.shape[:4]
    clips = min(B, max_clips)
    fig, axes = plt.subplots(clips * V * 2, T, figsize=(1.25 * T + 1.2, 1.25 * clips * V * 2),
                             squeeze=False)
    for b in range(clips):
        for v in range(V):
            for kind, images in enumerate((truth, samples)):
                row = (b * V + v) * 2 + kind
                for f in range(T):
                    ax = axes[row, f]
                    ax.imshow(images[b, v, :, f].permute(1, 2, 0).clamp(0, 1).cpu().numpy(),
                              interpolation="nearest")
                    ax.set_xticks([])
                    ax.set_yticks([])
                    if row == 0:
                        ax.set_title(f"t={f}" + (" (ctx)" if f < context_frames else ""),
                                     fontsize=8)
                    if f == 0:
                        ax.set_ylabel(f"clip {b}\n{VIEW_NAMES[v]}\n{('truth', 'sample')[kind]}",
                                      fontsize=7)
    fig.suptitle("each view: ground truth (upper row), sample (lower row)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _write_plots(args, out_dir, history, truth, samples):
    """``(loss_plot, samples_plot)`` paths, or Nones (with a note) without matplotlib."""
    plt = _load_pyplot()
    if plt is None:
        print("note: matplotlib is not installed (pip install 'paiworld[demo]'); skipping "
              "loss.png and samples.png", file=sys.stderr)
        return None, None
    loss_plot = os.path.join(out_dir, "loss.png")
    samples_plot = os.path.join(out_dir, "samples.png")
    _plot_losses(plt, history, loss_plot)
    _plot_samples(plt, truth, samples, args.context_frames, samples_plot)
    return loss_plot, samples_plot
