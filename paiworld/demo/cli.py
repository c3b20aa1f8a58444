"""The demo's command lines: the training flags (``build_parser``), their value types and
their cross-checks (``parse_args``: image size, context frames, head dim, device, the
warm-up's default, ``--resume`` against its checkpoint), the check that ``--frames`` and
``--heads`` split over the ``torchrun`` ranks, and the ``sample`` sub-command's flags
(``build_sample_parser``, ``parse_sample_args``). Every problem exits through ``argparse``'s
``parser.error`` (SystemExit 2) before anything is rendered or written.
"""
from __future__ import annotations

import argparse
import math
import sys

import torch

from .checkpoint import checkpoint_path, read_checkpoint

__all__ = ["PRESETS", "build_parser", "build_sample_parser", "default_warmup", "parse_args",
           "parse_sample_args", "_check_world_size"]

# Sizes of a run, by where it runs; flags given on the command line override them. "cpu" is
# the parser's defaults (minutes on two cores). "gpu" is sized for one data-centre GPU: 4x the
# pixels per view, twice the frames, a 3x wider and twice as deep model, 8x the training
# clips and 10x the steps. Neither sets --warmup: it follows --steps (default_warmup).
PRESETS: dict[str, dict[str, object]] = {
    "cpu": {},
    "gpu": {"steps": 3000, "batch_size": 16, "frames": 8, "context_frames": 2, "image_size": 64,
            "train_clips": 1024, "eval_clips": 4, "dim": 384, "depth": 8, "heads": 6,
            "lr": 1e-3, "sample_steps": 30},
}

# A resumed run takes these from its checkpoint unless given, and must keep them when given:
# they change the model, the data or the generators' streams (the step generator lives on the
# device).
RESUME_MUST_MATCH = ("preset", "frames", "context_frames", "image_size", "train_clips", "dim",
                     "depth", "heads", "cross_view", "repa", "backbone", "task", "seed",
                     "device")
# Flags a resumed run never takes from its checkpoint: where and how this run runs.
_NOT_INHERITED = ("resume", "out", "quiet", "cache", "cache_dir")


# --task view: the view whose whole clip is context (egocentric; see paiworld.data.VIEW_NAMES).
CONTEXT_VIEW = 0


def default_warmup(steps: int) -> int:
    """The warm-up when ``--warmup`` is not given: 5% of ``steps``, at least 1."""
    return max(1, steps // 20)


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
    """The demo's training command line (``python -m paiworld.demo [flags]``)."""
    p = argparse.ArgumentParser(
        prog="python -m paiworld.demo",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description="Train a small multi-view world-model DiT (flow matching + 0.5 x Latent "
                    "3D-REPA) on generated three-camera robot scenes, then sample it and score "
                    "the cross-view consistency of the samples.",
        epilog="Sampling a saved run: python -m paiworld.demo sample RUN_DIR [--clips N] "
               "[--sample-steps K] [--seed S] [--out DIR] (see its --help).")
    p.add_argument("--preset", choices=tuple(PRESETS), default="cpu",
                   help="run size: 'cpu' (these defaults) or 'gpu' (one data-centre GPU: "
                        + ", ".join(f"{k.replace('_', '-')} {v}" for k, v in PRESETS["gpu"].items())
                        + "); flags given explicitly override it")
    size = p.add_argument_group("data and model size")
    size.add_argument("--steps", type=_int_at_least(1), default=300,
                      help="training steps (the total, also when resuming)")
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
    ablation.add_argument("--backbone", choices=("per-view", "flat"), default="per-view",
                          help="the temporal attention: per view, or 'flat' over the tokens of "
                               "all views at once (flat multi-view concatenation with a view "
                               "embedding, no geometry: the paper's baseline backbone)")
    ablation.add_argument("--task", choices=("frames", "view"), default="frames",
                          help="what is given as context: 'frames', the first --context-frames "
                               "frames of every view; 'view', those and the whole clip of view "
                               "0, so the other views' motion is seen only through it")
    train = p.add_argument_group("optimisation and run")
    train.add_argument("--lr", type=_positive_float, default=2e-3, help="peak AdamW learning rate")
    train.add_argument("--warmup", type=_int_at_least(0), default=None,
                       help="linear warm-up steps, then cosine decay to 10%% of --lr; unset: "
                            "5%% of --steps (at least 1)")
    train.add_argument("--sample-steps", type=_int_at_least(1), default=20,
                       help="Euler steps when sampling")
    train.add_argument("--device", choices=("cpu", "cuda"), default=None,
                       help="unset: cuda if available, else cpu")
    train.add_argument("--out", default=None, help="run directory; unset: runs/<timestamp>")
    train.add_argument("--seed", type=_int_at_least(0), default=0, help="seed of data, init, noise")
    train.add_argument("--resume", metavar="PATH", default=None,
                       help="continue training from a run directory or its checkpoint.pt "
                            "(model, REPA, optimizer, scheduler, generators, loss history) up "
                            "to --steps; flags not given are the checkpoint's, model and data "
                            "flags given must match it; one process only")
    train.add_argument("--cache", action=argparse.BooleanOptionalAction, default=True,
                       help="keep the rendered clips and teacher features in --cache-dir, "
                            "keyed by the settings that make them, and load them from there")
    train.add_argument("--cache-dir", default=None,
                       help="data cache directory; unset: $PAIWORLD_CACHE_DIR/demo, else "
                            "~/.cache/paiworld/demo")
    train.add_argument("--quiet", action="store_true",
                       help="print nothing but errors and warnings (e.g. no matplotlib)")
    return p


def _explicit(argv: list[str]) -> set[str]:
    """The destinations of the flags given in ``argv`` (valid flags, already parsed once)."""
    p = build_parser()
    for action in p._actions:
        action.default = argparse.SUPPRESS   # unset flags stay out of the namespace
    return set(vars(p.parse_known_args(argv)[0]))


def _flag(dest: str, value) -> str:
    name = dest.replace("_", "-")
    if isinstance(value, bool):
        return f"--{name}" if value else f"--no-{name}"
    return f"--{name} {value}"


def _resume_defaults(parser: argparse.ArgumentParser, path: str) -> dict:
    """Make the checkpoint's flags the parser's defaults; returns them, plus ``_step`` (the
    checkpoint's step) and ``_path`` (the checkpoint file)."""
    try:
        ckpt = read_checkpoint(path, for_resume=True, mmap=True)
        saved = {**ckpt["args"], "_step": int(ckpt["step"]), "_path": checkpoint_path(path)}
    except (FileNotFoundError, ValueError) as exc:
        parser.error(f"--resume {path}: {exc}")
    dests = {a.dest for a in parser._actions}
    parser.set_defaults(**{k: v for k, v in saved.items()
                           if k in dests and k not in _NOT_INHERITED})
    if saved.get("auto_warmup", False):
        parser.set_defaults(warmup=None)   # it follows this run's --steps again
    return saved


def _check_resume(parser: argparse.ArgumentParser, args: argparse.Namespace,
                  explicit: set[str], saved: dict) -> None:
    for dest in RESUME_MUST_MATCH:
        if dest in explicit and dest in saved and getattr(args, dest) != saved[dest]:
            parser.error(f"{_flag(dest, getattr(args, dest))} does not match the checkpoint "
                         f"({_flag(dest, saved[dest])}): it changes the model, the data or "
                         f"the random streams, so --resume keeps the checkpoint's (leave the "
                         f"flag out)")
    if args.steps <= saved["_step"]:
        parser.error(f"--steps ({args.steps}) must be larger than the checkpoint's step "
                     f"({saved['_step']}): it is the total to train to (to sample the "
                     f"checkpoint instead: python -m paiworld.demo sample {saved['_path']})")
    args.resume = saved["_path"]


def _resolve_device(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    if args.device is None:
        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    elif args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: CUDA is not available on this machine (use --device cpu)")


def parse_args(argv=None) -> argparse.Namespace:
    """Parse and cross-check the training flags ``argv`` (default ``sys.argv[1:]``); problems
    exit through ``parser.error`` (SystemExit 2).

    Returns the flags, with ``warmup`` resolved (``auto_warmup``: it came from
    ``default_warmup``), ``device`` resolved and, with ``--resume``, the unset flags taken
    from the checkpoint and ``resume`` the checkpoint file's path.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    known, _ = parser.parse_known_args(argv)
    parser.set_defaults(**PRESETS[known.preset])
    saved = _resume_defaults(parser, known.resume) if known.resume is not None else None
    args = parser.parse_args(argv)
    if args.image_size % 8 != 0:
        parser.error(f"--image-size must be a multiple of 8 (4-pixel codec patches, then DiT "
                     f"patches), got {args.image_size}")
    if args.context_frames >= args.frames:
        parser.error(f"--context-frames ({args.context_frames}) must be smaller than --frames "
                     f"({args.frames}): at least one frame has to be generated")
    args.context_view = CONTEXT_VIEW if args.task == "view" else None
    if args.dim % args.heads != 0:
        parser.error(f"--dim ({args.dim}) must be a multiple of --heads ({args.heads})")
    head_dim = args.dim // args.heads
    if head_dim % 4 != 0 or head_dim < 8:
        parser.error(f"--dim / --heads = {head_dim} must be a multiple of 4 and at least 8 "
                     "(Geo-RoPE and 3D RoPE split the head dim)")
    if head_dim > 256:
        parser.error(f"--dim / --heads = {head_dim} must be at most 256")
    args.auto_warmup = args.warmup is None
    if args.auto_warmup:
        args.warmup = default_warmup(args.steps)
    if saved is not None:
        _check_resume(parser, args, _explicit(argv), saved)
    _resolve_device(parser, args)
    return args


def _check_world_size(args: argparse.Namespace, world_size: int) -> None:
    """Frame parallelism splits the frames and the temporal-attention heads over the ranks;
    a mismatch exits through ``parser.error`` (SystemExit 2), as does ``--resume`` with
    several processes."""
    if args.resume is not None and world_size > 1:
        build_parser().error(f"--resume continues a run in one process; got {world_size} "
                             "processes (torchrun --nproc-per-node)")
    for flag, value, what in (("--frames", args.frames, "frames of every clip"),
                              ("--heads", args.heads, "temporal-attention heads")):
        if value % world_size:
            build_parser().error(f"{flag} ({value}) must be a multiple of the number of "
                                 f"processes ({world_size}, torchrun --nproc-per-node): the "
                                 f"{what} are split over them")


def build_sample_parser() -> argparse.ArgumentParser:
    """The ``sample`` sub-command's command line (``python -m paiworld.demo sample ...``)."""
    p = argparse.ArgumentParser(
        prog="python -m paiworld.demo sample",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description="Rebuild the model of a saved demo run from its checkpoint, sample "
                    "held-out clips, write samples.png, samples_<view>.gif and scores.json, "
                    "and print the cross-view consistency scores.")
    p.add_argument("checkpoint", metavar="RUN_DIR_OR_CHECKPOINT",
                   help="a run directory or its checkpoint.pt")
    p.add_argument("--clips", type=_int_at_least(1), default=None,
                   help="held-out clips to sample; unset: the run's --eval-clips")
    p.add_argument("--sample-steps", type=_int_at_least(1), default=None,
                   help="Euler steps; unset: the run's --sample-steps")
    p.add_argument("--seed", type=_int_at_least(0), default=None,
                   help="seed of the held-out clips and the noise; unset: the run's (its "
                        "held-out clips and samples again)")
    p.add_argument("--out", default=None,
                   help="output directory; unset: <run dir>/sample-<timestamp>")
    p.add_argument("--device", choices=("cpu", "cuda"), default=None,
                   help="unset: cuda if available, else cpu")
    p.add_argument("--quiet", action="store_true",
                   help="print nothing but errors and warnings")
    return p


def parse_sample_args(argv=None) -> argparse.Namespace:
    """Parse the ``sample`` flags ``argv`` (default ``sys.argv[2:]``); returns them with
    ``checkpoint`` the checkpoint file's path and ``device`` resolved. A missing checkpoint
    exits through ``parser.error``."""
    parser = build_sample_parser()
    args = parser.parse_args(sys.argv[2:] if argv is None else list(argv))
    try:
        args.checkpoint = checkpoint_path(args.checkpoint)
    except FileNotFoundError as exc:
        parser.error(str(exc))
    _resolve_device(parser, args)
    return args
