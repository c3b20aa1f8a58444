"""``paiworld.distributed``: multi-GPU training of the PAIWorld models on ``torch.distributed``.

NCCL on GPUs, gloo on CPU; every collective uses the tensors' device and is autograd-correct.

Frame (context) parallelism: a clip's ``T`` frames are sharded over the ranks of a *frame
group* in contiguous blocks (``frame_range``, ``shard_frames``; ``T`` a multiple of the group
size). Cross-view and spatial-concat attention are per frame and need no communication;
per-view temporal attention runs Ulysses-style (``ulysses_attention``: all-to-all from (local
frames, all heads) to (all frames, ``H/W`` heads), attention, all-to-all back;
``num_heads % W == 0``). ``make_frame_parallel(model, group)`` installs it in a
``MultiViewDiT`` and feeds the 3D RoPE the global frame index (``frame_offset``).

Latent 3D-REPA on sharded frames: ``frame_parallel_repa_loss`` (the op
``ops.latent_3d_repa_loss``) and ``frame_parallel_repa`` (the module ``nn.Latent3DREPA``,
with a halo exchange for the projector's temporal conv) give the single-process loss and
gradients: anchors drawn globally from a generator seeded alike on every rank, only the
anchors' features gathered.

Parameters: ``shard_model`` (FSDP2 ``fully_shard`` per DiT block, bf16 compute, fp32 gradient
reduction); ``full_model_state_dict`` / ``full_optimizer_state_dict`` for checkpoints.
Launch: ``init_distributed`` (torchrun environment), ``is_main_process``, ``all_reduce_mean``
/ ``all_reduce_sum``, ``gather_frames``, ``shutdown_distributed``.

Gradient convention: frame-parallel losses (``frame_parallel_repa*``; a per-rank mean passed
through ``all_reduce_mean``; a per-rank share of a sum through ``all_reduce_sum``) are the
whole clip's value on every rank; ``backward()`` on every rank gives each rank's activations
their exact gradient, and parameter gradients are per-rank parts to be summed over the frame
group (``sum_gradients``, or ``shard_model(..., gradient_divide_factor=<data-parallel
replicas>)``).
"""
from .collectives import (all_gather, all_reduce_mean, all_reduce_sum, all_to_all, group_rank,
                          group_size, halo_exchange)
from .frame_parallel import (UlyssesAttend, frame_range, gather_frames, make_frame_parallel,
                             shard_frames, sum_gradients, ulysses_attention)
from .fsdp import full_model_state_dict, full_optimizer_state_dict, shard_model
from .launch import DistributedEnv, init_distributed, is_main_process, shutdown_distributed
from .repa import anchor_relation_loss, frame_parallel_repa, frame_parallel_repa_loss

__all__ = [
    "DistributedEnv",
    "init_distributed",
    "shutdown_distributed",
    "is_main_process",
    "group_size",
    "group_rank",
    "all_reduce_sum",
    "all_reduce_mean",
    "all_to_all",
    "all_gather",
    "halo_exchange",
    "frame_range",
    "shard_frames",
    "gather_frames",
    "ulysses_attention",
    "UlyssesAttend",
    "make_frame_parallel",
    "sum_gradients",
    "anchor_relation_loss",
    "frame_parallel_repa_loss",
    "frame_parallel_repa",
    "shard_model",
    "full_model_state_dict",
    "full_optimizer_state_dict",
]
