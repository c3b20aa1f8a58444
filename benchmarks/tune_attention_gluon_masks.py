"""Time the Gluon attention kernels with group masks and GQA against the Triton kernels and
FlexAttention on an sm_90 GPU, and print the table.

    python -m benchmarks.tune_attention_gluon_masks [--only "frame chunks" ...]

At the shapes of ``benchmarks/bench_attention_masks.py`` (bf16, H 40 / H_kv 8, D 128; views:
B 8, 3 x 1200 tokens, each view attending to itself and the next; view halves: the same
tokens in 6 groups of 600 at half density; causal frames: B 1, 8 x 3600 tokens,
block-causal; frame chunks: the same tokens, 2 chunks of 4 frames at half density), the
launchers called directly (no autograd, no Geo-RoPE): the forward alone and the forward
followed by the backward from its out and lse, masked and full. Each
masked row gives its time over its own kernels' full time (the mask's density is the ideal)
and FlexAttention's time (compiled, the equivalent block mask, through autograd) over its own;
each Gluon row the largest difference of its outputs to the Triton kernels', relative to
their largest value (a broken kernel shows there); one more row per shape times the masked
forward+backward with the dK/dV kernel at 32 queries per step (no spills under a mask)
against the default 64. Not part of ``python -m benchmarks.run``: a hang of a new kernel
would stop the whole run. The routes in
``kernels/attention/gluon_route.py`` follow it.
"""
from __future__ import annotations

import argparse
import dataclasses

import torch

from benchmarks.bench_attention_masks import MASK_SHAPES, _flex
from benchmarks.harness import relative_difference, time_ms
from paiworld.kernels._target import target_of
from paiworld.kernels.attention import launch as triton_launch
from paiworld.kernels.attention.tiles import attention_tiles

H, H_KV, D = 40, 8, 128
# (name, B, G, L, allowed groups): the masks benchmark's shapes, causal frames by their table
SHAPES = tuple(shape[:5] for shape in MASK_SHAPES)


def _triton_runs(q, k, v, dout, scale, groups):
    """``(fwd, fwd_bwd)`` by the Triton kernels (explicit tiles: no Gluon route)."""
    tiles = attention_tiles(D, q.dtype, False, target_of(q.device))
    geometry = (None, None, None, None, 1, False)

    def fwd():
        return triton_launch.attention_forward(q, k, v, *geometry, scale, False, tiles,
                                               groups)[:2]

    def fwd_bwd():
        out, lse = fwd()
        return triton_launch.attention_backward(dout, None, q, k, v, out, lse, *geometry, scale,
                                                tiles, groups)
    return fwd, fwd_bwd


def _gluon_runs(q, k, v, dout, scale, groups, dkdv_block_m=None):
    """``(fwd, fwd_bwd)`` by the Gluon kernels, the dK/dV kernel at its default queries per
    step or ``dkdv_block_m``."""
    from paiworld.kernels.attention_gluon.backward_launch import gluon_attention_backward
    from paiworld.kernels.attention_gluon.backward_tiles import gluon_backward_tiles
    from paiworld.kernels.attention_gluon.launch import gluon_attention_forward

    tiles = gluon_backward_tiles(D, q.dtype, q.shape[1], reducible=False)  # masked: dQ kernel
    if dkdv_block_m is not None:
        tiles = dataclasses.replace(tiles, dkdv_block_m=dkdv_block_m)

    def fwd():
        return gluon_attention_forward(q, k, v, scale, groups=groups)

    def fwd_bwd():
        out, lse = fwd()
        return gluon_attention_backward(dout, q, k, v, out, lse, scale, groups=groups,
                                        tiles=tiles)
    return fwd, fwd_bwd


def _flex_runs(q, k, v, dout, L, allowed):
    """``(fwd, fwd_bwd)`` by FlexAttention with the block mask of ``allowed``."""
    run = _flex(L, allowed, q.shape[1], q.device)
    leaves = [x.detach().requires_grad_() for x in (q, k, v)]

    def fwd():
        with torch.no_grad():
            return run(q, k, v)

    def fwd_bwd():
        return torch.autograd.grad(run(*leaves), leaves, dout)
    return fwd, fwd_bwd


def _shape_rows(name, B, G, L, allowed):
    """Printed rows of one shape."""
    S = G * L
    q = torch.randn(B, S, H, D, device="cuda", dtype=torch.bfloat16)
    k, v = (torch.randn(B, S, H_KV, D, device="cuda", dtype=torch.bfloat16) for _ in range(2))
    dout = torch.randn_like(q)
    scale = D ** -0.5
    groups = (allowed.to(device="cuda", dtype=torch.int8)[None].contiguous(), L)
    times, notes = {}, {}
    for tag, mask in (("masked", groups), ("full", None)):
        runs = {"triton": _triton_runs(q, k, v, dout, scale, mask),
                "gluon": _gluon_runs(q, k, v, dout, scale, mask)}
        want = [fn() for fn in runs["triton"]]  # what the Gluon rows are compared with
        if mask is not None:
            runs["flex"] = _flex_runs(q, k, v, dout, L, allowed)
            # The masked dK/dV kernel at 32 queries per step (the default 64 spills a little).
            narrow = _gluon_runs(q, k, v, dout, scale, mask, dkdv_block_m=32)[1]
            narrow_diff = relative_difference(narrow(), want[1])
            narrow_ms = time_ms(narrow, q.device)
        for i, step in enumerate(("fwd", "fwd+bwd")):
            notes[(tag, step)] = relative_difference(runs["gluon"][i](), want[i])
            for peer, fns in runs.items():
                times[(peer, tag, step)] = time_ms(fns[i], q.device)
    density = float(allowed.float().mean())
    lines = []
    for step in ("fwd", "fwd+bwd"):
        flex = times[("flex", "masked", step)]
        lines.append(f"{name} B{B} S{S} {step} flex (masked) {flex:8.3f} ms")
        for peer in ("triton", "gluon"):
            ms, full = times[(peer, "masked", step)], times[(peer, "full", step)]
            diff = (f"; rel. diff to triton masked {notes[('masked', step)]:.1e}, full "
                    f"{notes[('full', step)]:.1e}" if peer == "gluon" else "")
            lines.append(f"{name} B{B} S{S} {step} {peer:6s} masked {ms:8.3f} ms, full "
                         f"{full:8.3f} ms, masked/full {ms / full:4.2f} (density "
                         f"{density:4.2f}), {flex / ms:4.2f}x flex{diff}")
    masked = times[("gluon", "masked", "fwd+bwd")]
    lines.append(f"{name} B{B} S{S} fwd+bwd gluon  masked, dK/dV 32 queries per step "
                 f"{narrow_ms:8.3f} ms ({narrow_ms / masked:4.2f}x the default); rel. diff to "
                 f"triton masked {narrow_diff:.1e}")
    print("\n".join(lines), flush=True)
    return lines


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    names = [shape[0] for shape in SHAPES]
    parser.add_argument("--only", nargs="+", choices=names, default=names, metavar="SHAPE",
                        help=f"shapes to time, of {', '.join(map(repr, names))} (default: all)")
    only = parser.parse_args(argv).only
    lines = [torch.cuda.get_device_name()]
    for name, B, G, L, allowed in (shape for shape in SHAPES if shape[0] in only):
        lines += _shape_rows(name, B, G, L, allowed)
    print("\n=== Gluon attention with masks and GQA ===")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
