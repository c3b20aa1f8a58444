"""The command-line entry point, ``python -m paiworld.demo [flags]`` and ``torchrun
--nproc-per-node N -m paiworld.demo [flags]``: every process runs ``main`` with its
command-line flags (see ``paiworld.demo``).
"""
from __future__ import annotations

from paiworld.demo.run import main

__all__ = ["main"]

if __name__ == "__main__":
    main()
