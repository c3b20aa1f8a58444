"""The benchmark cases under pytest-benchmark: ``pytest benchmarks --benchmark-only``.

Quick shapes by default; set ``PAIWORLD_BENCH_FULL=1`` for the full shapes. Each timed
call synchronises the device so the timings cover the work, not just the launch.
"""
import os

import pytest
import torch

from benchmarks.harness import collect_cases, synchronize

DEVICE = torch.device("cuda" if torch.cuda.is_available() else "cpu")
QUICK = os.environ.get("PAIWORLD_BENCH_FULL", "0") != "1"
CASES = [case for _, cases in collect_cases(DEVICE, QUICK) for case in cases]


@pytest.mark.parametrize("case", CASES, ids=[f"{c.group} | {c.name}" for c in CASES])
def test_case(benchmark, case):
    def call():
        case.fn()
        synchronize(DEVICE)

    call()
    benchmark.group = case.group
    benchmark(call)

