"""Process-group set-up for ``torchrun --nproc-per-node N`` (and plain single-process runs)."""
from __future__ import annotations

import gc
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from .collectives import group_rank

__all__ = ["DistributedEnv", "init_distributed", "shutdown_distributed", "is_main_process"]


@dataclass(frozen=True)
class DistributedEnv:
    """Where this process runs.

    Attributes:
        rank: global rank (0 in a single-process run).
        world_size: number of processes (1 in a single-process run).
        local_rank: rank on this host (``LOCAL_RANK``).
        device: ``cuda:LOCAL_RANK`` when CUDA is available, else ``cpu``.
        backend: ``"nccl"``, ``"gloo"``, or ``None`` when no process group was created.
    """

    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    backend: str | None

    @property
    def distributed(self) -> bool:
        """Whether a process group of several ranks runs."""
        return self.world_size > 1


def _env_int(name: str) -> int:
    value = os.environ[name]
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"environment variable {name}={value!r} is not an int") from None


def init_distributed(device_type: str | None = None) -> DistributedEnv:
    """Initialise the default process group from torchrun's environment.

    Under ``torchrun`` (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``,
    ``MASTER_PORT`` set): NCCL with device ``cuda:LOCAL_RANK`` (made the current device) on
    CUDA, gloo on CPU. Without ``RANK``/``WORLD_SIZE``: a single-process run, no process group
    (``paiworld.distributed``'s helpers then act as for one rank). Calling it again after the
    group exists just describes it. NCCL settings (``NCCL_*`` variables) are left to the
    environment.

    Args:
        device_type: ``"cuda"``, ``"cpu"``, or ``None`` (CUDA when available).

    Returns:
        a ``DistributedEnv``.
    """
    if device_type is None:
        device_type = "cuda" if torch.cuda.is_available() else "cpu"
    if device_type not in ("cuda", "cpu"):
        raise ValueError(f"device_type must be 'cuda', 'cpu' or None, got {device_type!r}")
    if device_type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("device_type='cuda' but CUDA is not available")
    local_rank = _env_int("LOCAL_RANK") if "LOCAL_RANK" in os.environ else 0
    if device_type == "cuda":
        if local_rank >= torch.cuda.device_count():
            raise RuntimeError(f"LOCAL_RANK={local_rank} but only {torch.cuda.device_count()} "
                               "CUDA devices are visible")
        device = torch.device("cuda", local_rank)
    else:
        device = torch.device("cpu")
    if dist.is_available() and dist.is_initialized():
        return DistributedEnv(dist.get_rank(), dist.get_world_size(), local_rank, device,
                              dist.get_backend())
    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
        return DistributedEnv(0, 1, local_rank, device, None)
    rank, world_size = _env_int("RANK"), _env_int("WORLD_SIZE")
    if device.type == "cuda":
        torch.cuda.set_device(device)
        dist.init_process_group("nccl", rank=rank, world_size=world_size, device_id=device)
    else:
        dist.init_process_group("gloo", rank=rank, world_size=world_size)
    return DistributedEnv(rank, world_size, local_rank, device, dist.get_backend())


def shutdown_distributed(*, wait: bool = True) -> None:
    """Destroy the default process group if one exists (end of a torchrun script).

    Args:
        wait: first meet every rank at a barrier, so that all ranks tear down together and
            none closes its connections while a peer still works (a gloo rank that left
            early, while rank 0 still wrote its outputs, once aborted at exit). Pass False on
            an error path, where a peer may be gone and the barrier would hang.

    Before destroying the group it runs the garbage collector, so that objects caught in
    reference cycles (modules and their hooks, and whatever tensors those hold) are freed
    while the group and the interpreter are still whole, not at interpreter exit.
    """
    if not (dist.is_available() and dist.is_initialized()):
        return
    if wait:
        dist.barrier()
    gc.collect()
    dist.destroy_process_group()


def is_main_process(group: dist.ProcessGroup | None = None) -> bool:
    """Whether this is rank 0 of ``group`` (True in a single-process run): the process that
    logs, plots and writes checkpoints."""
    return group_rank(group) == 0
