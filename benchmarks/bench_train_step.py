"""Full training steps of ``paiworld.nn.MultiViewDiT``: paiworld against the same model in
plain PyTorch, compiled and eager, in one run.

A step is: flow-matching loss of the DiT on a noisy latent, plus Latent 3D-REPA
(``0.5 (L_spatial + L_temporal)``) of the features of block 1 against teacher features of
width 1024, backward, AdamW step. bf16 autocast over float32 parameters on CUDA (float32 on
CPU). Block stacks (3 views, 30 x 40 latent tokens per view, so S = 3600 per frame, 4 latent
frames, patch 2 over 16 latent channels):

- ``2B-like``: dim 2048, 16 heads x 128, depth 4, cross-view layers at blocks 1 and 3, block 3
  spatial-concat, batch 2;
- ``14B-like``: dim 5120, 40 heads x 128, depth 2, a cross-view layer at block 1, block 1
  spatial-concat, batch 1.

Modes (the same model code): ``paiworld`` (``attention_backend="auto"``, the REPA kernels,
the model and REPA under ``torch.compile`` with paiworld's ops opaque inside the graph);
``PyTorch compiled`` (``attention_backend="sdpa"`` with ``rope_backend="reference"``: compiled
PyTorch Geo-RoPE and 3D RoPE, SDPA (cuDNN), the PyTorch relation loss); ``PyTorch eager``.
On CPU (where compiling takes minutes) the tiny stack runs ``paiworld eager`` (the C++
kernels) against ``PyTorch eager``.

Per mode: the median step time over the timed steps after warm-up (CUDA events around each
step), tokens/s, MFU, the peak memory of the steps, the host time per step (until the step's
Python call returns, before synchronising: near the step time means host-bound) and a GPU-time
breakdown of one profiled step by kernel name.

FLOPs (analytic, the ``flops`` of the rows): per forward, the linear layers ``2 N k n`` over
``N`` tokens (qkv and output projections, MLPs, patch embedding, final layer, the REPA
projector's two convolutions as ``2 N 27 C C`` and ``2 N C 1024``), the relation tiles
``2 M K (C1 + C2)`` per group, and attention ``4 G H S^2 D`` per layer (``G`` groups of ``S``
tokens: frames of all views for the joint layers, views of a clip for temporal ones). A step
counts 3x the forward's linear FLOPs and 3.5x its attention FLOPs; MFU is the step's rate over
the bf16 matmul ceiling measured in the same run.
"""
from __future__ import annotations

import dataclasses
import statistics
import time

import torch

from benchmarks.harness import Case, dtype_name
from paiworld.nn import Cameras, Latent3DREPA, MultiViewDiT, MultiViewDiTConfig
from paiworld.nn.flow import flow_matching_loss

__all__ = ["cases", "Stack", "step_flops", "kernel_category"]

REPA_LAYER = 1


@dataclasses.dataclass(frozen=True)
class Stack:
    """A block stack and the data of one step."""

    name: str
    dim: int
    heads: int
    depth: int
    cross_view_layers: tuple[int, ...]
    spatial_concat_period: int
    batch: int
    views: int = 3
    grid: tuple[int, int] = (30, 40)
    frames: int = 4
    teacher_dim: int = 1024
    latent_channels: int = 16
    patch: int = 2
    spatial_anchors: int = 256
    temporal_anchors: int = 1024

    @property
    def tokens(self) -> int:
        return self.batch * self.frames * self.views * self.grid[0] * self.grid[1]


STACKS = (Stack("2B-like", 2048, 16, 4, (1, 3), 4, 2), Stack("14B-like", 5120, 40, 2, (1,), 2, 1))
QUICK_STACK = Stack("tiny", 64, 2, 2, (1,), 2, 1, grid=(4, 6), frames=2, teacher_dim=16,
                    latent_channels=4, spatial_anchors=16, temporal_anchors=32)
# mode -> (attention_backend, rope_backend, REPA backend, torch.compile)
MODES = {"paiworld": ("auto", None, "auto", True),
         "PyTorch compiled": ("sdpa", "reference", "reference", True),
         "PyTorch eager": ("sdpa", "reference", "reference", False),
         "paiworld eager": ("auto", None, "auto", False)}
CUDA_MODES = ("paiworld", "PyTorch compiled", "PyTorch eager")
CPU_MODES = ("paiworld eager", "PyTorch eager")  # CPU compiles take minutes: eager only


def step_flops(st: Stack) -> float:
    """Analytic FLOPs of one training step (see the module docstring)."""
    C, N, L = st.dim, st.tokens, st.grid[0] * st.grid[1]
    hidden = 4 * C
    cin = st.patch ** 2 * st.latent_channels
    linear = 2 * N * (cin * C + C * cin)                                 # patch in, final out
    attention = 0.0
    head_dim = C // st.heads
    for block in range(st.depth):
        joint = st.spatial_concat_period and (block + 1) % st.spatial_concat_period == 0
        layers = [joint] + ([True] if block in st.cross_view_layers else [])
        for is_joint in layers:
            linear += 2 * N * 4 * C * C                                   # qkv + output proj
            groups, seq = ((st.batch * st.frames, st.views * L) if is_joint
                           else (st.batch * st.views, st.frames * L))
            attention += 4 * groups * st.heads * seq ** 2 * head_dim
        linear += 2 * N * 2 * C * hidden                                  # MLP
    linear += 2 * N * (27 * C * C + C * st.teacher_dim)                  # REPA projector
    frame_tokens = st.views * L
    for groups, M, K in ((st.batch * st.frames, frame_tokens, st.spatial_anchors),
                         (st.batch, st.frames * frame_tokens, st.temporal_anchors)):
        linear += 2 * groups * M * min(K, M) * 2 * st.teacher_dim
    return 3.0 * linear + 3.5 * attention


def _cameras(st: Stack, device) -> Cameras:
    B, T, V = st.batch, st.frames, st.views
    h, w = st.grid
    K = torch.tensor([[1.2 * w, 0.0, w / 2], [0.0, 1.2 * w, h / 2], [0.0, 0.0, 1.0]])
    R = torch.linalg.qr(torch.randn(B, T, V, 3, 3))[0]
    return Cameras(K.expand(B, T, V, 3, 3).clone(), R, torch.randn(B, T, V, 3),
                   st.grid).to(device)


class _Trainer:
    """Model, REPA, optimizer and one step's data of a stack in a mode, on ``device``."""

    def __init__(self, st: Stack, mode: str, device: torch.device):
        attention, rope, repa_backend, compiled = MODES[mode]
        config = MultiViewDiTConfig(
            latent_channels=st.latent_channels, patch_size=st.patch, dim=st.dim, depth=st.depth,
            num_heads=st.heads, cross_view_layers=st.cross_view_layers,
            spatial_concat_period=st.spatial_concat_period, repa_layer=REPA_LAYER,
            attention_backend=attention, rope_backend=rope)
        self.model = MultiViewDiT(config).to(device)
        self.repa = Latent3DREPA(st.dim, st.teacher_dim, st.spatial_anchors,
                                 st.temporal_anchors, backend=repa_backend).to(device)
        self.optimizer = torch.optim.AdamW([*self.model.parameters(), *self.repa.parameters()],
                                           lr=1e-4, fused=device.type == "cuda")
        self.forward, self.repa_loss = self.model, self.repa
        if compiled:
            self.forward, self.repa_loss = torch.compile(self.model), torch.compile(self.repa)
        B, T, V, (h, w) = st.batch, st.frames, st.views, st.grid
        self.st, self.device = st, device
        self.latent = torch.randn(B, V, st.latent_channels, T, h * st.patch, w * st.patch,
                                  device=device)
        self.text = torch.randn(B, config.text_dim, device=device)
        self.cameras = _cameras(st, device)
        self.teacher = torch.randn(B, V, T, h, w, st.teacher_dim, device=device)
        self.autocast = torch.autocast("cuda", torch.bfloat16, enabled=device.type == "cuda")

    def step(self) -> None:
        st = self.st
        with self.autocast:
            flow, features = flow_matching_loss(self.forward, self.latent, text=self.text,
                                                cameras=self.cameras, return_features=True)
            repa, _ = self.repa_loss(features, self.teacher, num_frames=st.frames,
                                     grid_hw=st.grid)
        (flow + repa).backward()
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)


# Kernel-name patterns of the breakdown, first match wins (lower-case substrings).
_CATEGORIES = (
    ("optimizer", ("adam", "multi_tensor", "foreach")),
    ("REPA relation loss", ("relation", "row_norms", "anchor_share", "row_share")),
    ("REPA projector conv", ("conv", "implicit", "dgrad", "wgrad")),
    ("attention bwd", ("attention_bwd", "attention_dkdv", "attention_dq", "attention_delta",
                       "flash_bwd", "fmha_bwd", "cutlassb", "bprop", "attention_backward")),
    ("attention fwd", ("attention_fwd", "flash_fwd", "fmha", "sdpa", "flash_attn", "fprop",
                       "attention")),
    ("RoPE", ("rope", "cos", "sin")),
    ("matmul", ("gemm", "xmma", "cutlass", "nvjet", "matmul", "mm_")),
    ("norms and modulation", ("norm", "rsqrt", "silu", "mean", "var")),
)


def kernel_category(name: str) -> str:
    """The breakdown category of a GPU kernel named ``name`` ("other" if none matches)."""
    lowered = name.lower()
    for category, patterns in _CATEGORIES:
        if any(p in lowered for p in patterns):
            return category
    return "other"


def _breakdown(trainer: _Trainer) -> dict[str, float]:
    """GPU milliseconds of one profiled step per category."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        trainer.step()
        torch.cuda.synchronize(trainer.device)
    totals: dict[str, float] = {}
    for event in prof.key_averages():
        device_us = getattr(event, "self_device_time_total", 0.0)
        if device_us > 0:
            category = kernel_category(event.key)
            totals[category] = totals.get(category, 0.0) + device_us / 1e3
    return dict(sorted(totals.items(), key=lambda kv: -kv[1]))


def _measure(st: Stack, mode: str, device: torch.device, warmup: int, steps: int) -> dict:
    trainer = _Trainer(st, mode, device)
    for _ in range(warmup):
        trainer.step()
    cuda = device.type == "cuda"
    if cuda:
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
    step_ms, host_ms = [], []
    for _ in range(steps):
        if cuda:
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
        t0 = time.perf_counter()
        trainer.step()
        host_ms.append((time.perf_counter() - t0) * 1e3)
        if cuda:
            end.record()
            torch.cuda.synchronize(device)
            step_ms.append(start.elapsed_time(end))
        else:
            step_ms.append(host_ms[-1])
    ms = statistics.median(step_ms)
    row = {"ms": ms, "tokens_per_s": st.tokens / ms * 1e3, "host_ms": statistics.median(host_ms),
           "steps": steps}
    if cuda:
        row["peak_mib"] = torch.cuda.max_memory_allocated(device) / 2 ** 20
        row["breakdown_ms"] = _breakdown(trainer)
    parts = [f"{row['tokens_per_s']:.0f} tokens/s", f"host {row['host_ms']:.1f} ms/step",
             f"{steps} steps"]
    parts += [f"{k} {v:.1f} ms" for k, v in row.get("breakdown_ms", {}).items()]
    row["extra"] = "; ".join(parts)
    return row


def _step_fn(st: Stack, mode: str, device: torch.device):
    """One step of a trainer built on first call (for timing loops outside ``measure``)."""
    state = {}

    def fn():
        if "trainer" not in state:
            state["trainer"] = _Trainer(st, mode, device)
        state["trainer"].step()
    return fn


def cases(device: torch.device, quick: bool) -> list[Case]:
    stacks = (QUICK_STACK,) if quick or device.type != "cuda" else STACKS
    modes = CUDA_MODES if device.type == "cuda" else CPU_MODES
    warmup, steps = (1, 3) if quick or device.type != "cuda" else (3, 10)
    dtype = dtype_name(torch.bfloat16 if device.type == "cuda" else torch.float32)
    out = []
    for st in stacks:
        shape = (f"{st.name} dim{st.dim} H{st.heads} depth{st.depth} B{st.batch} T{st.frames} "
                 f"V{st.views} {st.grid[0]}x{st.grid[1]}")
        for mode in modes:
            out.append(Case("train_step", "fwd+bwd+AdamW", shape, dtype, mode,
                            _step_fn(st, mode, device), flops=step_flops(st),
                            measure=lambda st=st, mode=mode: _measure(st, mode, device,
                                                                      warmup, steps)))
    return out

