"""Sweep the tiles of the fused RMSNorm + rotary kernels on the GPU and print the table.

    python -m benchmarks.tune_qk_norm_rope
    TRITON_INTERPRET=1 python -m benchmarks.tune_qk_norm_rope --smoke

At the benchmark shape (bf16, B 8, S 3600 as 3 views, H 40, D 128, Geo-RoPE, interleaved)
every tile of ``CANDIDATES`` (tokens per program, heads per step, warps, the backward's
pipeline stages and register cap) runs the backward launcher alone, then the forward's:
median ms (``benchmarks.harness.time_ms``), GB/s for the bytes each moves (backward: q, k,
their gradients read, dq, dk written; forward: q, k read, outputs written) and the share of
the copy ceiling measured in the same run, and the largest difference of dq to the first
candidate's (a broken tile shows there). ``--smoke``
runs a tiny shape on the CPU interpreter to check the script itself. The winner goes into
``kernels/qk_norm_rope/tiles.py``.
"""
from __future__ import annotations

import argparse

import torch

from benchmarks import bench_geo_rope
from benchmarks.harness import measure_ceilings, time_ms
from paiworld.kernels.qk_norm_rope.launch import qk_norm_rope_backward, qk_norm_rope_forward
from paiworld.kernels.qk_norm_rope.tiles import QkNormRopeTiles, qk_norm_rope_tiles

# Tokens per program, heads per loop step, warps, the backward's pipeline stages and register
# cap: the default backward tile first, then its neighbours in tile and depth, then unpipelined
# tiles (the forward rows take those). Earlier sweeps (``benchmarks/results/sweep-*``) dropped
# 8 warps, 2 stages and 4 x 8 backward tiles, all slower. The cap of 80 is the lowest at which
# the 2 x 8 backward (interleaved Geo-RoPE) compiles for sm_90 without spills.
_T = QkNormRopeTiles
CANDIDATES = (_T(2, 4, stages=4), _T(2, 4, stages=3), _T(2, 4, stages=5), _T(4, 4, stages=4),
              _T(2, 8, stages=4), _T(2, 2, stages=4), _T(1, 4, stages=4), _T(8, 2, stages=4),
              _T(4, 2, stages=4), _T(2, 4, 2, stages=4), _T(2, 4, stages=4, max_registers=80),
              _T(2, 8, stages=3), _T(4, 4, stages=3), _T(8, 2, stages=3),
              _T(4, 8), _T(2, 8), _T(4, 4), _T(8, 4), _T(16, 2), _T(2, 4), _T(8, 2),
              _T(2, 8, max_registers=80))

def _inputs(B, V, L, H, D, dtype, device):
    """q, k and their incoming gradients, weights and the geometry of the Geo-RoPE benchmark."""
    q, k, (rays, pose, ray_freqs, pose_freqs) = bench_geo_rope._inputs(B, V, L, H, D, dtype,
                                                                       device, False)
    g_q, g_k = torch.randn_like(q), torch.randn_like(k)
    weights = [torch.randn(D, device=device) for _ in range(2)]
    return q, k, g_q, g_k, weights, (rays, pose, ray_freqs, pose_freqs, V)


def _row(kind, tiles, ms, nbytes, copy_gbps, diff="") -> str:
    gbps = nbytes / ms / 1e6
    cap = f" r{tiles.max_registers}" if tiles.max_registers else ""
    return (f"{kind} t{tiles.block_t:<2d} h{tiles.block_h:<2d} w{tiles.num_warps} "
            f"s{tiles.stages}{cap}: {ms:7.3f} ms "
            f"{gbps:6.0f} GB/s {gbps / copy_gbps:4.0%} of copy {diff}")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="a tiny shape on the CPU")
    args = parser.parse_args(argv)
    device = torch.device("cpu" if args.smoke else "cuda")
    dtype = torch.float32 if args.smoke else torch.bfloat16
    B, V, L, H, D = (1, 3, 4, 3, 32) if args.smoke else (8, 3, 1200, 40, 128)
    q, k, g_q, g_k, (w_q, w_k), geometry = _inputs(B, V, L, H, D, dtype, device)
    copy_gbps = measure_ceilings(device, quick=args.smoke)["copy_gbps"]
    lines = [f"B {B}, S {V * L}, H {H}, D {D}, {dtype}; copy {copy_gbps:.0f} GB/s; policy: "
             f"forward {qk_norm_rope_tiles(H, D, q.element_size(), False)}, "
             f"backward {qk_norm_rope_tiles(H, D, q.element_size(), True)}"]
    print(lines[-1], flush=True)
    token_bytes = q.numel() * q.element_size()
    first = None
    for tiles in CANDIDATES:
        def backward():
            return qk_norm_rope_backward(g_q, g_k, q, k, w_q, w_k, 1e-6, None, geometry, True,
                                         tiles)
        dq = backward()[0].float()
        first = dq if first is None else first
        diff = f"max |dq - first| {(dq - first).abs().max().item():.1e}"
        lines.append(_row("bwd", tiles, time_ms(backward, device), 6 * token_bytes,
                          copy_gbps, diff))
        print(lines[-1], flush=True)
    for tiles in (c for c in CANDIDATES if c.stages == 1 and c.max_registers is None):
        ms = time_ms(lambda: qk_norm_rope_forward(q, k, w_q, w_k, 1e-6, None, geometry, True,
                                                  tiles), device)
        lines.append(_row("fwd", tiles, ms, 4 * token_bytes, copy_gbps))
        print(lines[-1], flush=True)
    print("\n=== qk_norm_rope tile sweep ===")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
