"""What a run prints, on rank 0 only and not with ``--quiet``: the log lines (``_log``), the
plain-text training progress bar (``ProgressBar``: loss parts, learning rate, tokens/s) and
the closing report of the summary (``_report``).
"""
from __future__ import annotations

import sys
import time

import torch

from paiworld import distributed as pdist

__all__ = ["ProgressBar", "_log", "_report"]


def _log(args, *parts, **kwargs) -> None:
    if not args.quiet and pdist.is_main_process():
        print(*parts, **kwargs, flush=True)


class ProgressBar:
    """A plain-text progress bar: redrawn in place on a terminal, a line every ~5% otherwise."""

    def __init__(self, total: int, enabled: bool, stream=None, width: int = 24):
        self.total = total
        self.enabled = enabled
        self.stream = stream if stream is not None else sys.stdout
        self.width = width
        self.tty = self.enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self.every = max(1, total // 20)
        self.start = time.perf_counter()

    def update(self, step: int, parts: dict[str, float], tokens_per_s: float, lr: float) -> None:
        """Show step ``step`` (1-based) with its loss ``parts``, throughput and learning rate."""
        if not self.enabled or (not self.tty and step % self.every and step != self.total):
            return
        filled = int(self.width * step / self.total)
        bar = "#" * filled + "." * (self.width - filled)
        elapsed = time.perf_counter() - self.start
        eta = elapsed / step * (self.total - step)
        losses = " ".join(f"{k} {v:.4f}" for k, v in parts.items())
        line = (f"[{bar}] {step}/{self.total} {losses} | lr {lr:.2e} | "
                f"{tokens_per_s / 1000:.1f}k tok/s | {elapsed:.0f}s, eta {eta:.0f}s")
        if self.tty:
            self.stream.write("\r" + line)
            if step == self.total:
                self.stream.write("\n")
        else:
            self.stream.write(line + "\n")
        self.stream.flush()


def _report(args, summary) -> None:
    s = summary
    repa = (f", REPA spatial {s['final_repa_spatial']:.4f}, temporal "
            f"{s['final_repa_temporal']:.4f}" if s["final_repa_spatial"] is not None else "")
    _log(args, f"trained {s['steps']} steps in {s['train_seconds']:.1f}s "
               f"({s['tokens_per_second'] / 1000:.1f}k tokens/s); final loss "
               f"{s['final_loss']:.4f} (flow {s['final_flow']:.4f}{repa})")
    _log(args, f"cross-view consistency over the generated frames (mean abs photometric "
               f"error of depth-warped views, lower is better; {s['consistency_coverage']:.0%} "
               f"of pixel pairs visible):")
    _log(args, f"  samples       {s['consistency_samples']:.4f}")
    _log(args, f"  ground truth  {s['consistency_ground_truth']:.4f}")
    _log(args, f"  samples vs ground truth, mean abs error {s['sample_l1']:.4f}")
    files = "checkpoint.pt, metrics.json" + (", loss.png, samples.png" if s["loss_plot"] else "")
    _log(args, f"run directory: {s['out_dir']} ({files}); {s['total_seconds']:.0f}s wall, "
               f"{s['cpu_seconds']:.0f} CPU-s on {torch.get_num_threads()} threads")
