"""FSDP2 parameter sharding of the PAIWorld models (``torch.distributed.fsdp.fully_shard``)."""
from __future__ import annotations

import torch
import torch.distributed as dist
from torch import nn
from torch.distributed.device_mesh import DeviceMesh
from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

from paiworld.nn import MultiViewDiTBlock, REPAProjector

__all__ = ["shard_model"]

# The FSDP units below the root: one all-gather / reduce-scatter per transformer block; the
# REPA projector is its own unit because frame-parallel REPA calls it directly.
_UNIT_TYPES = (MultiViewDiTBlock, REPAProjector)


def _mesh(mesh_or_group, model: nn.Module) -> DeviceMesh:
    if isinstance(mesh_or_group, DeviceMesh):
        return mesh_or_group
    if isinstance(mesh_or_group, dist.ProcessGroup):
        param = next(model.parameters(), None)
        if param is None:
            raise ValueError("model has no parameters to shard")
        return DeviceMesh.from_group(mesh_or_group, param.device.type)
    raise TypeError(f"mesh_or_group must be a DeviceMesh or a ProcessGroup, got "
                    f"{type(mesh_or_group).__name__}")


def shard_model(model: nn.Module, mesh_or_group: DeviceMesh | dist.ProcessGroup, *,
                mixed_precision: bool = True,
                gradient_divide_factor: float | None = None) -> nn.Module:
    """Shard ``model``'s parameters with FSDP2, one unit per DiT block, in place.

    Every ``MultiViewDiTBlock`` and ``REPAProjector`` inside ``model`` becomes an FSDP unit
    (parameters all-gathered just before its forward and backward, resharded after), then
    ``model`` itself (the remaining parameters: embeddings, final layer, ...). Parameters stay
    sharded float32 ``DTensor``s, which the optimizer updates; build it after this call.

    Args:
        model: on the mesh's device (e.g. ``cuda:LOCAL_RANK``), identically initialised on
            every rank (same seed), or on the ``meta`` device with ``to_empty`` +
            initialisation after sharding.
        mesh_or_group: a 1-D ``DeviceMesh`` (shard over it) or 2-D (replicate over dim 0,
            shard over dim 1: HSDP), or a ``ProcessGroup`` (a 1-D mesh on the parameters'
            device type).
        mixed_precision: compute in bfloat16 (``MixedPrecisionPolicy(param_dtype=bfloat16,
            reduce_dtype=float32)``: bf16 all-gathered parameters and activations, fp32
            gradient reduction); ``False`` keeps everything in the parameters' dtype.
        gradient_divide_factor: FSDP averages gradients over all its ranks (data parallel).
            When its ranks also shard the frames of a clip (``make_frame_parallel``), the
            frame-parallel ranks' gradients must be summed instead: pass the number of
            data-parallel replicas, ``mesh size / frame group size`` (``1.0`` when all ranks
            share one clip). Default: FSDP's average.

    Returns:
        ``model`` (now also an ``FSDPModule``).
    """
    if not isinstance(model, nn.Module):
        raise TypeError(f"model must be a torch.nn.Module, got {type(model).__name__}")
    if gradient_divide_factor is not None and not (
            isinstance(gradient_divide_factor, (int, float))
            and not isinstance(gradient_divide_factor, bool) and gradient_divide_factor > 0):
        raise ValueError(f"gradient_divide_factor must be a positive number, got "
                         f"{gradient_divide_factor!r}")
    mesh = _mesh(mesh_or_group, model)
    policy = (MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32)
              if mixed_precision else MixedPrecisionPolicy())
    units = [m for m in model.modules() if isinstance(m, _UNIT_TYPES) and m is not model]
    for unit in units:
        fully_shard(unit, mesh=mesh, mp_policy=policy)
    fully_shard(model, mesh=mesh, mp_policy=policy)
    if gradient_divide_factor is not None:
        for module in units + [model]:
            module.set_gradient_divide_factor(float(gradient_divide_factor))
            # SUM plus a separate scaling: gloo has no PREMUL_SUM, NCCL is as fast.
            module.set_force_sum_reduction_for_comms(True)
    return model
