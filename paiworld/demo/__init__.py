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

The package, one layer per module, each importing only the modules listed before it:

- ``cli``: the flags and their checks (``build_parser``, ``parse_args``, the world-size
  check);
- ``console``: what rank 0 prints (log lines, the progress bar, the closing report);
- ``clips``: rendering, encoding and conditioning the clips; the DiT's inputs for this
  rank's frames;
- ``model``: the DiT and Latent 3D-REPA built from the flags, and their frame-parallel,
  FSDP2-sharded form under ``torchrun``;
- ``training``: the learning-rate schedule, the context-frame flow loss, the training loop
  and the checkpoint state;
- ``evaluation``: sampling the held-out clips and scoring the samples;
- ``plots``: ``loss.png`` and ``samples.png`` (matplotlib is imported only when plotting);
- ``run``: ``main``, the run it drives and the run directory's files;
- ``__main__``: the ``python -m paiworld.demo`` / ``torchrun -m paiworld.demo`` entry point.

``main(argv)`` runs the demo and returns its summary dict (also used by the tests). The
underscore names below are re-exported for the tests; a test that replaces one of them
(``monkeypatch``) patches the module that defines it (e.g. ``paiworld.demo.plots``), since
the other modules look it up there.
"""
from __future__ import annotations

from .cli import _check_world_size, build_parser, parse_args
from .clips import CODEC_PATCH
from .console import ProgressBar
from .model import REPA_WEIGHT
from .plots import _load_pyplot
from .run import _run_dir, main
from .training import context_flow_loss, lr_factor

__all__ = [
    "build_parser",
    "parse_args",
    "context_flow_loss",
    "lr_factor",
    "main",
    "ProgressBar",
    "CODEC_PATCH",
    "REPA_WEIGHT",
    "_check_world_size",
    "_run_dir",
    "_load_pyplot",
]
