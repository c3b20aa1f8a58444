"""The short tables of ``README.md`` and ``benchmarks/RESULTS.md`` from a recorded run.

    python -m benchmarks.summary benchmarks/results/rows-<date>-<device>-<commit>.csv

For each op at its main benchmark shape, paiworld's rows and the peers a user would write
instead, all from the one run (one file); prints markdown.
"""
from __future__ import annotations

import argparse
import csv
from pathlib import Path

# (op, variant, shape substring, dtype) -> the peers shown, in order (substrings of names).
TABLE = [
    (("cross_view_attention", "fwd", "B8 H40 S3600 D128", "bfloat16"),
     ["auto + Geo-RoPE", "compiled ref Geo-RoPE + sdpa cudnn", "sdpa cudnn (no rope)"]),
    (("cross_view_attention", "fwd+bwd", "B8 H40 S3600 D128", "bfloat16"),
     ["auto + Geo-RoPE", "compiled ref Geo-RoPE + sdpa cudnn", "sdpa cudnn (no rope)"]),
    (("geo_rope_qk", "fwd", "B8 S3600 H40 D128", "bfloat16"),
     ["triton", "torch.compile(reference)", "eager reference"]),
    (("geo_rope_qk", "bwd", "B8 S3600 H40 D128", "bfloat16"),
     ["triton", "torch.compile(reference)", "eager reference"]),
    (("relation_loss", "fwd+bwd", "temporal", "bfloat16"),
     ["triton", "torch.compile(reference)", "eager reference"]),
    (("relation_loss", "fwd+bwd", "spatial", "bfloat16"),
     ["triton", "torch.compile(reference)", "eager reference"]),
    (("rope_qk", "fwd interleaved", "B8 S3600 H40 D128", "bfloat16"),
     ["triton", "torch.compile(reference)", "eager reference"]),
    (("rope_qk", "fwd+bwd interleaved", "B8 S3600 H40 D128", "bfloat16"),
     ["triton", "torch.compile(reference)", "eager reference"]),
    (("qk_norm_rope", "fwd Geo-RoPE", "B8 S3600 H40 D128", "bfloat16"),
     ["triton fused", "torch.compile(RMSNorm + reference RoPE)",
      "eager RMSNorm + reference RoPE"]),
    (("qk_norm_rope", "fwd+bwd Geo-RoPE", "B8 S3600 H40 D128", "bfloat16"),
     ["triton fused", "torch.compile(RMSNorm + reference RoPE)",
      "eager RMSNorm + reference RoPE"]),
    (("attention_masks", "fwd+bwd", "views", "bfloat16"),
     ["triton (masked)", "flex_attention compiled + block mask", "sdpa dense bool mask"]),
    (("attention_masks", "fwd+bwd", "causal frames", "bfloat16"),
     ["triton (masked)", "flex_attention compiled + block mask", "sdpa dense bool mask"]),
    (("train_step", "fwd+bwd+AdamW", "2B-like", "bfloat16"),
     ["paiworld", "PyTorch compiled", "PyTorch eager"]),
    (("train_step", "fwd+bwd+AdamW", "14B-like", "bfloat16"),
     ["paiworld", "PyTorch compiled", "PyTorch eager"]),
]
_HEAD = ("paiworld", "what a user writes: compiled", "plain: cuDNN or eager")


def summarize(path: Path) -> str:
    rows = list(csv.DictReader(open(path)))
    if not rows:
        return f"{path}: no rows"
    first = rows[0]
    lines = [f"{first['device']}, torch {first['torch']}, triton {first['triton']}, commit "
             f"{first['commit']}, {first['date']}; ceilings copy {first['copy_gbps']} GB/s, bf16 "
             f"matmul {first['matmul_tflops']} TFLOP/s.", "",
             "| op | shape | " + " | ".join(_HEAD) + " |", "|---|---|---:|---:|---:|"]
    for (op, variant, shape, dtype), peers in TABLE:
        group = [r for r in rows if r["op"] == op and r["variant"] == variant
                 and shape in r["shape"] and r["dtype"] == dtype and r["ms"]]
        if not group:
            continue
        cells = []
        for peer in peers:
            match = [r for r in group if r["peer"] == peer]
            cells.append(f"{float(match[0]['ms']):.3f} ({peer})" if match else "")
        lines.append(f"| {op} {variant} | {group[0]['shape']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rows", nargs="+", type=Path, help="rows files of recorded runs")
    args = parser.parse_args(argv)
    print("\n\n".join(summarize(p) for p in args.rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
