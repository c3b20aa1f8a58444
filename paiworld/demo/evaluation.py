"""Evaluation on the held-out clips: Euler samples with the context (frames, and with
``--task view`` a whole view) fixed to the ground truth (all ranks together,
frame-parallel), decoded to pixels and scored on the generated frames by cross-view
consistency (samples and ground truth), by their mean abs error to the ground truth and per
view (consistency with the other views and the context view, PSNR, SSIM).
"""
from __future__ import annotations

import torch

from paiworld import distributed as pdist
from paiworld.data import ConsistencyScore, pairwise_consistency
from paiworld.nn import euler_sample

from .clips import _model_inputs
from .console import CountingCalls, _bars_enabled, progress
from .scores import view_scores_of_pairs
from .training import _context_mask

__all__ = ["_evaluate", "_sample", "_sample_held_out"]


@torch.no_grad()
def _sample(model, batch: dict, image_hw, token_grid, context_frames: int, steps: int,
            generator: torch.Generator, context_view: int | None = None) -> torch.Tensor:
    """Euler samples of ``batch``'s latents, the context (the first ``context_frames``
    frames, and view ``context_view``'s whole clip unless None) fixed to the ground truth.

    Every rank draws the whole clip's noise and integrates its own frames (the ranks run the
    frame-parallel model in lockstep); returns the whole clip on every rank.
    """
    z0 = batch["latent"]
    mask = _context_mask(z0.shape[1], z0.shape[3], context_frames, context_view, z0.device)
    noise = torch.randn(z0.shape, generator=generator, device=generator.device,
                        dtype=z0.dtype).to(z0.device)
    start, mask = pdist.shard_frames(torch.where(mask, z0, noise), 3), pdist.shard_frames(mask, 3)

    def velocity(z, s, **kwargs):
        return model(z, s, **kwargs).masked_fill(mask, 0.0)

    local = euler_sample(velocity, start, steps, **_model_inputs(batch, image_hw, token_grid))
    return pdist.gather_frames(local, 3)


def _sample_held_out(args, model, data, device) -> torch.Tensor:
    """Latent samples ``(B, V, C, T, h, w)`` of the held-out clips (all ranks together), with
    a progress bar of the Euler steps (one model call each) on rank 0."""
    model.eval()
    with progress(args.sample_steps, _bars_enabled(args), "sample", "step") as bar:
        return _sample(CountingCalls(model, bar), data["held_out"], data["image_hw"],
                       data["token_grid"], args.context_frames, args.sample_steps,
                       torch.Generator(device=device).manual_seed(args.seed + 3),
                       context_view=args.context_view)


def _evaluate(args, latents, data):
    """Decode and score the samples on the generated frames.

    Returns ``(samples (B, V, 3, T, H, W), scores)``, ``scores`` the summary's entries:
    ``consistency_samples`` and ``consistency_ground_truth`` (the cross-view consistency
    error of the samples and of the ground truth), ``consistency_coverage`` (the samples'
    fraction of pixel pairs counted), ``sample_l1`` (the samples' mean abs error to the ground
    truth) and ``view_scores`` (``paiworld.demo.scores.view_scores`` of ``{"samples",
    "ground_truth"}``); each image set is warped once for both consistency scores.
    """
    held_out = data["held_out"]
    truth = held_out["rgb"]
    samples = data["codec"].decode(latents).clamp(0, 1)
    generated = list(range(args.context_frames, args.frames))
    geometry = (held_out["depth"], held_out["K"], held_out["R"], held_out["t"])
    B, V, _, _, H, W = truth.shape
    compared = V * (V - 1) * len(generated) * B * H * W
    overall, per_view = {}, {}
    for name, images in (("samples", samples), ("ground_truth", truth)):
        pairs = pairwise_consistency(images, *geometry, frames=generated)
        overall[name] = ConsistencyScore.from_pairs(*pairs, compared)
        per_view[name] = view_scores_of_pairs(images, truth, pairs, frames=generated,
                                              context_view=args.context_view)
    l1 = float((samples - truth)[:, :, :, args.context_frames:].abs().mean())
    return samples, {"consistency_samples": overall["samples"].error,
                     "consistency_ground_truth": overall["ground_truth"].error,
                     "consistency_coverage": overall["samples"].coverage,
                     "sample_l1": l1, "view_scores": per_view}
