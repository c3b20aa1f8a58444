"""What a run prints, on rank 0 only and not with ``--quiet``: the log lines (``_log``), the
tqdm progress bars on stderr (``progress``: rendering, sampling; ``ProgressBar``: training,
with the loss parts, learning rate and tokens/s as postfix) and the closing report of the
summary (``_report``).

tqdm (the ``demo`` extra) is imported only when a bar is shown; without it the run shows no
bars and says so once on stderr. Bars are cleared when they finish: the log lines that follow
keep what they measured (the training bar leaves one line with its last step).
"""
from __future__ import annotations

import sys

import torch

from paiworld import distributed as pdist

__all__ = ["ProgressBar", "CountingCalls", "_bars_enabled", "_load_tqdm", "_log", "_report",
           "progress"]

_NOTED: set[str] = set()  # notes already printed by this process


def _log(args, *parts, **kwargs) -> None:
    if not args.quiet and pdist.is_main_process():
        print(*parts, **kwargs, flush=True)


def _note_once(text: str) -> None:
    if text not in _NOTED:
        _NOTED.add(text)
        print(text, file=sys.stderr, flush=True)


def _load_tqdm():
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm


def _bars_enabled(args) -> bool:
    """Whether this process shows progress bars: rank 0 without ``--quiet``."""
    return not args.quiet and pdist.is_main_process()


class _NoBar:
    """What ``progress`` returns when no bar is shown: tqdm's methods, doing nothing."""

    n = 0

    def update(self, n: int = 1) -> None:
        pass

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass


def progress(total: int, enabled: bool, desc: str, unit: str, *, initial: int = 0):
    """A progress bar of ``total`` ``unit`` s, starting at ``initial``.

    Returns a ``tqdm`` bar on stderr (cleared when closed; a context manager) when
    ``enabled`` and tqdm is installed, else an object with the same ``update``,
    ``set_postfix_str`` and ``close`` that does nothing (tqdm missing: with a one-line note
    on stderr, once per process).
    """
    if not enabled:
        return _NoBar()
    tqdm = _load_tqdm()
    if tqdm is None:
        _note_once("note: tqdm is not installed (pip install 'paiworld[demo]'); running "
                   "without progress bars")
        return _NoBar()
    return tqdm(total=total, initial=initial, desc=desc, unit=unit, leave=False,
                dynamic_ncols=True, file=sys.stderr)


class CountingCalls:
    """``fn`` that advances ``bar`` by one per call (e.g. a model, once per Euler step);
    other attributes are ``fn``'s."""

    def __init__(self, fn, bar):
        self._fn = fn
        self._bar = bar

    def __call__(self, *args, **kwargs):
        out = self._fn(*args, **kwargs)
        self._bar.update(1)
        return out

    def __getattr__(self, name):
        if name in ("_fn", "_bar"):   # not set yet (e.g. while copying): no recursion
            raise AttributeError(name)
        return getattr(self._fn, name)


class ProgressBar:
    """Training progress: a ``progress`` bar of the steps whose postfix is the last step's
    loss parts, learning rate and tokens/s; at step ``total`` it closes and prints that
    step's values as one line on stdout (``step N/N loss ... | lr ... | ... tok/s``), with
    or without tqdm.

    Args:
        total: the last step (``--steps``).
        enabled: show anything at all (``_bars_enabled``).
        initial: the step already done (a resumed run's checkpoint step).
    """

    def __init__(self, total: int, enabled: bool, *, initial: int = 0):
        self.total = total
        self.enabled = enabled
        self.step = initial
        self.bar = progress(total, enabled, "train", "step", initial=initial)

    def update(self, step: int, parts: dict[str, float], tokens_per_s: float, lr: float) -> None:
        """Show step ``step`` (1-based) with its loss ``parts``, throughput and learning rate."""
        if not self.enabled:
            return
        losses = " ".join(f"{k} {v:.4f}" for k, v in parts.items())
        text = f"{losses} | lr {lr:.2e} | {tokens_per_s / 1000:.1f}k tok/s"
        self.bar.set_postfix_str(text, refresh=False)
        self.bar.update(step - self.step)
        self.step = step
        if step == self.total:
            self.bar.close()
            print(f"step {step}/{self.total} {text}", flush=True)


def _report(args, summary) -> None:
    s = summary
    repa = (f", REPA spatial {s['final_repa_spatial']:.4f}, temporal "
            f"{s['final_repa_temporal']:.4f}" if s["final_repa_spatial"] is not None else "")
    resumed = (f" (resumed at step {s['resumed_from']})" if s.get("resumed_from") else "")
    _log(args, f"trained {s['steps']} steps{resumed} in {s['train_seconds']:.1f}s "
               f"({s['tokens_per_second'] / 1000:.1f}k tokens/s); final loss "
               f"{s['final_loss']:.4f} (flow {s['final_flow']:.4f}{repa})")
    _report_scores(args, s)
    files = ["checkpoint.pt", "metrics.json"]
    if s["loss_plot"]:
        files += ["loss.png", "samples.png"]
    if s.get("sample_gifs"):
        files.append("samples_<view>.gif")
    _log(args, f"run directory: {s['out_dir']} ({', '.join(files)}); {s['total_seconds']:.0f}s "
               f"wall, {s['cpu_seconds']:.0f} CPU-s on {torch.get_num_threads()} threads")


def _report_scores(args, s) -> None:
    """The consistency scores of a summary (a training run's or the ``sample`` command's)."""
    _log(args, f"cross-view consistency over the generated frames (mean abs photometric "
               f"error of depth-warped views, lower is better; {s['consistency_coverage']:.0%} "
               f"of pixel pairs visible):")
    _log(args, f"  samples       {s['consistency_samples']:.4f}")
    _log(args, f"  ground truth  {s['consistency_ground_truth']:.4f}")
    _log(args, f"  samples vs ground truth, mean abs error {s['sample_l1']:.4f}")
