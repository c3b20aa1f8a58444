"""The main job: train the small multi-view world model end to end on generated scenes.

    python -m paiworld.demo [--steps N] [--device cuda] [--no-cross-view] [--no-repa] ...
    python -m paiworld.demo --resume RUN_DIR --steps N     # continue a run to N steps
    python -m paiworld.demo sample RUN_DIR [--clips N] [--sample-steps K] [--seed S]
    torchrun --nproc-per-node N -m paiworld.demo [the training flags]

What a run does:

1. Renders a pool of training clips and a few held-out clips with ``paiworld.data`` (three
   cameras: egocentric, eye-to-hand, wrist; a gripper reaching for an object), encodes the
   frames with the fixed patch-DCT ``PatchCodec`` (4 x 4 pixel patches, no VAE), the
   trajectory as action maps (``paiworld.nn.render_action_maps`` on the latent grid) and the
   rendered geometry with the offline ``GeometryTeacher``. The rendered clips and the
   teacher's features are cached on disk (``--cache-dir``, default
   ``$PAIWORLD_CACHE_DIR/demo`` or ``~/.cache/paiworld/demo``; ``--no-cache``), keyed by every
   setting that changes them: a second run with the same data settings loads them.
2. Trains ``paiworld.nn.MultiViewDiT`` (text = the scene caption vector, Geo-RoPE cameras,
   action maps) with rectified flow matching plus ``0.5 x`` Latent 3D-REPA, AdamW with
   linear warm-up (default 5% of ``--steps``) and cosine decay, a tqdm progress bar (loss
   parts, learning rate, tokens/s; tqdm is optional, as are the bars of rendering and
   sampling).
   The first ``--context-frames`` latent frames of every view are given clean (the world
   model predicts the rest from them and the actions): they are left un-noised at every
   flow time and out of the loss (with ``--context-frames 0`` the loss is exactly
   ``paiworld.nn.flow_matching_loss``), and the last of them is also concatenated on
   channels to every frame, next to the action maps, through the DiT's action-map input
   (as image-to-video models concatenate their conditioning latent). With ``--task view``
   view 0's whole clip is context too, so the other views' motion is seen only through it;
   ``--backbone flat`` attends over all views' tokens at once (the paper's baseline).
3. Samples the held-out clips (Euler), and prints the cross-view consistency score of the
   samples and of the ground truth (``paiworld.data.cross_view_consistency``: warp each view
   into the others with the known depth and cameras; mean abs photometric error, lower is
   better) over the generated frames.

The run directory (``--out``, default ``runs/<timestamp>``) gets ``checkpoint.pt`` (model,
REPA projector, optimizer, scheduler, the step and index generators, the loss history,
configs), ``metrics.json`` (loss history and summary), ``loss.png``, ``samples.png``
(sampled frames under the ground truth) and ``samples_<view>.gif`` (per view, ground truth
and sample side by side, frame by frame). The PNGs need matplotlib (the ``demo`` extra:
``pip install 'paiworld[demo]'``), the GIFs PIL (which matplotlib brings); without them they
are skipped with a note. ``--resume RUN_DIR`` continues such a run (one process) from its
step to ``--steps`` with the checkpoint's flags (model and data flags given must match); the
steps it runs are those the uninterrupted run would have run, up to float rounding.
``python -m paiworld.demo sample RUN_DIR`` samples a saved run again (``paiworld.demo.sample``).
``--device cuda`` runs every op with ``backend="auto"``, i.e. the Triton kernels; on CPU
``"auto"`` picks the C++ backend when built, else PyTorch.

Under ``torchrun --nproc-per-node N`` (``paiworld.distributed``; NCCL on GPUs, gloo on CPU)
the ranks train one model together on the same clips: every clip's frames are split over
the ranks (frame parallelism: per-view temporal attention exchanges heads all-to-all,
Latent 3D-REPA gathers only its anchors' features), the parameters are sharded with FSDP2
(bf16 compute, fp32 gradient reduction on CUDA; fp32 on CPU), and every rank draws the same
clips, flow times and noise, so the losses are the single-process ones up to float rounding.
``--frames`` and ``--heads`` must be multiples of ``N``. Rank 0 alone prints, plots and
writes the run directory.

The package, one layer per module, each importing only the modules listed before it:

- ``cache``: the on-disk data cache (keys, checksums, atomic writes);
- ``checkpoint``: finding, reading and restoring ``checkpoint.pt`` (``--resume``, ``sample``);
- ``cli``: the flags and their checks (``build_parser``, ``parse_args``, the world-size
  check, ``--resume`` against its checkpoint, the ``sample`` flags);
- ``console``: what rank 0 prints (log lines, the tqdm progress bars, the closing report);
- ``clips``: rendering, encoding and conditioning the clips; the DiT's inputs for this
  rank's frames;
- ``model``: the DiT and Latent 3D-REPA built from the flags, and their frame-parallel,
  FSDP2-sharded form under ``torchrun``;
- ``training``: the learning-rate schedule, the context-frame flow loss, the training loop
  and the checkpoint state;
- ``scores``: the per-view scores of a run's samples (consistency with the other views and
  the context view, PSNR, SSIM);
- ``evaluation``: sampling the held-out clips and scoring the samples;
- ``plots``: ``loss.png``, ``samples.png`` (matplotlib is imported only when plotting) and
  ``samples_<view>.gif`` (PIL);
- ``run``: ``main``, the run it drives and the run directory's files;
- ``sample``: the ``sample`` sub-command (``sample.main``);
- ``__main__``: the ``python -m paiworld.demo`` / ``torchrun -m paiworld.demo`` entry point
  (``entry``: ``sample`` as the first argument selects the sub-command).

``main(argv)`` runs the training demo and returns its summary dict (also used by the
tests); ``sample_main(argv)`` runs the ``sample`` sub-command and returns its summary. The
underscore names below are re-exported for the tests; a test that replaces one of them
(``monkeypatch``) patches the module that defines it (e.g. ``paiworld.demo.plots``), since
the other modules look it up there.
"""
from __future__ import annotations

from . import cache, clips, console, plots
from .cli import _check_world_size, build_parser, build_sample_parser, default_warmup, parse_args
from .clips import CODEC_PATCH, _build_data
from .console import ProgressBar
from .model import REPA_WEIGHT
from .plots import _load_pil_image, _load_pyplot
from .run import _run_dir, main
from .sample import main as sample_main
from .training import context_flow_loss, lr_factor

__all__ = [
    "build_parser",
    "build_sample_parser",
    "parse_args",
    "default_warmup",
    "sample_main",
    "context_flow_loss",
    "lr_factor",
    "main",
    "ProgressBar",
    "CODEC_PATCH",
    "REPA_WEIGHT",
    "_check_world_size",
    "_run_dir",
    "_build_data",
    "_load_pyplot",
    "_load_pil_image",
    "cache",
    "clips",
    "console",
    "plots",
]
