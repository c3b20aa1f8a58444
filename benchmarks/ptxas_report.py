"""Registers, spills and shared memory of the Triton kernels compiled for sm_90 (Hopper), on a
machine without a GPU.

    python -m benchmarks.ptxas_report relation_loss attention    # targets, all by default
    python -m benchmarks.ptxas_report relation_loss_edges        # the other tile paths
    python -m benchmarks.ptxas_report attention --head-dims 256
    python -m benchmarks.ptxas_report attention_masked --head-dims 128   # group mask + GQA
    python -m benchmarks.ptxas_report rope                        # the angle RoPE
    python -m benchmarks.ptxas_report qk_norm_rope                # fused RMSNorm + RoPE
    python -m benchmarks.ptxas_report attention_gluon    # the Gluon forward (sm_90), + Geo-RoPE

Each target runs the launchers at a benchmark shape on CPU tensors with a stand-in Triton
driver: every launch compiles for sm_90 and returns without running (no kernel executes,
outputs stay unwritten), and ``ptxas -v`` reports each compiled kernel's registers per thread,
spill bytes and whether it serialised the kernel's wgmma (``serial 1``: each waits for the one
before); shared memory is what Triton's allocator gave the kernel (a block may use 227 KiB on
sm_90). The Gluon forward's lines also count its SASS's byte permutes (``prmt``: without
Geo-RoPE none, its P operand packed in place). The tiles are the policies' for a GPU target of
132 multiprocessors: relation loss at the benchmark shapes (``relation_loss_tiles``),
attention every candidate of ``attention_tiles`` at each head dim of ``--head-dims``, with and
without Geo-RoPE. A config that spills, serialises or does not fit shows here before it costs
device time (the exit status is 1 when a kernel does not fit); whether a spill costs speed is
for the GPU to say.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import re
import subprocess
import tempfile

import torch
from triton import knobs
from triton.backends.compiler import GPUTarget
from triton.runtime import driver
from triton.runtime.jit import JITFunction

from paiworld.geometry import geo_rope_frequencies
from paiworld.kernels import _launch
from paiworld.kernels._target import Target
from paiworld.kernels.attention import launch as attention_launch
from paiworld.kernels.attention.tiles import attention_tiles
from paiworld.kernels.relation_loss.launch import relation_loss_forward
from paiworld.kernels.relation_loss.tiles import relation_loss_tiles

_TARGET = GPUTarget("cuda", 90, 32)
_SMEM_LIMIT = 227 * 1024
# An sm_90 card as the tile policies see it (132 multiprocessors: an H100 SXM).
_GPU = Target(gpu=True, tma=True, multiprocessors=132)
_KINDS = ("fwd_tma", "fwd", "dkdv", "dq")  # the fields of AttentionTiles with candidates


class _CompileOnlyDriver:
    """What ``JITFunction.run`` asks of the active driver, for a GPU that is not there."""

    def get_current_target(self):
        return _TARGET

    def get_current_device(self):
        return 0

    def get_current_stream(self, device=None):
        return 0


@contextlib.contextmanager
def compile_only(compiled: list):
    """Launches inside compile for sm_90 and append ``(kernel name, options, compiled)``; every
    launch goes through Triton's JIT (a launch cache's replay would run the compiled kernel)."""
    run = JITFunction.run

    def compile_run(self, *args, grid, warmup, **kwargs):
        kernel = run(self, *args, grid=grid, warmup=True, **kwargs)
        options = {k: kwargs[k] for k in ("BLOCK_M", "BLOCK_N", "BLOCK_K", "BLOCK_O", "BLOCK_A",
                                          "SPLIT", "num_warps", "num_stages") if k in kwargs}
        compiled.append((self.fn.__name__, options, kernel))
        return kernel

    active = driver._active  # None on a machine without a GPU driver
    driver.set_active(_CompileOnlyDriver())
    JITFunction.run = compile_run
    try:
        with _launch.jit_launches_only():
            yield
    finally:
        JITFunction.run = run
        driver._active = active


def ptxas_path() -> str:
    """The ptxas Triton compiles with (its bundled one unless ``TRITON_PTXAS_PATH`` names
    another): the PTX it emits has that ptxas's ISA version, which an older ptxas rejects."""
    return knobs.nvidia.ptxas.path


def _run_on_file(cmd: list[str], name: str, data: str | bytes) -> subprocess.CompletedProcess:
    """``cmd`` run on ``data`` written to a temporary file ``name`` (its path appended last),
    output as text; a RuntimeError naming the tool when it fails."""
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, name)
        with open(path, "wb" if isinstance(data, bytes) else "w") as f:
            f.write(data)
        run = subprocess.run([*cmd, path], capture_output=True, text=True)
    if run.returncode != 0:
        raise RuntimeError(f"{cmd[0]} failed ({run.returncode}): {run.stderr.strip()}")
    return run


def ptxas_log(ptx: str) -> str:
    """``ptxas -v``'s report (its stderr) on a PTX kernel, for the target the PTX names."""
    arch = re.search(r"\.target\s+(\w+)", ptx).group(1)
    return _run_on_file([ptxas_path(), "-v", f"--gpu-name={arch}", "-o", os.devnull],
                        "kernel.ptx", ptx).stderr


def log_usage(log: str) -> tuple[int, int]:
    """``(registers per thread, spill store bytes)`` from a ``ptxas_log`` report."""
    regs = int(re.search(r"Used (\d+) registers", log).group(1))
    spills = int(re.search(r"(\d+) bytes spill stores", log).group(1))
    return regs, spills


def serialised_wgmma(log: str) -> bool:
    """Whether a ``ptxas_log`` report says ptxas serialised (or waited on) the kernel's wgmma
    (warnings C7510, C7517, and every notice that names them serialized, such as C7513)."""
    return "C7517" in log or "C7510" in log or "serialized" in log


def ptxas_usage(ptx: str) -> tuple[int, int]:
    """``(registers per thread, spill store bytes)`` of a PTX kernel from ``ptxas -v``."""
    return log_usage(ptxas_log(ptx))


def sass_count(cubin: bytes, opcode: str) -> int:
    """How many instructions of ``opcode`` (e.g. ``PRMT``, a byte permute) a compiled kernel's
    SASS holds, from Triton's ``nvdisasm``."""
    sass = _run_on_file([knobs.nvidia.nvdisasm.path, "-c"], "kernel.cubin", cubin).stdout
    return len(re.findall(rf"\s{re.escape(opcode)}[\s.]", sass))


def report(label: str, compiled: list, permutes: bool = False) -> int:
    """Print one line per compiled kernel (registers, spills, shared memory, whether ptxas
    serialised its wgmma, and with ``permutes`` its SASS's byte permutes); return how many need
    more shared memory than a block may have."""
    over = 0
    for name, options, kernel in compiled:
        log = ptxas_log(kernel.asm["ptx"])
        regs, spills = log_usage(log)
        smem = kernel.metadata.shared
        flag = "  OVER 227 KiB" if smem > _SMEM_LIMIT else ""
        over += smem > _SMEM_LIMIT
        meta = " ".join(f"{k}={v}" for k, v in options.items())
        extra = f"  prmt {sass_count(kernel.asm['cubin'], 'PRMT')}" if permutes else ""
        print(f"{label:28s} {name:26s} {meta:58s} regs {regs:3d}  spill {spills:5d} B  "
              f"smem {smem / 1024:6.1f} KiB  serial {int(serialised_wgmma(log))}{extra}{flag}",
              flush=True)
    return over


# (label, G, M, C1, C2, K, dtype)
RELATION_BENCH_SHAPES = (
    ("temporal G1 M28800 K512", 1, 28800, 1024, 1024, 512, torch.bfloat16),
    ("spatial G8 M3600 K256", 8, 3600, 1024, 1024, 256, torch.bfloat16),
)
# The tile paths the benchmark shapes do not take: a few slots (a tl.dot reduction under 16
# does not compile), h in a buffer of its own (K > C1), h streamed in anchor blocks (K past the
# resident limit), for each feature dtype; compensated anchor-share sums (long fp32 rows).
RELATION_EDGE_SHAPES = (
    ("K1 fp16", 1, 111, 40, 96, 1, torch.float16),
    ("K7 fp32", 3, 111, 80, 48, 7, torch.float32),
    ("K20 > C1 bf16", 2, 50, 16, 24, 20, torch.bfloat16),
    ("K300 streamed fp32", 1, 1111, 256, 384, 300, torch.float32),
    ("K1500 streamed bf16", 1, 4099, 256, 128, 1500, torch.bfloat16),
    ("M8192 compensated fp32", 1, 8192, 256, 128, 16, torch.float32),
)


def relation_loss_report(shapes=RELATION_BENCH_SHAPES) -> int:
    """The four relation-loss kernels with the GPU tiles of ``_config`` / ``_row_tiles`` at
    each of ``shapes`` (a launch that does not compile raises); returns the count of kernels
    over the shared-memory limit."""
    over = 0
    for label, G, M, C1, C2, K, dtype in shapes:
        f_model = torch.randn(G, M, C1).to(dtype)
        f_teacher = torch.randn(G, M, C2).to(dtype)
        anchors = torch.randint(0, M, (G, K))
        tiles = relation_loss_tiles(G, M, C1, K, dtype, dtype, _GPU)
        compiled = []
        with compile_only(compiled):
            relation_loss_forward(f_model, f_teacher, anchors, 1.0, True, tiles)
        over += report(label, compiled)
    return over


def _attention_inputs(S, H, D, V):
    q, k, v = (torch.randn(1, S, H, D, dtype=torch.bfloat16) for _ in range(3))
    rays = torch.nn.functional.normalize(torch.randn(1, S, 3), dim=-1)
    pose = torch.randn(1, V, 12)
    return q, k, v, (rays, pose, *geo_rope_frequencies(D))


def _one_kernel_tiles(tiles, kind: str, candidate: tuple):
    """``tiles`` launching ``candidate`` for ``kind`` and the first candidate elsewhere (each
    compiled once), on the forward path ``kind`` names."""
    firsts = {k: getattr(tiles, k)[:1] for k in _KINDS if getattr(tiles, k)}
    return dataclasses.replace(tiles, **{**firsts, kind: (candidate,)},
                               tma=kind == "fwd_tma")


def attention_report(head_dims, masked: bool = False) -> int:
    """Every candidate tile of the four attention kernels, bf16, S 3600 (3 views); with
    ``masked`` a per-view group mask and GQA (8 kv heads for 40); returns the count of
    kernels over the shared-memory limit."""
    S, H, V = 3600, 40, 3
    over = 0
    groups = (torch.ones(1, V, V, dtype=torch.int8), S // V) if masked else None
    for D in head_dims:
        q, k, v, geometry = _attention_inputs(S, H, D, V)
        if masked:
            k, v = k[:, :, :8], v[:, :, :8]
        for kind in _KINDS:
            for rope in ((False,) if kind == "fwd_tma" else (False, True)):
                geo = geometry if rope else (None,) * 4
                tiles = attention_tiles(D, q.dtype, rope, _GPU)
                for candidate in getattr(tiles, kind):
                    one = _one_kernel_tiles(tiles, kind, candidate)
                    compiled = []
                    with compile_only(compiled):
                        if kind.startswith("fwd"):
                            attention_launch.attention_forward(q, k, v, *geo, V, True,
                                                               D ** -0.5, rope, one, groups)
                        else:
                            attention_launch.attention_backward(
                                q, None, q, k, v, q, torch.zeros(1, H, S), *geo, V, True,
                                D ** -0.5, one, groups)
                    name = attention_launch._KERNELS[kind].fn.__name__
                    mine = [c for c in compiled if c[0] == name]
                    label = (f"{kind} D{D}{' Geo-RoPE' if rope else ''}"
                             f"{' mask GQA' if masked else ''}")
                    over += report(label, mine)
    return over


def rope_report() -> int:
    """The angle-RoPE kernel at the benchmark shape (B 8, S 3600, H 40, D 128), forward and
    inverse, q and k, both layouts, full and half rotary width, bf16 and float32."""
    from paiworld.kernels.rope.launch import rope_forward

    B, S, H, D = 8, 3600, 40, 128
    over = 0
    for dtype in (torch.bfloat16, torch.float32):
        q = torch.empty(B, S, H, D, dtype=dtype)
        for R in (D, D // 2):
            angles = torch.empty(1, S, R // 2).expand(B, -1, -1)
            for interleaved in (True, False):
                for inverse in (False, True):
                    compiled = []
                    with compile_only(compiled):
                        rope_forward(q, q, angles, R, interleaved, inverse)
                    label = (f"rope {str(dtype)[6:]} R{R} {'il' if interleaved else 'half'}"
                             f"{' inv' if inverse else ''}")
                    over += report(label, compiled)
    return over


def qk_norm_rope_report() -> int:
    """The fused RMSNorm + rotary kernels at the benchmark shape (B 8, S 3600, H 40, D 128),
    forward and backward, angles and Geo-RoPE geometry, both layouts, bf16; and the backward
    with each register-capped tile the tune tool tries."""
    from paiworld.kernels.qk_norm_rope.launch import qk_norm_rope_backward, qk_norm_rope_forward

    B, S, H, D, V = 8, 3600, 40, 128, 3
    q = torch.empty(B, S, H, D, dtype=torch.bfloat16)
    w = torch.empty(D)
    rotations = {"angles": (torch.empty(1, S, D // 2).expand(B, -1, -1), None),
                 "geo": (None, (torch.empty(B, S, 3), torch.empty(B, V, 12),
                                *geo_rope_frequencies(D), V))}
    over = 0
    for name, (angles, geometry) in rotations.items():
        for interleaved in (True, False):
            compiled = []
            with compile_only(compiled):
                qk_norm_rope_forward(q, q, w, w, 1e-6, angles, geometry, interleaved)
                qk_norm_rope_backward(q, q, q, q, w, w, 1e-6, angles, geometry, interleaved)
            over += report(f"qk_norm_rope {name} {'il' if interleaved else 'half'}", compiled)
    # The register-capped candidates of the tune tool.
    from benchmarks.tune_qk_norm_rope import CANDIDATES

    for tiles in (c for c in CANDIDATES if c.max_registers is not None):
        compiled = []
        with compile_only(compiled):
            qk_norm_rope_backward(q, q, q, q, w, w, 1e-6, *rotations["geo"], True, tiles)
        over += report(f"qk_norm_rope geo il {tiles.block_t}x{tiles.block_h} s{tiles.stages}, "
                       f"{tiles.max_registers} regs", compiled)
    return over


def compile_gluon_attention(D: int, dtype: torch.dtype, S: int, tiles, rope: str = "",
                            save_rotated: bool = False) -> list:
    """``[(kernel name, options, compiled)]`` of the Gluon attention forward with ``tiles`` at
    B 1, H 2 and ``S`` tokens (its kernels compile through the same stand-in driver): plain
    attention, or with ``rope`` "il" or "half" Geo-RoPE of that pair layout over 3 views (Q in
    the kernel, K by the Geo-RoPE kernel, whose compile is left out), storing the rotated q
    with ``save_rotated``."""
    from paiworld.kernels.attention_gluon.launch import gluon_attention_forward

    q = torch.empty(1, S, 2, D, dtype=dtype)
    geometry = None
    if rope:
        V = 3
        geometry = (torch.empty(1, S, 3), torch.empty(1, V, 12), *geo_rope_frequencies(D), V,
                    rope == "il")
    compiled = []
    with compile_only(compiled):
        gluon_attention_forward(q, q, q, D ** -0.5, tiles, geometry, save_rotated)
    return [c for c in compiled if c[0].startswith("attention_fwd_")]


# (label suffix, rope layout, save_rotated, persistent) of the Gluon forward's variants.
GLUON_VARIANTS = (("", "", False, False), (" rope il", "il", False, False),
                  (" rope half", "half", False, False), (" rope il q_rot", "il", True, False),
                  (" persistent", "", False, True), (" persistent rope il", "il", False, True))


def attention_gluon_report(head_dims) -> int:
    """The Gluon forward (warp-specialised) with its default tiles at S 3600, bf16, each head dim
    of ``head_dims`` the kernel takes (64, 128): plain, with Geo-RoPE of Q in either pair
    layout, storing the rotated q, and the persistent kernel plain and with Geo-RoPE; returns
    the count of kernels over the shared-memory limit."""
    from paiworld.kernels.attention_gluon.tiles import gluon_attention_tiles

    over = 0
    for D in (d for d in head_dims if d in (64, 128)):
        tiles = gluon_attention_tiles(D, torch.bfloat16, 3600)
        meta = {"BLOCK_M": tiles.block_m, "BLOCK_N": tiles.block_n,
                "num_warps": tiles.num_warps, "num_stages": tiles.stages}
        for suffix, rope, save_rotated, persistent in GLUON_VARIANTS:
            compiled = compile_gluon_attention(
                D, torch.bfloat16, 3600, dataclasses.replace(tiles, persistent=persistent), rope,
                save_rotated)
            over += report(f"gluon ws D{D}{suffix}", [(n, meta, c) for n, _, c in compiled],
                           permutes=True)
    return over


TARGETS = ("relation_loss", "relation_loss_edges", "attention", "attention_masked", "rope",
           "qk_norm_rope", "attention_gluon")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    # No ``choices=``: Python 3.11's argparse checks an empty ``nargs="*"`` list against them
    # and rejects it, so the names are checked here.
    parser.add_argument("targets", nargs="*", metavar="TARGET",
                        help=f"any of {', '.join(TARGETS)} (default: all)")
    parser.add_argument("--head-dims", nargs="*", type=int, default=[128, 64, 256],
                        help="attention head dims (default: 128 64 256)")
    args = parser.parse_args()
    unknown = sorted(set(args.targets) - set(TARGETS))
    if unknown:
        parser.error(f"unknown target(s) {', '.join(unknown)}; choose from {', '.join(TARGETS)}")
    targets = args.targets or TARGETS
    over = 0
    if "relation_loss" in targets:
        over += relation_loss_report()
    if "relation_loss_edges" in targets:
        over += relation_loss_report(RELATION_EDGE_SHAPES)
    if "attention" in targets:
        over += attention_report(args.head_dims)
    if "attention_masked" in targets:
        over += attention_report(args.head_dims, masked=True)
    if "rope" in targets:
        over += rope_report()
    if "qk_norm_rope" in targets:
        over += qk_norm_rope_report()
    if "attention_gluon" in targets:
        over += attention_gluon_report(args.head_dims)
    return 1 if over else 0


if __name__ == "__main__":
    raise SystemExit(main())
