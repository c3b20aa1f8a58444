"""The demo's data: the training pool and the held-out clips rendered with ``paiworld.data``,
encoded with the fixed patch-DCT ``PatchCodec``, conditioned with action maps (plus the last
context frame's latent) and, with REPA, the offline ``GeometryTeacher``'s features; and the
DiT's inputs for this rank's frames of a batch (``_model_inputs``).
"""
from __future__ import annotations

import torch

from paiworld import distributed as pdist
from paiworld.data import GeometryTeacher, PatchCodec, SceneConfig, generate_clips
from paiworld.nn import Cameras, render_action_maps

__all__ = ["CODEC_PATCH", "_build_data", "_model_inputs", "_prepare", "_render_pool",
           "_select"]

CODEC_PATCH = 4  # pixels per latent cell side (PatchCodec)
_RENDER_BATCH = 16


def _render_pool(num: int, scene_cfg: SceneConfig, generator: torch.Generator) -> dict:
    parts = [generate_clips(min(_RENDER_BATCH, num - i), scene_cfg, generator)
             for i in range(0, num, _RENDER_BATCH)]
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


def _prepare(clips: dict, codec: PatchCodec, teacher: GeometryTeacher | None,
             token_grid: tuple[int, int], latent_grid: tuple[int, int], context_frames: int,
             device) -> dict:
    """Latents, conditioning maps and teacher features of rendered clips, on ``device``.

    ``cond (B, V, A, T, h, w)`` goes to the DiT's action-map input: the action maps
    (``P + 1`` channels), then, with context frames, the last context frame's latent repeated
    over every frame (``C`` channels), as image-to-video models concatenate their
    conditioning latent.
    """
    H, W = clips["rgb"].shape[-2:]
    out = {k: v.to(device) for k, v in clips.items()}
    out["latent"] = codec.encode(out["rgb"])
    cams = Cameras.from_image_intrinsics(out["K"], (H, W), out["R"], out["t"], token_grid)
    action = render_action_maps(out["points"], out["gripper"], cams, out_hw=latent_grid)
    if context_frames:
        last = out["latent"][:, :, :, context_frames - 1:context_frames]
        action = torch.cat([action, last.expand_as(out["latent"])], dim=2)
    out["cond"] = action
    if teacher is not None:
        out["teacher"] = torch.cat([
            teacher(out["rgb"][i:i + _RENDER_BATCH], depth=out["depth"][i:i + _RENDER_BATCH],
                    K=out["K"][i:i + _RENDER_BATCH], R=out["R"][i:i + _RENDER_BATCH],
                    t=out["t"][i:i + _RENDER_BATCH])
            for i in range(0, out["rgb"].shape[0], _RENDER_BATCH)])
    return out


def _select(pool: dict, idx: torch.Tensor) -> dict:
    return {k: v[idx] for k, v in pool.items()}


def _model_inputs(batch: dict, image_hw, token_grid) -> dict:
    """The DiT's conditioning of this rank's frames of ``batch`` (all of them in one process)."""
    T = batch["cond"].shape[3]
    cams = Cameras.from_image_intrinsics(batch["K"], image_hw, batch["R"], batch["t"],
                                         token_grid)
    return dict(text=batch["caption"], cameras=cams.select_frames(*pdist.frame_range(T)),
                action_maps=pdist.shard_frames(batch["cond"], 3))


def _build_data(args, device):
    """Render, encode and move the training pool and the held-out clips."""
    H = W = args.image_size
    latent_grid = (H // CODEC_PATCH, W // CODEC_PATCH)
    dit_patch = 1 if args.image_size <= 32 else 2
    token_grid = (latent_grid[0] // dit_patch, latent_grid[1] // dit_patch)
    scene_cfg = SceneConfig(image_size=H, frames=args.frames)
    train_clips = _render_pool(args.train_clips, scene_cfg,
                               torch.Generator().manual_seed(args.seed))
    eval_clips = _render_pool(args.eval_clips, scene_cfg,
                              torch.Generator().manual_seed(args.seed + 1_000_003))
    codec = PatchCodec.fit(train_clips["rgb"], CODEC_PATCH)
    teacher = GeometryTeacher(patch_size=CODEC_PATCH) if args.repa else None
    train = _prepare(train_clips, codec, teacher, token_grid, latent_grid,
                     args.context_frames, device)
    held_out = _prepare(eval_clips, codec, None, token_grid, latent_grid, args.context_frames,
                        device)
    return dict(train=train, held_out=held_out, codec=codec, teacher=teacher,
                scene_cfg=scene_cfg, image_hw=(H, W), token_grid=token_grid,
                dit_patch=dit_patch)
