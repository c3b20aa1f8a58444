"""Packaging: ``paiworld`` from ``paiworld/``, its Triton kernels from ``kernels/`` as
``paiworld.kernels``, and the C++ sources of ``csrc/`` as ``paiworld.csrc`` package data
(compiled on first use by ``paiworld._cpp``, so installing needs no compiler)."""
from setuptools import find_packages, setup

setup(
    packages=["paiworld", *(f"paiworld.{p}" for p in find_packages("paiworld")),
              "paiworld.kernels", "paiworld.csrc"],
    package_dir={"paiworld": "paiworld", "paiworld.kernels": "kernels", "paiworld.csrc": "csrc"},
    package_data={"paiworld.csrc": ["*.cpp", "*.h"]},
)
