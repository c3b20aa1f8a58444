"""Packaging: ``paiworld`` from ``paiworld/``, its Triton kernels from ``kernels/`` as
``paiworld.kernels``, and the C++ sources of ``csrc/`` as ``paiworld.csrc`` package data
(compiled on first use by ``paiworld._cpp``, so installing needs no compiler)."""
from setuptools import find_packages, setup

# kernels/ has no __init__.py, so neither a clone's root nor an installed paiworld puts a
# regular package named `kernels` (a name another package owns) on the path;
# paiworld/kernels.py is the package paiworld.kernels (its __path__ names the kernel
# directory: kernels/ of a source tree, paiworld/kernels/ of a wheel), so a clone runs from
# its root or PYTHONPATH without install and an install carries the same layout.
setup(
    packages=[*find_packages(include=["paiworld", "paiworld.*"]), "paiworld.kernels",
              *(f"paiworld.kernels.{p}" for p in find_packages("kernels")), "paiworld.csrc"],
    package_dir={"paiworld.kernels": "kernels", "paiworld.csrc": "csrc"},
    package_data={"paiworld": ["py.typed"], "paiworld.csrc": ["*.cpp", "*.h"]},
)
