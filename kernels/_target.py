"""What a launch compiles for, as the tile policies see it: a GPU's features, or the interpreter."""
from __future__ import annotations

import dataclasses
import functools

import torch

from ._interpreter import interpreting

__all__ = ["Target", "target_of"]


@dataclasses.dataclass(frozen=True)
class Target:
    """The features of a device that the tile policies (``*/tiles.py``) decide on.

    Built by ``target_of`` from a tensor's device; report tools build one by hand to compile
    the GPU tiles on a machine without a GPU.
    """

    gpu: bool              # compiled for a GPU; False: the Triton interpreter (CPU tensors)
    tma: bool              # tensor-descriptor (TMA) copies: NVIDIA compute capability 9+, or
                           # the interpreter, which emulates them (zero fill included)
    multiprocessors: int   # streaming multiprocessors a grid spreads over (1 interpreting)


@functools.cache
def target_of(device: torch.device) -> Target:
    """The ``Target`` of launches on ``device``: CUDA, or CPU tensors under the interpreter."""
    if device.type != "cuda":
        assert interpreting(), f"Triton kernels run on CUDA tensors or interpreted, not {device}"
        return Target(gpu=False, tma=True, multiprocessors=1)
    props = torch.cuda.get_device_properties(device)
    tma = torch.version.hip is None and props.major >= 9
    return Target(gpu=True, tma=tma, multiprocessors=props.multi_processor_count)
