"""Test set-up: per-test seeds, the Triton interpreter on machines without CUDA, GPU markers.

``TRITON_INTERPRET=1`` must be set before triton is imported, so it is set here, at
collection, whenever no CUDA device is present: the triton-backend tests then run their
kernels through the interpreter on CPU tensors. On a CUDA machine they run on the GPU.
"""
import os
import zlib

import pytest
import torch

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA device")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True)
def _seed(request):
    """A fixed seed per test (from its id): reproducible, yet each test draws its own inputs."""
    seed = zlib.crc32(request.node.nodeid.encode())
    torch.manual_seed(seed)
    yield
