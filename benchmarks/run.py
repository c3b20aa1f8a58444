"""Run the benchmark suite: time every op and its peers, print and save the tables and rows.

    python -m benchmarks.run            # the full shapes (meant for the GPU)
    python -m benchmarks.run --quick    # the small default config (CPU or GPU, seconds)
    python -m benchmarks.run --only attention --out /tmp/bench
    python -m benchmarks.run --only cross_view --groups D256 D32   # groups whose names match
    python -m benchmarks.run --peers triton auto cudnn            # peers whose names match
    python -m benchmarks.run --only cross_view --rounds 3         # each case's fastest of 3

Writes ``results.json``, ``results.md`` and the rows file ``rows-<date>-<device>-<commit>.csv``
to ``--out`` (``benchmarks/harness.py`` says what a row holds); recorded runs are kept in
``benchmarks/results/``.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch

from benchmarks.harness import collect_cases, environment, format_markdown, measure_ceilings, \
    run_cases, save


def _keep(cases, groups, peers):
    if groups:
        cases = [c for c in cases if any(g in c.group for g in groups)]
    if peers:
        cases = [c for c in cases if any(p in c.peer for p in peers)]
    return cases


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small default shapes")
    parser.add_argument("--only", nargs="*", help="substrings of bench_* module names")
    parser.add_argument("--groups", nargs="*", help="substrings of case group names to keep")
    parser.add_argument("--peers", nargs="*", help="substrings of peer names to keep")
    parser.add_argument("--device", default=None, help="default: cuda if available, else cpu")
    parser.add_argument("--out", default="benchmarks/out", help="directory for the outputs")
    parser.add_argument("--rounds", type=int, default=1,
                        help="time a module's cases this many times over, one after another, "
                             "each keeping its fastest round (harness.run_cases)")
    args = parser.parse_args(argv)
    if args.rounds < 1:
        parser.error(f"--rounds must be at least 1, got {args.rounds}")
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda given but no CUDA device is available")
    meta = environment(device)
    print(f"# paiworld benchmarks on {meta['device_name']} (quick={args.quick})", flush=True)
    ceilings = measure_ceilings(device, args.quick)
    print(f"ceilings: copy {ceilings['copy_gbps']:.0f} GB/s, {ceilings['matmul_dtype']} matmul "
          f"{ceilings['matmul_tflops']:.3g} TFLOP/s", flush=True)
    rows = []
    for module, cases in collect_cases(device, args.quick, args.only):
        cases = _keep(cases, args.groups, args.peers)
        print(f"## {module}: {len(cases)} cases", flush=True)
        rows += run_cases(cases, device, ceilings, log=lambda s: print(s, flush=True),
                          rounds=args.rounds)
    paths = save(Path(args.out), rows, ceilings, meta)
    print()
    print(format_markdown(rows, ceilings, meta))
    print("saved " + ", ".join(str(p) for p in paths))
    return 1 if any("error" in r for r in rows) else 0


if __name__ == "__main__":
    raise SystemExit(main())
