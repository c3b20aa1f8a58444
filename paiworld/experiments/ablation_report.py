"""The ablation's report: ``table.md`` (mean and spread per row), ``chart.png`` (a bar per row
and metric with every seed's value as a dot) and ``samples.png`` (the rows' sample grids of
one seed side by side). matplotlib is imported only to draw; without it the figures are
skipped with a note on stderr, as in the demo.
"""
from __future__ import annotations

import os
import sys

__all__ = ["METRICS", "write_chart", "write_samples", "write_table"]

# (key, label, which way is better)
METRICS: tuple[tuple[str, str, str], ...] = (
    ("consistency", "consistency with the other views", "lower"),
    ("context_consistency", "consistency with the context view", "lower"),
    ("psnr", "PSNR (dB)", "higher"),
    ("ssim", "SSIM", "higher"),
)


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        print("note: matplotlib is not installed (pip install 'paiworld[demo]'); skipping "
              "the ablation's figures", file=sys.stderr)
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def write_table(out: str, table: dict, ground_truth: dict, meta: dict) -> str:
    """``table.md``: one line per row, ``mean ± std`` per metric over the seeds, and the
    ground truth's own scores; returns its path."""
    head = "| row | " + " | ".join(f"{label} ({better} is better)"
                                   for _, label, better in METRICS) + " |"
    lines = [f"Ablation, preset {meta['preset']}, {meta['seeds']} seeds, on {meta['device']} "
             f"({meta['seconds']:.0f} s); mean ± std over the seeds.", "", head,
             "|---|" + "---:|" * len(METRICS)]
    for row, scores in table.items():
        cells = [f"{scores[key]['mean']:.4f} ± {scores[key]['std']:.4f}" if key in scores
                 else "-" for key, _, _ in METRICS]
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    truth = [f"{ground_truth[key]:.4f}" if ground_truth.get(key) is not None else "-"
             for key, _, _ in METRICS]
    lines.append("| ground truth | " + " | ".join(truth) + " |")
    path = os.path.join(out, "table.md")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
    return path


def write_chart(out: str, records: list[dict], table: dict, rows: list[str]) -> str | None:
    """``chart.png``: per metric, a bar per row (the mean) with each seed's value as a dot."""
    plt = _pyplot()
    if plt is None:
        return None
    fig, axes = plt.subplots(1, len(METRICS), figsize=(4 * len(METRICS), 3.6), squeeze=False)
    for ax, (key, label, better) in zip(axes[0], METRICS):
        means = [table[row][key]["mean"] if key in table[row] else 0.0 for row in rows]
        ax.bar(range(len(rows)), means, color="#9bb7d4", edgecolor="#2b4c6f")
        for i, row in enumerate(rows):
            values = [r[key] for r in records if r["row"] == row and r[key] is not None]
            offsets = [0.12 * (j - (len(values) - 1) / 2) for j in range(len(values))]
            ax.scatter([i + o for o in offsets], values, color="#c0392b", s=14, zorder=3)
        ax.set_xticks(range(len(rows)), rows, rotation=20)
        ax.set_title(f"{label}\n({better} is better)", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
        finite = [v for r in records for v in [r[key]] if v is not None]
        if finite and better == "higher":
            ax.set_ylim(min(finite) * 0.95, max(finite) * 1.02)
    fig.suptitle("bars: mean over seeds; dots: one seed each", fontsize=9)
    fig.tight_layout()
    path = os.path.join(out, "chart.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_samples(out: str, records: list[dict], rows: list[str], seed: int = 0) -> str | None:
    """``samples.png``: the runs of ``seed`` side by side, one demo ``samples.png`` per row."""
    plt = _pyplot()
    if plt is None:
        return None
    runs = {r["row"]: r["out_dir"] for r in records if r["seed"] == seed}
    images = [(row, os.path.join(runs[row], "samples.png")) for row in rows if row in runs]
    images = [(row, path) for row, path in images if os.path.exists(path)]
    if not images:
        return None
    pictures = [plt.imread(path) for _, path in images]
    height, width = pictures[0].shape[:2]  # every row's grid has the same layout
    fig, axes = plt.subplots(1, len(images), squeeze=False,
                             figsize=(5 * len(images), 5 * height / width + 0.8))
    for ax, (row, _), picture in zip(axes[0], images, pictures):
        ax.imshow(picture)
        ax.set_title(row, fontsize=11)
        ax.axis("off")
    fig.suptitle(f"held-out samples, seed {seed} (each: ground truth over sample per view)",
                 fontsize=10)
    fig.tight_layout()
    path = os.path.join(out, "samples.png")
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return path
