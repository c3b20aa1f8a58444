"""FSDP2 parameter sharding of the PAIWorld models (``torch.distributed.fsdp.fully_shard``)."""
from __future__ import annotations

import torch
import torch.distributed as dist
from torch import nn
from torch.distributed.checkpoint.state_dict import (StateDictOptions, get_model_state_dict,
                                                     get_optimizer_state_dict)
from torch.distributed.device_mesh import DeviceMesh
from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

from paiworld.nn import MultiViewDiT, MultiViewDiTBlock, REPAProjector

__all__ = ["shard_model", "full_model_state_dict", "full_optimizer_state_dict"]

# The FSDP units below the root: one all-gather / reduce-scatter per transformer block; the
# REPA projector is its own unit because frame-parallel REPA calls it directly.
_UNIT_TYPES = (MultiViewDiTBlock, REPAProjector)


def _units(model: nn.Module) -> list[nn.Module]:
    """The submodules to shard as their own units. A ``MultiViewDiT``'s time-embedding MLP is
    one too: its input (the sinusoidal embedding) is made in float32 inside the forward, and
    an FSDP unit casts its inputs to the compute dtype."""
    units = [m for m in model.modules() if isinstance(m, _UNIT_TYPES) and m is not model]
    units += [m.time_embed for m in model.modules() if isinstance(m, MultiViewDiT)]
    return units


def _policy(module: nn.Module, mixed_precision: bool) -> MixedPrecisionPolicy:
    """bf16 compute, fp32 gradient reduction; a ``MultiViewDiT`` keeps its inputs' dtypes (it
    casts them to its parameters' dtype itself, after embedding the flow time in float32: a
    bf16 ``s`` would shift the phases ``1000 s w_i`` of the time embedding by up to ~2 rad)."""
    if not mixed_precision:
        return MixedPrecisionPolicy()
    return MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32,
                                cast_forward_inputs=not isinstance(module, MultiViewDiT))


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

    Every ``MultiViewDiTBlock`` and ``REPAProjector`` inside ``model``, and a DiT's
    ``time_embed``, becomes an FSDP unit (parameters all-gathered just before its forward and
    backward, resharded after), then ``model`` itself (the remaining parameters: embeddings,
    final layer, ...). Parameters stay sharded float32 ``DTensor``s, which the optimizer
    updates; build the optimizer after this call.

    Args:
        model: on the mesh's device (e.g. ``cuda:LOCAL_RANK``), identically initialised on
            every rank (same seed).
        mesh_or_group: a 1-D ``DeviceMesh`` (shard over it) or 2-D (replicate over dim 0,
            shard over dim 1: HSDP), or a ``ProcessGroup`` (a 1-D mesh on the parameters'
            device type).
        mixed_precision: compute in bfloat16 (``MixedPrecisionPolicy(param_dtype=bfloat16,
            reduce_dtype=float32)``: bf16 all-gathered parameters and activations, fp32
            gradient reduction; a ``MultiViewDiT``'s own inputs keep their dtype, so its flow
            time is embedded in float32); ``False`` keeps everything in the parameters' dtype.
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
    modules = _units(model) + [model]  # the root last: it owns what the units leave
    for module in modules:
        fully_shard(module, mesh=mesh, mp_policy=_policy(module, mixed_precision))
    if gradient_divide_factor is not None:
        for module in modules:
            module.set_gradient_divide_factor(float(gradient_divide_factor))
            # SUM plus a separate scaling: gloo has no PREMUL_SUM, NCCL is as fast.
            module.set_force_sum_reduction_for_comms(True)
    return model


# Whole tensors, gathered to rank 0's CPU memory only (the other ranks get an empty dict).
_FULL_ON_RANK0 = StateDictOptions(full_state_dict=True, cpu_offload=True)


def full_model_state_dict(model: nn.Module) -> dict:
    """The unsharded state dict of a (possibly FSDP-sharded) model, for a checkpoint.

    A collective: call it on every rank. Rank 0 gets every tensor whole, on the CPU, under
    the unwrapped module's names (loadable into an unsharded model with
    ``load_state_dict``); the other ranks get ``{}``. A plain module gives its state dict on
    CPU.
    """
    return get_model_state_dict(model, options=_FULL_ON_RANK0)


def full_optimizer_state_dict(model: nn.Module, optimizer: torch.optim.Optimizer) -> dict:
    """The unsharded state of an optimizer of ``model``'s parameters, rank 0 only, like
    ``full_model_state_dict`` (``torch.distributed.checkpoint`` layout: state keyed by
    parameter name). Every parameter of ``optimizer`` must belong to ``model``: for several
    modules (DiT and REPA) pass an ``nn.ModuleDict`` of them."""
    return get_optimizer_state_dict(model, optimizer, options=_FULL_ON_RANK0)
