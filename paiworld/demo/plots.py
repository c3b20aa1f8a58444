"""The run directory's figures, ``loss.png`` (loss parts per step and their moving average)
and ``samples.png`` (sampled frames under the ground truth), and the animations
``samples_<view>.gif`` (per view, each clip's ground truth and sample side by side, one GIF
frame per clip frame). matplotlib (the ``demo`` extra) is imported only here and only when
plotting, with the Agg backend; the GIFs need PIL (Pillow, which matplotlib brings). Without
either, its files are skipped with a note on stderr.
"""
from __future__ import annotations

import os
import sys

import torch

from paiworld.data import VIEW_NAMES

__all__ = ["_load_pil_image", "_load_pyplot", "_plot_losses", "_plot_samples", "_write_gifs",
           "_write_plots", "_write_samples_plot"]


def _load_pyplot():
    try:
        import matplotlib
    except ImportError:
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _load_pil_image():
    try:
        from PIL import Image
    except ImportError:
        return None
    return Image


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


def _no_pyplot(files: str) -> None:
    print(f"note: matplotlib is not installed (pip install 'paiworld[demo]'); skipping {files}",
          file=sys.stderr)


def _write_plots(args, out_dir, history, truth, samples):
    """``(loss_plot, samples_plot)`` paths, or Nones (with a note) without matplotlib."""
    plt = _load_pyplot()
    if plt is None:
        _no_pyplot("loss.png and samples.png")
        return None, None
    loss_plot = os.path.join(out_dir, "loss.png")
    samples_plot = os.path.join(out_dir, "samples.png")
    _plot_losses(plt, history, loss_plot)
    _plot_samples(plt, truth, samples, args.context_frames, samples_plot)
    return loss_plot, samples_plot


def _write_samples_plot(out_dir, truth, samples, context_frames: int) -> str | None:
    """``samples.png``'s path, or None (with a note) without matplotlib."""
    plt = _load_pyplot()
    if plt is None:
        _no_pyplot("samples.png")
        return None
    path = os.path.join(out_dir, "samples.png")
    _plot_samples(plt, truth, samples, context_frames, path)
    return path


def _gif_frame(truth, samples, v: int, f: int, clips: int, context: bool) -> torch.Tensor:
    """``(H', W', 3)`` uint8: per clip a row, ground truth | sample, split by a 1-pixel line
    (blue on context frames, white on generated ones) and rows by a black one."""
    H, W = truth.shape[-2:]
    colour = torch.tensor([0.3, 0.5, 1.0] if context else [1.0, 1.0, 1.0]).view(3, 1, 1)
    rows = []
    for b in range(clips):
        pair = [truth[b, v, :, f].cpu(), colour.expand(3, H, 1), samples[b, v, :, f].cpu()]
        rows += [torch.cat(pair, dim=-1), torch.zeros(3, 1, 2 * W + 1)]
    grid = torch.cat(rows[:-1], dim=-2).clamp(0, 1)
    return (grid * 255).round().to(torch.uint8).permute(1, 2, 0).contiguous()


def _write_gifs(out_dir, truth: torch.Tensor, samples: torch.Tensor, context_frames: int,
                max_clips: int = 2, frame_ms: int = 400) -> list[str] | None:
    """Write ``samples_<view>.gif`` per view: GIF frame ``t`` shows frame ``t`` of the
    first ``max_clips`` clips, ground truth left and sample right, upscaled (nearest) to at
    least 128 pixels a side, looping.

    Args:
        truth, samples: ``(B, V, 3, T, H, W)`` in ``[0, 1]``.
        context_frames: the leading frames marked as context (their split line is blue).

    Returns:
        the paths, by view order, or None (with a note) without PIL.
    """
    Image = _load_pil_image()
    if Image is None:
        print("note: PIL is not installed (pip install pillow, or 'paiworld[demo]'); skipping "
              "samples_<view>.gif", file=sys.stderr)
        return None
    B, V, _, T, H, W = truth.shape
    clips = min(B, max_clips)
    scale = max(1, -(-128 // H))
    nearest = getattr(Image, "Resampling", Image).NEAREST
    paths = []
    for v, name in enumerate(VIEW_NAMES[:V]):
        frames = []
        for f in range(T):
            img = Image.fromarray(_gif_frame(truth, samples, v, f, clips,
                                             f < context_frames).numpy())
            frames.append(img.resize((img.width * scale, img.height * scale), nearest))
        path = os.path.join(out_dir, f"samples_{name}.gif")
        frames[0].save(path, save_all=True, append_images=frames[1:], duration=frame_ms,
                       loop=0)
        paths.append(path)
    return paths
