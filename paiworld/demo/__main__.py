"""The command-line entry point, ``python -m paiworld.demo [flags]`` and ``torchrun
--nproc-per-node N -m paiworld.demo [flags]`` (training: every process runs
``paiworld.demo.run.main`` with its command-line flags), and ``python -m paiworld.demo sample
RUN_DIR [flags]`` (``paiworld.demo.sample.main``). Only a first argument ``sample`` selects
the sub-command: the training flags take no positional argument.
"""
from __future__ import annotations

import sys

from paiworld.demo import sample
from paiworld.demo.run import main

__all__ = ["entry", "main"]


def entry(argv=None):
    """Dispatch ``argv`` (default ``sys.argv[1:]``): ``["sample", ...]`` to the ``sample``
    sub-command, anything else to training; returns the command's summary."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["sample"]:
        return sample.main(argv[1:])
    return main(argv)


if __name__ == "__main__":
    entry()
