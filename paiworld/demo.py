"""The main job: train the small multi-view world model end to end on generated scenes.

    python -m paiworld.demo [--steps N] [--device cuda] [--no-cross-view] [--no-repa] ...
    torchrun --nproc-per-node N -m paiworld.demo [the same flags]

What a run does:

1. Renders a pool of training clips and a few held-out clips with ``paiworld.data`` (three
   cameras: egocentric, eye-to-hand, wrist; a gripper reaching for an object), encodes the
   frames with the fixed patch-DCT ``PatchCodec`` (4 x 4 pixel patches, no VAE), the
   trajectory as action maps (``paiworld.nn.render_action_maps`` on the latent grid) and the
   rendered geometry with the offline ``GeometryTeacher``.
2. Trains ``paiworld.nn.MultiViewDiT`` (text = the scene caption vector, Geo-RoPE cameras,
   action maps) with rectified flow matching plus ``0.5 x`` Latent 3D-REPA, AdamW with
   linear warm-up and cosine decay, a plain-text progress bar (loss parts, tokens/s).
   The first ``--context-frames`` latent frames of every view are given clean (the world
   model predicts the rest from them and the actions): they are left un-noised at every
   flow time and out of the loss (with ``--context-frames 0`` the loss is exactly
   ``paiworld.nn.flow_matching_loss``), and the last of them is also concatenated on
   channels to every frame, next to the action maps, through the DiT's action-map input
   (as image-to-video models concatenate their conditioning latent).
3. Samples the held-out clips (Euler), and prints the cross-view consistency score of the
   samples and of the ground truth (``paiworld.data.cross_view_consistency``: warp each view
   into the others with the known depth and cameras; mean abs photometric error, lower is
   better) over the generated frames.

The run directory (``--out``, default ``runs/<timestamp>``) gets ``checkpoint.pt`` (model,
REPA projector, optimizer, scheduler, configs), ``metrics.json`` (loss history and summary),
``loss.png`` and ``samples.png`` (sampled frames under the ground truth). The PNGs need
matplotlib (the ``demo`` extra: ``pip install 'paiworld[demo]'``); without it they are
skipped with a note. ``--device cuda`` runs every op with ``backend="auto"``, i.e. the Triton
kernels; on CPU ``"auto"`` picks the C++ backend when built, else PyTorch.

Under ``torchrun --nproc-per-node N`` (``paiworld.distributed``; NCCL on GPUs, gloo on CPU)
the ranks train one model together on the same clips: every clip's frames are split over
the ranks (frame parallelism: per-view temporal attention exchanges heads all-to-all,
Latent 3D-REPA gathers only its anchors' features), the parameters are sharded with FSDP2
(bf16 compute, fp32 gradient reduction on CUDA; fp32 on CPU), and every rank draws the same
clips, flow times and noise, so the losses are the single-process ones up to float rounding.
``--frames`` and ``--heads`` must be multiples of ``N``. Rank 0 alone prints, plots and
writes the run directory.

``main(argv)`` runs the demo and returns its summary dict (also used by the tests).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import asdict

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn

from paiworld import distributed as pdist
from paiworld.data import (
    VIEW_NAMES,
    GeometryTeacher,
    PatchCodec,
    SceneConfig,
    caption_dim,
    cross_view_consistency,
    generate_clips,
)
from paiworld.nn import (
    Cameras,
    Latent3DREPA,
    MultiViewDiT,
    MultiViewDiTConfig,
    euler_sample,
    render_action_maps,
)

__all__ = ["build_parser", "parse_args", "context_flow_loss", "lr_factor", "main"]

CODEC_PATCH = 4  # pixels per latent cell side (PatchCodec)
REPA_WEIGHT = 0.5  # L = L_flow + 0.5 (L_spatial + L_temporal)
_RENDER_BATCH = 16


def _int_at_least(minimum: int):
    def convert(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value
    convert.__name__ = "int"
    return convert


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The demo's command-line interface."""
    p = argparse.ArgumentParser(
        prog="python -m paiworld.demo",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description="Train a small multi-view world-model DiT (flow matching + 0.5 x Latent "
                    "3D-REPA) on generated three-camera robot scenes, then sample it and score "
                    "the cross-view consistency of the samples.")
    size = p.add_argument_group("data and model size")
    size.add_argument("--steps", type=_int_at_least(1), default=300, help="training steps")
    size.add_argument("--batch-size", type=_int_at_least(1), default=4, help="clips per step")
    size.add_argument("--frames", type=_int_at_least(2), default=4,
                      help="frames per clip (latent frames; the codec does not compress time)")
    size.add_argument("--context-frames", type=_int_at_least(0), default=1,
                      help="leading frames given clean to the model (0: generate all frames)")
    size.add_argument("--image-size", type=_int_at_least(16), default=32,
                      help="square image side in pixels, a multiple of 8")
    size.add_argument("--train-clips", type=_int_at_least(1), default=128,
                      help="clips rendered for training (sampled with replacement)")
    size.add_argument("--eval-clips", type=_int_at_least(1), default=2,
                      help="held-out clips sampled and scored at the end")
    size.add_argument("--dim", type=_int_at_least(8), default=128, help="model width")
    size.add_argument("--depth", type=_int_at_least(1), default=4, help="DiT blocks")
    size.add_argument("--heads", type=_int_at_least(1), default=4, help="attention heads")
    ablation = p.add_argument_group("ablations (the paper's)")
    ablation.add_argument("--cross-view", action=argparse.BooleanOptionalAction, default=True,
                          help="geometry-aware cross-view attention layers and spatial-concat "
                               "blocks (off: views only meet through the conditioning)")
    ablation.add_argument("--repa", action=argparse.BooleanOptionalAction, default=True,
                          help="the 0.5 x Latent 3D-REPA loss against the offline 3D teacher")
    train = p.add_argument_group("optimisation and run")
    train.add_argument("--lr", type=_positive_float, default=2e-3, help="peak AdamW learning rate")
    train.add_argument("--warmup", type=_int_at_least(0), default=20,
                       help="linear warm-up steps (then cosine decay to 10%% of --lr)")
    train.add_argument("--sample-steps", type=_int_at_least(1), default=20,
                       help="Euler steps when sampling")
    train.add_argument("--device", choices=("cpu", "cuda"), default=None,
                       help="unset: cuda if available, else cpu")
    train.add_argument("--out", default=None, help="run directory; unset: runs/<timestamp>")
    train.add_argument("--seed", type=_int_at_least(0), default=0, help="seed of data, init, noise")
    train.add_argument("--quiet", action="store_true",
                       help="print nothing but errors and warnings (e.g. no matplotlib)")
    return p


def parse_args(argv=None) -> argparse.Namespace:
    """Parse and cross-check the flags; problems exit through ``parser.error`` (SystemExit 2)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.image_size % 8 != 0:
        parser.error(f"--image-size must be a multiple of 8 (4-pixel codec patches, then DiT "
                     f"patches), got {args.image_size}")
    if args.context_frames >= args.frames:
        parser.error(f"--context-frames ({args.context_frames}) must be smaller than --frames "
                     f"({args.frames}): at least one frame has to be generated")
    if args.dim % args.heads != 0:
        parser.error(f"--dim ({args.dim}) must be a multiple of --heads ({args.heads})")
    head_dim = args.dim // args.heads
    if head_dim % 4 != 0 or head_dim < 8:
        parser.error(f"--dim / --heads = {head_dim} must be a multiple of 4 and at least 8 "
                     "(Geo-RoPE and 3D RoPE split the head dim)")
    if head_dim > 256:
        parser.error(f"--dim / --heads = {head_dim} must be at most 256")
    if args.device is None:
        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    elif args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: CUDA is not available on this machine (use --device cpu)")
    return args


def _check_world_size(args: argparse.Namespace, world_size: int) -> None:
    """Frame parallelism splits the frames and the temporal-attention heads over the ranks;
    a mismatch exits through ``parser.error`` (SystemExit 2)."""
    for flag, value, what in (("--frames", args.frames, "frames of every clip"),
                              ("--heads", args.heads, "temporal-attention heads")):
        if value % world_size:
            build_parser().error(f"{flag} ({value}) must be a multiple of the number of "
                                 f"processes ({world_size}, torchrun --nproc-per-node): the "
                                 f"{what} are split over them")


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


def _log(args, *parts, **kwargs) -> None:
    if not args.quiet and pdist.is_main_process():
        print(*parts, **kwargs, flush=True)


class ProgressBar:
    """A plain-text progress bar: redrawn in place on a terminal, a line every ~5% otherwise."""

    def __init__(self, total: int, enabled: bool, stream=None, width: int = 24):
        self.total = total
        self.enabled = enabled
        self.stream = stream if stream is not None else sys.stdout
        self.width = width
        self.tty = self.enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self.every = max(1, total // 20)
        self.start = time.perf_counter()

    def update(self, step: int, parts: dict[str, float], tokens_per_s: float, lr: float) -> None:
        """Show step ``step`` (1-based) with its loss ``parts``, throughput and learning rate."""
        if not self.enabled or (not self.tty and step % self.every and step != self.total):
            return
        filled = int(self.width * step / self.total)
        bar = "#" * filled + "." * (self.width - filled)
        elapsed = time.perf_counter() - self.start
        eta = elapsed / step * (self.total - step)
        losses = " ".join(f"{k} {v:.4f}" for k, v in parts.items())
        line = (f"[{bar}] {step}/{self.total} {losses} | lr {lr:.2e} | "
                f"{tokens_per_s / 1000:.1f}k tok/s | {elapsed:.0f}s, eta {eta:.0f}s")
        if self.tty:
            self.stream.write("\r" + line)
            if step == self.total:
                self.stream.write("\n")
        else:
            self.stream.write(line + "\n")
        self.stream.flush()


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


def _model_config(args, latent_channels: int, text_dim: int, action_channels: int,
                  dit_patch: int) -> MultiViewDiTConfig:
    depth = args.depth
    return MultiViewDiTConfig(
        latent_channels=latent_channels,
        patch_size=dit_patch,
        dim=args.dim,
        depth=depth,
        num_heads=args.heads,
        cross_view_layers=tuple(range(1, depth, 2)) if args.cross_view else (),
        spatial_concat_period=4 if args.cross_view and depth >= 4 else 0,
        text_dim=text_dim,
        action_channels=action_channels,
        repa_layer=max(depth // 2 - 1, 0) if args.repa else None,
        mlp_ratio=4.0,
        attention_backend="auto",
        time_embed_dim=128,
    )


def _run_dir(out: str | None) -> str:
    if out is None:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        out = os.path.join("runs", stamp)
        n = 1
        while os.path.exists(out):
            n += 1
            out = os.path.join("runs", f"{stamp}-{n}")
    os.makedirs(out, exist_ok=True)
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


def _load_pyplot():
    try:
        import matplotlib
    except ImportError:
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _plot_losses(plt, history: dict, path: str) -> None:
    fig, ax = plt.subplots(figsize=(7, 4))
    steps = history["step"]
    for key, label in (("loss", "total"), ("flow", "flow matching"),
                       ("repa_spatial", "REPA spatial"), ("repa_temporal", "REPA temporal")):
        values = history.get(key)
        if not values:
            continue
        line, = ax.plot(steps, values, alpha=0.25, linewidth=0.8)
        k = max(1, len(values) // 25)
        smooth = [sum(values[max(0, i - k + 1):i + 1]) / len(values[max(0, i - k + 1):i + 1])
                  for i in range(len(values))]
        ax.plot(steps, smooth, color=line.get_color(), label=label, linewidth=1.6)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("training loss (faint: per step; solid: moving average)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_samples(plt, truth: torch.Tensor, samples: torch.Tensor, context_frames: int,
                  path: str, max_clips: int = 2) -> None:
    """Rows: per clip and view, ground truth then sample; columns: frames."""
    B, V, _, T = truth.shape[:4]
    clips = min(B, max_clips)
    fig, axes = plt.subplots(clips * V * 2, T, figsize=(1.25 * T + 1.2, 1.25 * clips * V * 2),
                             squeeze=False)
    for b in range(clips):
        for v in range(V):
            for kind, images in enumerate((truth, samples)):
                row = (b * V + v) * 2 + kind
                for f in range(T):
                    ax = axes[row, f]
                    ax.imshow(images[b, v, :, f].permute(1, 2, 0).clamp(0, 1).cpu().numpy(),
                              interpolation="nearest")
                    ax.set_xticks([])
                    ax.set_yticks([])
                    if row == 0:
                        ax.set_title(f"t={f}" + (" (ctx)" if f < context_frames else ""),
                                     fontsize=8)
                    if f == 0:
                        ax.set_ylabel(f"clip {b}\n{VIEW_NAMES[v]}\n{('truth', 'sample')[kind]}",
                                      fontsize=7)
    fig.suptitle("each view: ground truth (upper row), sample (lower row)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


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


def _build_model(args, data, device):
    """The DiT and (with ``--repa``) the Latent 3D-REPA module on ``device``."""
    config = _model_config(args, data["codec"].latent_channels(),
                           caption_dim(data["scene_cfg"]), data["train"]["cond"].shape[2],
                           data["dit_patch"])
    model = MultiViewDiT(config).to(device)
    repa = None
    if args.repa:
        gh, gw = data["token_grid"]
        tokens_per_frame = len(VIEW_NAMES) * gh * gw
        repa = Latent3DREPA(config.dim, data["teacher"].feature_dim,
                            spatial_anchors=min(64, tokens_per_frame),
                            temporal_anchors=min(256, tokens_per_frame * args.frames),
                            weight=REPA_WEIGHT).to(device)
    return config, model, repa


def _distribute(model, repa, device: torch.device) -> None:
    """Under torchrun: the DiT frame-parallel over all ranks and both modules' parameters
    sharded with FSDP2, in place (mixed precision on CUDA). The ranks share one clip, so
    their per-frame gradient parts are summed (``gradient_divide_factor=1``), not averaged.
    One process: nothing to do."""
    if pdist.group_size() == 1:
        return
    pdist.make_frame_parallel(model)
    for module in (model, repa):
        if module is not None:
            pdist.shard_model(module, dist.group.WORLD, mixed_precision=device.type == "cuda",
                              gradient_divide_factor=1.0)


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


def _write_plots(args, out_dir, history, truth, samples):
    """``(loss_plot, samples_plot)`` paths, or Nones (with a note) without matplotlib."""
    plt = _load_pyplot()
    if plt is None:
        print("note: matplotlib is not installed (pip install 'paiworld[demo]'); skipping "
              "loss.png and samples.png", file=sys.stderr)
        return None, None
    loss_plot = os.path.join(out_dir, "loss.png")
    samples_plot = os.path.join(out_dir, "samples.png")
    _plot_losses(plt, history, loss_plot)
    _plot_samples(plt, truth, samples, args.context_frames, samples_plot)
    return loss_plot, samples_plot


def _report(args, summary) -> None:
    s = summary
    repa = (f", REPA spatial {s['final_repa_spatial']:.4f}, temporal "
            f"{s['final_repa_temporal']:.4f}" if s["final_repa_spatial"] is not None else "")
    _log(args, f"trained {s['steps']} steps in {s['train_seconds']:.1f}s "
               f"({s['tokens_per_second'] / 1000:.1f}k tokens/s); final loss "
               f"{s['final_loss']:.4f} (flow {s['final_flow']:.4f}{repa})")
    _log(args, f"cross-view consistency over the generated frames (mean abs photometric "
               f"error of depth-warped views, lower is better; {s['consistency_coverage']:.0%} "
               f"of pixel pairs visible):")
    _log(args, f"  samples       {s['consistency_samples']:.4f}")
    _log(args, f"  ground truth  {s['consistency_ground_truth']:.4f}")
    _log(args, f"  samples vs ground truth, mean abs error {s['sample_l1']:.4f}")
    files = "checkpoint.pt, metrics.json" + (", loss.png, samples.png" if s["loss_plot"] else "")
    _log(args, f"run directory: {s['out_dir']} ({files}); {s['total_seconds']:.0f}s wall, "
               f"{s['cpu_seconds']:.0f} CPU-s on {torch.get_num_threads()} threads")


def main(argv=None) -> dict | None:
    """Run the demo with command-line ``argv`` (default ``sys.argv[1:]``).

    Under ``torchrun`` every rank calls it: it joins the process group from torchrun's
    environment (``paiworld.distributed.init_distributed``), trains and samples with the other
    ranks, and at the end meets them at a barrier and destroys the group.

    Returns:
        on rank 0 (the only rank in a plain run), the summary dict: ``final_loss``,
        ``final_flow``, ``final_repa_spatial``, ``final_repa_temporal`` (means over the last
        10% of steps; REPA parts None without REPA), ``consistency_samples``,
        ``consistency_ground_truth`` (mean abs photometric error of depth-warped views over
        the generated frames), ``consistency_coverage``, ``sample_l1`` (mean abs error of the
        samples to the ground truth on generated frames), ``tokens_per_second`` (whole clips,
        all ranks together), ``data_seconds``, ``train_seconds``, ``total_seconds`` (wall),
        ``cpu_seconds`` (this process's CPU time), ``steps``, ``device``, ``world_size``,
        ``out_dir``, ``checkpoint``, ``metrics``, ``loss_plot``, ``samples_plot`` (None when
        matplotlib is missing); None on the other ranks.
    """
    args = parse_args(argv)
    env = pdist.init_distributed(args.device)
    try:
        _check_world_size(args, env.world_size)
        summary = _run(args, env)
    except BaseException:
        pdist.shutdown_distributed(wait=False)
        raise
    pdist.shutdown_distributed()
    return summary


def _run(args, env: pdist.DistributedEnv) -> dict | None:
    t_start, cpu_start = time.perf_counter(), time.process_time()
    device = env.device
    main_process = pdist.is_main_process()
    out_dir = _run_dir(args.out) if main_process else None
    torch.manual_seed(args.seed)   # the same on every rank: the same model, clips and noise

    ranks = (f" x {env.world_size} ranks (frame-parallel, FSDP2)" if env.distributed else "")
    _log(args, f"paiworld demo: {args.train_clips} training clips of {len(VIEW_NAMES)} views x "
               f"{args.frames} frames at {args.image_size}x{args.image_size} px on {device}"
               f"{ranks}; cross-view {'on' if args.cross_view else 'off'}, "
               f"REPA {'on' if args.repa else 'off'}")
    t0 = time.perf_counter()
    data = _build_data(args, device)
    data_seconds = time.perf_counter() - t0
    _log(args, f"rendered and encoded the data in {data_seconds:.1f}s (latent grid "
               f"{tuple(data['train']['latent'].shape[-2:])}, token grid {data['token_grid']}, "
               f"codec scale {data['codec'].scale:.3f})")

    config, model, repa = _build_model(args, data, device)
    _log(args, f"MultiViewDiT: {sum(p.numel() for p in model.parameters()) / 1e6:.2f}M "
               f"parameters, dim {config.dim}, depth {config.depth}, heads {config.num_heads}, "
               f"cross-view layers {list(config.cross_view_layers)}, spatial-concat period "
               f"{config.spatial_concat_period}, REPA layer {config.repa_layer}")
    _distribute(model, repa, device)
    history, optimizer, scheduler, train_seconds = _train(args, model, repa, data, device)
    latents = _sample_held_out(args, model, data, device)
    state = _checkpoint_state(model, repa, optimizer)
    if not main_process:
        return None
    samples, score, score_gt, sample_l1 = _evaluate(args, latents, data)

    checkpoint = os.path.join(out_dir, "checkpoint.pt")
    torch.save({
        **state,
        "scheduler": scheduler.state_dict(),
        "model_config": asdict(config),
        "scene_config": asdict(data["scene_cfg"]),
        "codec": {"patch_size": data["codec"].patch_size, "scale": data["codec"].scale},
        "args": vars(args),
        "step": args.steps,
    }, checkpoint)
    loss_plot, samples_plot = _write_plots(args, out_dir, history, data["held_out"]["rgb"],
                                           samples)

    tail = max(1, args.steps // 10)

    def final(key):
        values = history.get(key)
        return sum(values[-tail:]) / len(values[-tail:]) if values else None

    tokens = (args.batch_size * args.frames * len(VIEW_NAMES) * data["token_grid"][0]
              * data["token_grid"][1])
    summary = {
        "final_loss": final("loss"),
        "final_flow": final("flow"),
        "final_repa_spatial": final("repa_spatial"),
        "final_repa_temporal": final("repa_temporal"),
        "consistency_samples": score.error,
        "consistency_ground_truth": score_gt.error,
        "consistency_coverage": score.coverage,
        "sample_l1": sample_l1,
        "tokens_per_second": tokens * args.steps / train_seconds,
        "data_seconds": data_seconds,
        "train_seconds": train_seconds,
        "steps": args.steps,
        "device": str(device),
        "world_size": env.world_size,
        "out_dir": out_dir,
        "checkpoint": checkpoint,
        "metrics": os.path.join(out_dir, "metrics.json"),
        "loss_plot": loss_plot,
        "samples_plot": samples_plot,
        "total_seconds": time.perf_counter() - t_start,
        "cpu_seconds": time.process_time() - cpu_start,
    }
    with open(summary["metrics"], "w") as f:
        json.dump({"summary": summary, "args": vars(args), "model_config": asdict(config),
                   "history": history}, f, indent=1)
    _report(args, summary)
    return summary


if __name__ == "__main__":
    main()
