"""Two source trees timed alike, and the two runs compared row by row.

    python benchmarks/compare.py run TREE --out FILE.json [--only ...] [--groups ...]
                                      [--peers ...] [--quick] [--warm]
    python benchmarks/compare.py diff BEFORE.json AFTER.json [--tolerance 0.05]
    python benchmarks/compare.py diff B1.json,B2.json A1.json,A2.json   # rounds: each row's min

``run`` times the suite's cases of the source tree ``TREE`` with that tree's own harness and
bench modules (``collect_cases``, ``measure_ceilings``, ``run_cases``), keeping the cases whose
peer names contain one of ``--peers`` (and group names one of ``--groups``), and writes the run
as JSON; run it as a script (by path) so that nothing of another tree is imported first.
``--warm`` calls every kept case once instead and times nothing: processes started side by
side with it fill Triton's disk cache, so the timed runs after them compile nothing. ``diff``
pairs the rows of two such runs (or ``results.json`` files of ``python -m benchmarks.run``) by
group and peer, with shape labels that only one side has dropped, and prints after/before per
row; it exits 1 when a row is slower than ``1 + tolerance`` times its before. Rows from
different devices are refused.
A side given as several comma-separated runs (rounds of before and after timed alternately)
takes each row's fastest round: a disturbed round (clocks, a neighbour on the host) only ever
slows a row down, and alternating puts both trees under the same drift.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path


def _run(args) -> int:
    tree = Path(args.tree).resolve()
    os.chdir(tree)
    sys.path.insert(0, str(tree))
    import torch
    from benchmarks import harness

    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    meta = harness.environment(device)
    meta["tree"] = str(tree)
    ceilings = {} if args.warm else harness.measure_ceilings(device, args.quick)
    rows = []
    for _, cases in harness.collect_cases(device, args.quick, args.only):
        if args.peers:
            cases = [c for c in cases if any(p in c.name for p in args.peers)]
        if args.groups:
            cases = [c for c in cases if any(g in c.group for g in args.groups)]
        if args.warm:
            for case in cases:
                case.fn()
            continue
        rows += harness.run_cases(cases, device, ceilings, log=lambda s: print(s, flush=True))
    Path(args.out).write_text(json.dumps({"meta": meta, "ceilings": ceilings, "rows": rows},
                                         indent=2))
    return 1 if any("error" in r for r in rows) else 0


def _key(row: dict) -> tuple:
    # Group names with a shape label (a token like "P1" or "quick") match those without it.
    group = " ".join(t for t in row["group"].split() if not re.fullmatch(r"P\d+|quick", t))
    return group, row["name"]


def _fastest(paths: str) -> dict:
    """The runs of comma-separated ``paths`` as one: their meta and, per row key, the row of
    the fastest round (rows in the first run's order)."""
    runs = [json.loads(Path(p).read_text()) for p in paths.split(",")]
    best: dict = {}
    for run in runs:
        for row in run["rows"]:
            if "ms" in row and (_key(row) not in best or row["ms"] < best[_key(row)]["ms"]):
                best[_key(row)] = row
    devices = sorted({run["meta"]["device_name"] for run in runs})
    return {"meta": runs[0]["meta"], "devices": devices, "rounds": len(runs),
            "rows": list(best.values())}


def _diff(args) -> int:
    before, after = _fastest(args.before), _fastest(args.after)
    if len(before["devices"]) + len(after["devices"]) != 2 or before["devices"] != after["devices"]:
        print(f"refused: runs on {before['devices']} vs {after['devices']}")
        return 2
    old = {_key(r): r for r in before["rows"]}
    slower = 0
    print(f"{'group':<56} {'peer':<34} {'before':>9} {'after':>9} {'ratio':>6}")
    for row in after["rows"]:
        ref = old.get(_key(row))
        if ref is None:
            continue
        ratio = row["ms"] / ref["ms"]
        flag = " SLOWER" if ratio > 1 + args.tolerance else ""
        slower += bool(flag)
        print(f"{_key(row)[0]:<56} {row['name']:<34} {ref['ms']:9.3f} {row['ms']:9.3f} "
              f"{ratio:6.3f}{flag}")
    where = {side: run["meta"].get("tree", run["meta"]["commit"]) for side, run in
             (("before", before), ("after", after))}
    print(f"{slower} of the paired rows slower than {1 + args.tolerance:.2f}x; before "
          f"{where['before']}, after {where['after']} (commit {after['meta']['commit']}), "
          f"{after['meta']['device_name']}, fastest of {before['rounds']} / {after['rounds']} "
          f"rounds")
    return 1 if slower else 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="time a tree's cases")
    run.add_argument("tree")
    run.add_argument("--out", required=True)
    run.add_argument("--only", nargs="*")
    run.add_argument("--peers", nargs="*")
    run.add_argument("--groups", nargs="*")
    run.add_argument("--quick", action="store_true")
    run.add_argument("--warm", action="store_true", help="call each case once, time nothing")
    diff = sub.add_parser("diff", help="compare two runs")
    diff.add_argument("before", help="a run's JSON, or several comma-separated (rounds)")
    diff.add_argument("after", help="likewise")
    diff.add_argument("--tolerance", type=float, default=0.05)
    args = parser.parse_args(argv)
    return _run(args) if args.command == "run" else _diff(args)


if __name__ == "__main__":
    raise SystemExit(main())
