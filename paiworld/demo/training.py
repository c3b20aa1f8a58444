"""Training: the learning-rate schedule (``lr_factor``: linear warm-up, cosine decay), the
rectified-flow loss with clean context frames (``context_flow_loss``, frame-parallel under
``torchrun``), the Latent 3D-REPA term, the AdamW training loop (``_train``) and the
unsharded checkpoint state gathered on rank 0 (``_checkpoint_state``).
"""
from __future__ import annotations

import math
import time

import torch
from torch import nn

from paiworld import distributed as pdist
from paiworld.data import VIEW_NAMES

from .checkpoint import _restore_training
from .clips import _model_inputs, _select
from .console import ProgressBar, _bars_enabled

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


def _context_mask(num_views: int, num_frames: int, context_frames: int,
                  context_view: int | None, device) -> torch.Tensor:
    """``(1, V, 1, T, 1, 1)`` bool, True on the clean context: the first ``context_frames``
    frames of every view and, unless None, every frame of view ``context_view``."""
    mask = (torch.arange(num_frames, device=device) < context_frames).expand(num_views, -1)
    if context_view is not None:
        mask = mask.clone()
        mask[context_view] = True
    return mask.view(1, num_views, 1, num_frames, 1, 1)


def context_flow_loss(model, z0: torch.Tensor, *, context_frames: int,
                      context_view: int | None = None, generator: torch.Generator | None = None,
                      return_features: bool = False, **model_kwargs):
    """Rectified-flow loss with a clean context (``paiworld.nn.flow_matching_loss`` when
    there is none), frame-parallel under ``torchrun``.

    ``s ~ U[0, 1)``, ``eps ~ N(0, 1)`` drawn from ``generator`` (``s`` first) for the whole
    clip; ``z_s = (1 - s) z0 + s eps`` except on the context (the first ``context_frames``
    frames of every view and, with ``context_view``, that view's whole clip), which stays
    ``z0``; loss ``mean((model(z_s, s) - (eps - z0))^2)`` over the rest.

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
        context_view: None, or a view index ``< V`` whose every frame is kept clean (the
            other views' frames past ``context_frames`` are generated; ``V >= 2``).
        generator: source of ``s`` and ``eps``.
        return_features: also return the model's REPA features (this rank's frames).
        model_kwargs: the model's other inputs for this rank's frames (see ``_model_inputs``).

    Returns:
        ``loss`` (0-d float32) or ``(loss, features)``.
    """
    B, V, T = z0.shape[0], z0.shape[1], z0.shape[3]
    gen_device = generator.device if generator is not None else z0.device
    s = torch.rand(B, generator=generator, device=gen_device, dtype=z0.dtype).to(z0.device)
    noise = torch.randn(z0.shape, generator=generator, device=gen_device,
                        dtype=z0.dtype).to(z0.device)
    s_b = s.view(B, 1, 1, 1, 1, 1)
    z_s = (1 - s_b) * z0 + s_b * noise
    context = _context_mask(V, T, context_frames, context_view, z0.device)
    z_s = torch.where(context, z0, z_s)
    z_s, target = pdist.shard_frames(z_s, 3), pdist.shard_frames(noise - z0, 3)
    out = model(z_s, s, return_features=return_features, **model_kwargs)
    velocity, features = out if return_features else (out, None)
    # This rank's squared errors off the context, over the whole clip's count of generated
    # elements (ranks hold unequal shares of the context).
    generated = ~pdist.shard_frames(context, 3)
    sq_err = (velocity.float() - target.float()).square().mul(generated).sum()
    count = (~context).sum() * z0[:, :1, :, :1].numel()  # a tensor: no device sync
    loss = pdist.all_reduce_sum(sq_err / count)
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


def _train(args, model, repa, data, device, resume: dict | None = None):
    """The training loop over steps ``1..args.steps``, or, given ``resume`` (a checkpoint
    dict whose weights the modules already hold), over the steps after its ``step``, with its
    optimizer state, generator states and history restored and the schedule of
    ``args.steps``; returns ``(history, optimizer, scheduler, seconds, rng)``, ``rng`` the
    ``step`` and ``index`` generators' states after the last step."""
    train, image_hw, token_grid = data["train"], data["image_hw"], data["token_grid"]
    params = list(model.parameters()) + (list(repa.parameters()) if repa is not None else [])
    optimizer = torch.optim.AdamW(params, lr=args.lr, betas=(0.9, 0.99), weight_decay=0.01)
    step_gen = torch.Generator(device=device).manual_seed(args.seed + 1)
    index_gen = torch.Generator().manual_seed(args.seed + 2)
    history = {"step": [], "lr": [], "loss": [], "flow": []}
    if repa is not None:
        history.update(repa_spatial=[], repa_temporal=[])
    start = 0 if resume is None else _restore_training(
        resume, model, repa, optimizer, {"step": step_gen, "index": index_gen}, history)
    for group in optimizer.param_groups:
        group["initial_lr"] = args.lr   # the schedule's base: this run's --lr
    # last_epoch = start - 1: the first step runs at lr_factor(start) of this run's schedule.
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: lr_factor(step, args.warmup, args.steps), last_epoch=start - 1)
    tokens_per_step = (args.batch_size * args.frames * len(VIEW_NAMES)
                       * token_grid[0] * token_grid[1])
    bar = ProgressBar(args.steps, enabled=_bars_enabled(args), initial=start)
    recent = []
    model.train()
    t_train = time.perf_counter()
    for step in range(start + 1, args.steps + 1):
        t_step = time.perf_counter()
        idx = torch.randint(args.train_clips, (args.batch_size,), generator=index_gen)
        batch = _select(train, idx.to(device))
        inputs = _model_inputs(batch, image_hw, token_grid)
        values = {}
        if repa is not None:
            flow, features = context_flow_loss(model, batch["latent"],
                                               context_frames=args.context_frames,
                                               context_view=args.context_view,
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
                                     context_view=args.context_view, generator=step_gen,
                                     **inputs)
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
    rng = {"step": step_gen.get_state(), "index": index_gen.get_state()}
    return history, optimizer, scheduler, time.perf_counter() - t_train, rng
