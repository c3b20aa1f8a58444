"""paiworld benchmark suite: ``python -m benchmarks.run`` (table) or
``pytest benchmarks --benchmark-only`` (pytest-benchmark). Each ``bench_*.py`` module defines
``cases(device, quick) -> list[Case]``."""
