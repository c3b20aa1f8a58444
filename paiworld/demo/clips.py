"""The demo's data: the training pool and the held-out clips rendered with ``paiworld.data``,
encoded with the fixed patch-DCT ``PatchCodec``, conditioned with action maps (plus the last
context frame's latent) and, with REPA, the offline ``GeometryTeacher``'s features; and the
DiT's inputs for this rank's frames of a batch (``_model_inputs``).

The expensive parts, the rendered clips and the teacher's features, go through the data
cache (``cache.load_or_build``; ``--cache-dir``, ``--no-cache``): the clips keyed by the scene
config, the clip counts, the seed, the render batch and the device type (the clips render on
the run's device, whose float32 arithmetic may differ from the CPU's in the last bits); the
features by the clips' key, the teacher, the codec patch and the device type. The
codec fit, the latents and the conditioning are recomputed from them on every run (cheap),
so ``--context-frames`` is not part of any key.
"""
from __future__ import annotations

from dataclasses import asdict

import torch

from paiworld import distributed as pdist
from paiworld.data import GeometryTeacher, PatchCodec, SceneConfig, generate_clips
from paiworld.nn import Cameras, render_action_maps

from . import cache
from .console import _bars_enabled, progress

__all__ = ["CODEC_PATCH", "EVAL_SEED_OFFSET", "_build_data", "_grids", "_held_out_clips",
           "_model_inputs", "_prepare", "_render_pool", "_select", "_teacher_features"]

CODEC_PATCH = 4  # pixels per latent cell side (PatchCodec)
EVAL_SEED_OFFSET = 1_000_003  # the held-out clips' generator: seed + this
_RENDER_BATCH = 16


def _render_pool(num: int, scene_cfg: SceneConfig, generator: torch.Generator,
                 device, bar=None) -> dict:
    """``num`` clips drawn from ``generator`` in batches of 16, rendered on ``device`` and
    returned on the CPU (``bar``: advanced per clip)."""
    parts = []
    for i in range(0, num, _RENDER_BATCH):
        clip = generate_clips(min(_RENDER_BATCH, num - i), scene_cfg, generator, device=device)
        parts.append({k: v.cpu() for k, v in clip.items()})
        if bar is not None:
            bar.update(parts[-1]["rgb"].shape[0])
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


def _held_out_clips(num: int, scene_cfg: SceneConfig, seed: int, device, bar=None) -> dict:
    """The run's ``num`` held-out clips for ``seed``, rendered on ``device`` (the first ``k`` of
    them are the same for every ``num >= k``)."""
    return _render_pool(num, scene_cfg, torch.Generator().manual_seed(seed + EVAL_SEED_OFFSET),
                        device, bar)


def _grids(image_size: int, dit_patch: int | None = None):
    """``(latent_grid, dit_patch, token_grid)`` of square ``image_size`` views (``dit_patch``
    unset: 1 up to 32 pixels, else 2)."""
    latent_grid = (image_size // CODEC_PATCH, image_size // CODEC_PATCH)
    if dit_patch is None:
        dit_patch = 1 if image_size <= 32 else 2
    return latent_grid, dit_patch, (latent_grid[0] // dit_patch, latent_grid[1] // dit_patch)


def _teacher_features(teacher, clips: dict, device) -> torch.Tensor:
    """The teacher's features of ``clips`` (computed on ``device`` in batches of 16)."""
    feats = []
    for i in range(0, clips["rgb"].shape[0], _RENDER_BATCH):
        part = {k: clips[k][i:i + _RENDER_BATCH].to(device) for k in ("rgb", "depth", "K", "R",
                                                                      "t")}
        feats.append(teacher(part["rgb"], depth=part["depth"], K=part["K"], R=part["R"],
                             t=part["t"]))
    return torch.cat(feats)


def _prepare(clips: dict, codec: PatchCodec, features: torch.Tensor | None,
             token_grid: tuple[int, int], latent_grid: tuple[int, int], context_frames: int,
             device) -> dict:
    """Latents, conditioning maps and (given ``features``) teacher features of rendered
    clips, on ``device``.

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
    if features is not None:
        out["teacher"] = features.to(device)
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


def _render_clips(args, scene_cfg: SceneConfig, device) -> dict[str, torch.Tensor]:
    """The training pool and the held-out clips rendered on ``device``, flat (``train/<key>``,
    ``held_out/<key>``) on the CPU."""
    with progress(args.train_clips + args.eval_clips, _bars_enabled(args), "render",
                  "clip") as bar:
        train = _render_pool(args.train_clips, scene_cfg,
                             torch.Generator().manual_seed(args.seed), device, bar)
        held_out = _held_out_clips(args.eval_clips, scene_cfg, args.seed, device, bar)
    return {**{f"train/{k}": v for k, v in train.items()},
            **{f"held_out/{k}": v for k, v in held_out.items()}}


def _cache_dir(args) -> str | None:
    if not args.cache:
        return None
    return args.cache_dir if args.cache_dir is not None else cache.default_cache_dir()


def _build_data(args, device):
    """Render (or load from the cache), encode and move the training pool and the held-out
    clips; returns the dict the rest of the run reads (``train``, ``held_out``, ``codec``,
    ``teacher``, ``scene_cfg``, ``image_hw``, ``token_grid``, ``dit_patch``, ``cached``: the
    cache files loaded, by kind)."""
    H = W = args.image_size
    latent_grid, dit_patch, token_grid = _grids(args.image_size)
    scene_cfg = SceneConfig(image_size=H, frames=args.frames)
    directory, write = _cache_dir(args), pdist.is_main_process()
    clip_settings = {"scene": asdict(scene_cfg), "train_clips": args.train_clips,
                     "eval_clips": args.eval_clips, "seed": args.seed,
                     "eval_seed_offset": EVAL_SEED_OFFSET, "render_batch": _RENDER_BATCH,
                     "render_device": torch.device(device).type}
    flat, clips_file = cache.load_or_build(directory, "clips", clip_settings,
                                           lambda: _render_clips(args, scene_cfg, device),
                                           write=write)
    clips = {part: {k.split("/", 1)[1]: v for k, v in flat.items() if k.startswith(part + "/")}
             for part in ("train", "held_out")}
    codec = PatchCodec.fit(clips["train"]["rgb"], CODEC_PATCH)
    teacher = GeometryTeacher(patch_size=CODEC_PATCH) if args.repa else None
    features, teacher_file = None, None
    if teacher is not None:
        teacher_settings = {"clips": cache.cache_key("clips", clip_settings),
                            "teacher": repr(teacher), "codec_patch": CODEC_PATCH,
                            "device": torch.device(device).type}
        stored, teacher_file = cache.load_or_build(
            directory, "teacher", teacher_settings,
            lambda: {"features": _teacher_features(teacher, clips["train"], device)},
            write=write)
        features = stored["features"]
    train = _prepare(clips["train"], codec, features, token_grid, latent_grid,
                     args.context_frames, device)
    held_out = _prepare(clips["held_out"], codec, None, token_grid, latent_grid,
                        args.context_frames, device)
    return dict(train=train, held_out=held_out, codec=codec, teacher=teacher,
                scene_cfg=scene_cfg, image_hw=(H, W), token_grid=token_grid,
                dit_patch=dit_patch, cached={"clips": clips_file, "teacher": teacher_file})
