"""Evaluation on the held-out clips: Euler samples with the context frames fixed to the ground
truth (all ranks together, frame-parallel), decoded to pixels and scored on the generated
frames by cross-view consistency (samples and ground truth) and by their mean abs error to
the ground truth.
"""
from __future__ import annotations

import torch

from paiworld import distributed as pdist
from paiworld.data import cross_view_consistency
from paiworld.nn import euler_sample

from .clips import _model_inputs
from .training import _context_mask

__all__ = ["_evaluate", "_sample", "_sample_held_out"]


@torch.no_grad()
def _sample(model, batch: dict, image_hw, token_grid, context_frames: int, steps: int,
            generator: torch.Generator) -> torch.Tensor:
    """Euler samples of ``batch``'s latents, context frames fixed to the ground truth.

    Every rank draws the whole clip's noise and integrates its own frames (the ranks run the
    frame-parallel model in lockstep); returns the whole clip on every rank.
    """
    z0 = batch["latent"]
    T = z0.shape[3]
    mask = _context_mask(T, context_frames, z0.device)
    noise = torch.randn(z0.shape, generator=generator, device=generator.device,
                        dtype=z0.dtype).to(z0.device)
    start, mask = pdist.shard_frames(torch.where(mask, z0, noise), 3), pdist.shard_frames(mask, 3)

    def velocity(z, s, **kwargs):
        return model(z, s, **kwargs).masked_fill(mask, 0.0)

    local = euler_sample(velocity, start, steps, **_model_inputs(batch, image_hw, token_grid))
    return pdist.gather_frames(local, 3)


def _sample_held_out(args, model, data, device) -> torch.Tensor:
    """Latent samples ``(B, V, C, T, h, w)`` of the held-out clips (all ranks together)."""
    model.eval()
    return _sample(model, data["held_out"], data["image_hw"], data["token_grid"],
                   args.context_frames, args.sample_steps,
                   torch.Generator(device=device).manual_seed(args.seed + 3))


def _evaluate(args, latents, data):
    """Decode and score the samples; ``(samples (B, V, 3, T, H, W), score, score_gt, l1)``."""
    held_out = data["held_out"]
    samples = data["codec"].decode(latents).clamp(0, 1)
    generated = list(range(args.context_frames, args.frames))
    cams = (held_out["K"], held_out["R"], held_out["t"])
    score = cross_view_consistency(samples, held_out["depth"], *cams, frames=generated)
    score_gt = cross_view_consistency(held_out["rgb"], held_out["depth"], *cams,
                                      frames=generated)
    l1 = float((samples - held_out["rgb"])[:, :, :, args.context_frames:].abs().mean())
    return samples, score, score_gt, l1
