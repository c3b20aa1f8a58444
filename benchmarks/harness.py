"""Benchmark harness: time cases, measure the card's ceilings in the same run, tabulate, save.

Times are medians: ``triton.testing.do_bench`` (CUDA events) on CUDA, a ``perf_counter``
loop on CPU. Ceilings are measured in the same run, not taken from datasheets: device copy
bandwidth (bytes read plus written) and matmul throughput (bf16 on CUDA, float32 on CPU).

A run's rows go to ``<out>/rows-<date>-<device>-<commit>.csv``, one row per (case, peer):
op, variant, shape, dtype, peer, ms and rates, with the device, versions, commit, date and
the run's ceilings on every row; the rows of one file that share op, variant, shape and dtype
are the peers of one measurement. ``benchmarks/results/`` keeps the recorded runs.
"""
from __future__ import annotations

import csv
import dataclasses
import importlib
import json
import os
import pkgutil
import platform
import re
import statistics
import subprocess
import time
import traceback
from pathlib import Path
from typing import Any, Callable

import torch

__all__ = ["Case", "time_ms", "measure_ceilings", "collect_cases", "run_cases",
           "format_markdown", "environment", "save", "ROW_FIELDS"]


@dataclasses.dataclass
class Case:
    """One timed callable: ``op`` ``variant`` (e.g. "fwd", "fwd+bwd") at ``shape`` in ``dtype``
    by ``peer``. ``flops`` and ``bytes`` give the rates; ``peak_memory`` also records the extra
    peak CUDA memory of one call. ``measure``, where given, times the case itself instead of
    ``time_ms(fn)``: it returns the row's ``ms`` and any other fields (``peak_mib``, ``extra``,
    ...), for cases that own their warm-up and state (a training step). ``graph``: time the
    callable's launches replayed from a CUDA graph (``time_ms(graph=True)``)."""

    op: str
    variant: str
    shape: str
    dtype: str
    peer: str
    fn: Callable[[], Any]
    flops: float = 0.0
    bytes: float = 0.0
    peak_memory: bool = False
    measure: Callable[[], dict] | None = None
    graph: bool = False

    @property
    def group(self) -> str:
        """What is measured: the peers of one group are compared."""
        return " ".join(p for p in (self.op, self.variant, self.shape, self.dtype) if p)

    @property
    def name(self) -> str:
        return self.peer


def dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).replace("torch.", "")


def relative_difference(got, want) -> float:
    """The largest difference of ``got``'s tensors to ``want``'s (pairwise), each relative to
    the largest magnitude of its ``want`` tensor: a tuning tool's check that a variant computes
    what the baseline does."""
    return max(float((g.float() - w.float()).abs().max() / w.float().abs().max())
               for g, w in zip(got, want))


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_ms(fn: Callable[[], Any], device: torch.device, *, budget_s: float = 0.5,
            graph: bool = False) -> float:
    """Median milliseconds of one call of ``fn``. ``graph`` (CUDA): its launches captured in a
    CUDA graph and replayed (``do_bench_cudagraph``, no host work between the kernels): the
    device time of a call, which is what it costs a training step whose host runs ahead of
    the GPU, where the plain timing of a short call measures its host side."""
    if device.type == "cuda":
        from triton.testing import do_bench, do_bench_cudagraph

        if graph:
            return float(do_bench_cudagraph(fn, rep=100, return_mode="median"))
        return float(do_bench(fn, warmup=25, rep=100, return_mode="median"))
    fn()
    times = []
    start = time.perf_counter()
    while len(times) < 5 or (time.perf_counter() - start < budget_s and len(times) < 200):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def peak_extra_bytes(fn: Callable[[], Any], device: torch.device) -> float | None:
    """Peak CUDA memory allocated during one call beyond what was allocated before it."""
    if device.type != "cuda":
        return None
    synchronize(device)
    torch.cuda.reset_peak_memory_stats(device)
    before = torch.cuda.memory_allocated(device)
    fn()
    synchronize(device)
    return float(torch.cuda.max_memory_allocated(device) - before)


def compiled_flex_attention() -> Callable[..., torch.Tensor]:
    """``flex_attention`` compiled (static shapes) as a peer: ``fn(q, k, v, **kwargs)`` with
    FlexAttention's arguments, q/k/v ``(B, H, S, D)``. Each shape, mask and grad mode is one
    compile of ``flex_attention``, shared by every benchmark of the process: more than Dynamo's
    default recompile limit, past which the call would run FlexAttention's eager path (every
    score materialised). The calls raise the limit and fail rather than fall back."""
    from torch.nn.attention.flex_attention import flex_attention

    compiled = torch.compile(flex_attention, dynamic=False)

    def run(q, k, v, **kwargs):
        with torch._dynamo.config.patch(recompile_limit=64, fail_on_recompile_limit_hit=True):
            return compiled(q, k, v, **kwargs)
    return run


def measure_ceilings(device: torch.device, quick: bool) -> dict:
    """Copy bandwidth (GB/s, read + write) and matmul rate (TFLOP/s) of ``device``."""
    if device.type == "cuda":
        nbytes = (256 if quick else 2048) << 20
        n = 4096 if quick else 8192
        mm_dtype = torch.bfloat16
    else:
        nbytes = 64 << 20
        n = 1024
        mm_dtype = torch.float32
    src = torch.randn(nbytes // 4, device=device)
    dst = torch.empty_like(src)
    t_copy = time_ms(lambda: dst.copy_(src), device)
    a = torch.randn(n, n, device=device, dtype=mm_dtype)
    b = torch.randn(n, n, device=device, dtype=mm_dtype)
    t_mm = time_ms(lambda: a @ b, device)
    return {
        "copy_bytes": 2 * nbytes, "copy_ms": t_copy, "copy_gbps": 2 * nbytes / t_copy / 1e6,
        "matmul_n": n, "matmul_dtype": dtype_name(mm_dtype),
        "matmul_ms": t_mm, "matmul_tflops": 2 * n ** 3 / t_mm / 1e9,
    }


def collect_cases(device: torch.device, quick: bool, only: list[str] | None = None):
    """``(module name, cases)`` for every ``benchmarks/bench_*.py`` (optionally filtered)."""
    import benchmarks

    out = []
    for info in sorted(pkgutil.iter_modules(benchmarks.__path__), key=lambda m: m.name):
        if not info.name.startswith("bench_"):
            continue
        if only and not any(o in info.name for o in only):
            continue
        module = importlib.import_module(f"benchmarks.{info.name}")
        out.append((info.name, module.cases(device, quick)))
    return out


def _time_round(case: Case, device: torch.device) -> dict:
    """One timing of ``case``: its own ``measure``, else ``time_ms`` of its callable."""
    if case.measure is not None:
        return case.measure()
    return {"ms": time_ms(case.fn, device, graph=case.graph)}


def _error_text(err: Exception) -> str:
    first = str(err).splitlines()[0][:160] if str(err) else ""
    return f"{type(err).__name__}: {first}"


def _finish(row: dict, case: Case, device: torch.device, ceilings: dict) -> None:
    """The rates of a timed row, its rounds' times in ``extra``, and the peak memory of one
    more call where the case asks for it."""
    ms = row["ms"]
    if case.flops:
        row["tflops"] = case.flops / ms / 1e9
        row["pct_matmul"] = 100 * row["tflops"] / ceilings["matmul_tflops"]
    if case.bytes:
        row["gbps"] = case.bytes / ms / 1e6
        row["pct_copy"] = 100 * row["gbps"] / ceilings["copy_gbps"]
    if len(row["ms_rounds"]) > 1:
        rounds = "rounds " + " / ".join(f"{t:.3f}" for t in row["ms_rounds"]) + " ms"
        row["extra"] = "; ".join(x for x in (row.get("extra"), rounds) if x)
    if case.peak_memory and case.measure is None:
        peak = peak_extra_bytes(case.fn, device)
        if peak is not None:
            row["peak_mib"] = peak / 2 ** 20


def run_cases(cases: list[Case], device: torch.device, ceilings: dict, log=print,
              rounds: int = 1) -> list[dict]:
    """Time every case; a failing case is recorded with its error and the run goes on.

    With ``rounds`` > 1 the cases are timed one after another, ``rounds`` times over, and each
    row keeps its fastest round (its fields from that round; every round's ms in
    ``ms_rounds`` and ``extra``): a drift of the card's clocks during the run then reaches
    every peer instead of whichever ran during it."""
    rows = [{"op": c.op, "variant": c.variant, "shape": c.shape, "dtype": c.dtype,
             "peer": c.peer, "group": c.group, "name": c.name, "ms_rounds": []} for c in cases]
    for round_ in range(rounds):
        for case, row in zip(cases, rows):
            try:
                if "error" not in row:
                    timed = _time_round(case, device)
                    row["ms_rounds"].append(timed["ms"])
                    if "ms" not in row or timed["ms"] < row["ms"]:
                        row.update(timed)
                if round_ == rounds - 1 and "error" not in row:
                    _finish(row, case, device, ceilings)
            except Exception as err:  # a peer failing (compile error, OOM) must not stop the run
                row["error"] = _error_text(err)
                log(traceback.format_exc())
            if device.type == "cuda":
                torch.cuda.empty_cache()
            if round_ == rounds - 1:
                log(_row_text(row))
    return rows


def _fmt(row: dict, key: str, spec: str) -> str:
    return format(row[key], spec) if key in row else ""


def _row_text(row: dict) -> str:
    if "error" in row:
        return f"{row['group']:<44} {row['name']:<34} ERROR {row['error']}"
    rates = [f"{row[key]:8.3g} {unit}" for key, unit in (("tflops", "TFLOP/s"), ("gbps", "GB/s"))
             if key in row]
    extra = f" | {row['extra']}" if row.get("extra") else ""
    return f"{row['group']:<44} {row['name']:<34} {row['ms']:9.3f} ms " + " ".join(rates) + extra


# The peers a group's speed-up is measured against, in order of preference: what a user
# would write (the compiled reference, or compiled PyTorch pieces around SDPA).
BASELINE_PEERS = ("torch.compile(reference)", "torch.compile(RMSNorm + reference RoPE)",
                  "compiled ref Geo-RoPE + sdpa cudnn",
                  "PyTorch compiled", "PyTorch eager", "eager ref Geo-RoPE + sdpa",
                  "sdpa dense bool mask")


def baseline_of(members: list[dict]) -> dict | None:
    """The group's baseline row: the first of ``BASELINE_PEERS`` timed in it, else its
    slowest peer; None when nothing was timed."""
    timed = [r for r in members if "ms" in r]
    for name in BASELINE_PEERS:
        for r in timed:
            if r["name"] == name:
                return r
    return max(timed, key=lambda r: r["ms"]) if timed else None


def format_markdown(rows: list[dict], ceilings: dict, meta: dict) -> str:
    """A markdown table per group, with speed-up against the group's baseline
    (``baseline_of``), and each row's ``extra`` notes below it."""
    lines = [
        f"Device: {meta['device_name']}; torch {meta['torch']}, triton {meta['triton']}; "
        f"commit {meta['commit']}; {meta['date']}",
        "",
        f"Ceilings in this run: copy {ceilings['copy_gbps']:.0f} GB/s "
        f"({ceilings['copy_bytes'] / 2 ** 30:.2f} GiB moved in {ceilings['copy_ms']:.3f} ms); "
        f"{ceilings['matmul_dtype']} matmul {ceilings['matmul_n']}^3 "
        f"{ceilings['matmul_tflops']:.3g} TFLOP/s.",
        "",
    ]
    groups: dict[str, list[dict]] = {}
    for row in rows:
        groups.setdefault(row["group"], []).append(row)
    for group, members in groups.items():
        base = baseline_of(members)
        lines += [f"### {group}", "",
                  "| peer | ms | TFLOP/s | % matmul | GB/s | % copy | peak MiB | "
                  f"vs {base['name'] if base else '-'} |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|"]
        for r in members:
            if "error" in r:
                lines.append(f"| {r['name']} | error: {r['error']} | | | | | | |")
                continue
            lines.append(
                f"| {r['name']} | {r['ms']:.3f} | {_fmt(r, 'tflops', '.3g')} | "
                f"{_fmt(r, 'pct_matmul', '.0f')} | {_fmt(r, 'gbps', '.0f')} | "
                f"{_fmt(r, 'pct_copy', '.0f')} | {_fmt(r, 'peak_mib', '.0f')} | "
                f"{base['ms'] / r['ms']:.2f}x |")
        lines.append("")
        lines += [f"- {r['name']}: {r['extra']}" for r in members if r.get("extra")]
        if any(r.get("extra") for r in members):
            lines.append("")
    return "\n".join(lines)


def environment(device: torch.device) -> dict:
    try:
        import triton

        triton_version = triton.__version__
    except ImportError:
        triton_version = "not installed"
    # PAIWORLD_COMMIT names the commit of a tree that is not a checkout (a `git archive`),
    # where git would answer for whatever repository encloses it.
    commit = os.environ.get("PAIWORLD_COMMIT", "")
    try:
        commit = commit or subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
            cwd=Path(__file__).parent).stdout.strip() or "unknown"
    except OSError:
        commit = "unknown"
    name = (torch.cuda.get_device_name(device) if device.type == "cuda"
            else f"CPU {platform.processor() or platform.machine()}, "
                 f"{torch.get_num_threads()} threads")
    return {"device_name": name, "torch": torch.__version__, "triton": triton_version,
            "commit": commit, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


ROW_FIELDS = ("date", "commit", "device", "torch", "triton", "op", "variant", "shape", "dtype",
              "peer", "ms", "tflops", "pct_matmul", "gbps", "pct_copy", "peak_mib", "error",
              "copy_gbps", "matmul_tflops", "extra")


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", text).strip("-").lower()[:40]


def save(out_dir: Path, rows: list[dict], ceilings: dict, meta: dict) -> list[Path]:
    """Write ``results.json`` (the whole run), ``results.md`` (its tables) and the rows file
    (``rows-<date>-<device>-<commit>.csv``) to ``out_dir``; returns their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path = out_dir / "results.json"
    md_path = out_dir / "results.md"
    json_path.write_text(json.dumps({"meta": meta, "ceilings": ceilings, "rows": rows}, indent=2))
    md_path.write_text(format_markdown(rows, ceilings, meta))
    day = meta["date"].split()[0]
    csv_path = out_dir / f"rows-{day}-{_slug(meta['device_name'])}-{meta['commit']}.csv"
    run = {"date": meta["date"], "commit": meta["commit"], "device": meta["device_name"],
           "torch": meta["torch"], "triton": meta["triton"],
           "copy_gbps": f"{ceilings['copy_gbps']:.0f}",
           "matmul_tflops": f"{ceilings['matmul_tflops']:.1f}"}
    with open(csv_path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=ROW_FIELDS)
        writer.writeheader()
        for row in rows:
            values = {k: (f"{v:.5g}" if isinstance(v, float) else v) for k, v in row.items()
                      if k in ROW_FIELDS}
            writer.writerow({**run, **values})
    return [json_path, md_path, csv_path]
