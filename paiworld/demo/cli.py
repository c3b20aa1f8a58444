"""The demo's command line: the flags (``build_parser``), their value types and their
cross-checks (``parse_args``: image size, context frames, head dim, device), and the check
that ``--frames`` and ``--heads`` split over the ``torchrun`` ranks. Every problem exits
through ``argparse``'s ``parser.error`` (SystemExit 2) before anything is rendered or written.
"""
from __future__ import annotations

import argparse
import math

import torch

__all__ = ["PRESETS", "build_parser", "parse_args", "_check_world_size"]

# Sizes of a run, by where it runs; flags given on the command line override them. "cpu" is
# the parser's defaults (minutes on two cores). "gpu" is sized for one data-centre GPU: 4x the
# pixels per view, twice the frames, a 3x wider and twice as deep model, 8x the training
# clips and 10x the steps.
PRESETS: dict[str, dict[str, object]] = {
    "cpu": {},
    "gpu": {"steps": 3000, "batch_size": 16, "frames": 8, "context_frames": 2, "image_size": 64,
            "train_clips": 1024, "eval_clips": 4, "dim": 384, "depth": 8, "heads": 6,
            "lr": 1e-3, "warmup": 200, "sample_steps": 30},
}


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
    p.add_argument("--preset", choices=tuple(PRESETS), default="cpu",
                   help="run size: 'cpu' (these defaults) or 'gpu' (one data-centre GPU: "
                        + ", ".join(f"{k.replace('_', '-')} {v}" for k, v in PRESETS["gpu"].items())
                        + "); flags given explicitly override it")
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
    preset, _ = parser.parse_known_args(argv)
    parser.set_defaults(**PRESETS[preset.preset])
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
