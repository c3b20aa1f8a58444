"""Training: the learning-rate schedule (``lr_factor``: linear warm-up, cosine decay), the
rectified-flow loss with clean context frames (``context_flow_loss``, frame-parallel under
``torchrun``), the Latent 3D-REPA term, the AdamW training loop (``_train``) and the
unsharded checkpoint state gathered on rank 0 (``_checkpoint_state``).
"""
from __future__ import annotations

import math
import time

import torch
import torch.nn.functional as F
from torch import nn

from paiworld import distributed as pdist
from paiworld.data import VIEW_NAMES

from .clips import _model_inputs, _select
from .console import ProgressBar

__all__ = ["context_flow_loss", "lr_factor", "_checkpoint_state", "_context_mask",
           "_repa_loss", "_train"]


def lr_factor(step: int, warmup: int, total: int, final: float = 0.1) -> float:
    """Learning-rate multiplier at optimiser step ``step`` (0-based): linear warm-up from
    ``1/warmup`` to 1 over ``warmup`` steps, then cosine decay from 1 to ``final``."""
    if step < warmup:
        return (step + 1) / warmup
    span = max(total - warmup, 1)
    progress = min((step - warmup) / span, 1.0)
    return final + (1 - final) * 0.5 * (1 + math.cos(math.pi * progress))


def _context_mask(num_frames: int, context_frames: int, device) -> torch.Tensor:
    """``(1, 1, 1, T, 1, 1)`` bool, True on the clean context frames."""
    mask = torch.arange(num_frames, device=device) < context_frames
    return mask.view(1, 1, 1, num_frames, 1, 1)


def context_flow_loss(model, z0: torch.Tensor, *, context_frames: int,
                      generator: torch.Generator | None = None, return_features: bool = False,
                      **model_kwargs):
    """Rectified-flow loss with clean context frames (``paiworld.nn.flow_matching_loss`` when
    ``context_frames == 0``), frame-parallel under ``torchrun``.

    ``s ~ U[0, 1)``, ``eps ~ N(0, 1)`` drawn from ``generator`` (``s`` first) for the whole
    clip; ``z_s = (1 - s) z0 + s eps`` except on the first ``context_frames`` frames, which
    stay ``z0``; loss ``mean((model(z_s, s) - (eps - z0))^2)`` over the other frames.

    With several ranks (``paiworld.distributed``'s default group) the model is frame-parallel
    (``paiworld.distributed.make_frame_parallel``): every rank passes the whole clip ``z0``
    and the same ``generator`` state, the model sees this rank's frames of ``z_s``, and each
    rank adds its frames' squared errors divided by the clip's count (ranks hold unequal
    shares of the context frames), summed over the ranks: the clip's loss, on every rank.
    One process: the same with the whole clip.

    Args:
        model: ``MultiViewDiT`` (or any ``model(z, s, **kw)``).
        z0: ``(B, V, C, T, h, w)`` clean latents of the whole clip.
        context_frames: leading frames kept clean, ``0 <= context_frames < T``.
        generator: source of ``s`` and ``eps``.
        return_features: also return the model's REPA features (this rank's frames).
        model_kwargs: the model's other inputs for this rank's frames (see ``_model_inputs``).

    Returns:
        ``loss`` (0-d float32) or ``(loss, features)``.
    """
    B, T = z0.shape[0], z0.shape[3]
    gen_device = generator.device if generator is not None else z0.device
    s = torch.rand(B, generator=generator, device=gen_device, dtype=z0.dtype).to(z0.device)
    noise = torch.randn(z0.shape, generator=generator, device=gen_device,
                        dtype=z0.dtype).to(z0.device)
    s_b = s.view(B, 1, 1, 1, 1, 1)
    z_s = (1 - s_b) * z0 + s_b * noise
    if context_frames:
        z_s = torch.where(_context_mask(T, context_frames, z0.device), z0, z_s)
    z_s, target = pdist.shard_frames(z_s, 3), pdist.shard_frames(noise - z0, 3)
    out = model(z_s, s, return_features=return_features, **model_kwargs)
    velocity, features = out if return_features else (out, None)
    # This rank's first frame in the loss (past its block when all its frames are context).
    first = max(context_frames - pdist.frame_range(T)[0], 0)
    sq_err = F.mse_loss(velocity[:, :, :, first:].float(), target[:, :, :, first:].float(),
                        reduction="sum")
    loss = pdist.all_reduce_sum(sq_err / z0[:, :, :, context_frames:].numel())
    return (loss, features) if return_features else loss


def _repa_loss(repa, features, teacher, *, num_frames: int, grid_hw, generator):
    """Latent 3D-REPA of this rank's frames: the module itself in one process, its
    frame-parallel form (the same loss and gradients, replicated) under torchrun."""
    if pdist.group_size() == 1:
        return repa(features, teacher, num_frames=num_frames, grid_hw=grid_hw,
                    generator=generator)
    return pdist.frame_parallel_repa(repa, features, teacher, num_frames=num_frames,
                                     grid_hw=grid_hw, generator=generator)


def _checkpoint_state(model, repa, optimizer) -> dict:
    """Unsharded model, REPA and optimizer state (the optimizer's keyed by parameter name,
    ``dit.*`` / ``repa.*``: ``torch.distributed.checkpoint.state_dict``'s layout, loadable
    with its ``set_optimizer_state_dict``) on rank 0's CPU, ``{}`` on the other ranks.
    A collective: call it on every rank."""
    modules = nn.ModuleDict({"dit": model} if repa is None else {"dit": model, "repa": repa})
    return {"model": pdist.full_model_state_dict(model),
            "repa": pdist.full_model_state_dict(repa) if repa is not None else None,
            "optimizer": pdist.full_optimizer_state_dict(modules, optimizer)}


def _train(args, model, repa, data, device):
    """The training loop; returns ``(history, optimizer, scheduler, seconds)``."""
    train, image_hw, token_grid = data["train"], data["image_hw"], data["token_grid"]
    params = list(model.parameters()) + (list(repa.parameters()) if repa is not None else [])
    optimizer = torch.optim.AdamW(params, lr=args.lr, betas=(0.9, 0.99), weight_decay=0.01)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: lr_factor(step, args.warmup, args.steps))
    step_gen = torch.Generator(device=device).manual_seed(args.seed + 1)
    index_gen = torch.Generator().manual_seed(args.seed + 2)
    history = {"step": [], "lr": [], "loss": [], "flow": []}
    if repa is not None:
        history.update(repa_spatial=[], repa_temporal=[])
    tokens_per_step = (args.batch_size * args.frames * len(VIEW_NAMES)
                       * token_grid[0] * token_grid[1])
    bar = ProgressBar(args.steps, enabled=not args.quiet and pdist.is_main_process())
    recent = []
    model.train()
    t_train = time.perf_counter()
    for step in range(1, args.steps + 1):
        t_step = time.perf_counter()
        idx = torch.randint(args.train_clips, (args.batch_size,), generator=index_gen)
        batch = _select(train, idx.to(device))
        inputs = _model_inputs(batch, image_hw, token_grid)
        values = {}
        if repa is not None:
            flow, features = context_flow_loss(model, batch["latent"],
                                               context_frames=args.context_frames,
                                               generator=step_gen, return_features=True,
                                               **inputs)
            repa_loss, parts = _repa_loss(repa, features, batch["teacher"],
                                          num_frames=args.frames, grid_hw=token_grid,
                                          generator=step_gen)
            loss = flow + repa_loss
            values.update(repa_spatial=parts["spatial"].item(),
                          repa_temporal=parts["temporal"].item())
        else:
            flow = context_flow_loss(model, batch["latent"], context_frames=args.context_frames,
                                     generator=step_gen, **inputs)
            loss = flow
        values = {"loss": loss.item(), "flow": flow.item(), **values}
        if not math.isfinite(values["loss"]):
            raise FloatingPointError(f"loss became {values['loss']} at step {step}; try a lower "
                                     "--lr")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        optimizer.step()
        lr = optimizer.param_groups[0]["lr"]
        scheduler.step()
        history["step"].append(step)
        history["lr"].append(lr)
        for k, v in values.items():
            history[k].append(v)
        recent = (recent + [time.perf_counter() - t_step])[-20:]
        bar.update(step, values, tokens_per_step * len(recent) / sum(recent), lr)
    return history, optimizer, scheduler, time.perf_counter() - t_train
