"""The pure-PyTorch references of every op, forward and forward+backward.

They define the math rather than aim for speed; their rows are the baseline the kernels'
own benchmark modules compare against at the full shapes.
"""
from __future__ import annotations

import torch

import paiworld
from benchmarks.harness import Case, dtype_name
from paiworld import reference


def _attention_flops(B, S, H, D):
    return 4.0 * B * H * S * S * D


def cases(device: torch.device, quick: bool) -> list[Case]:
    B, V, L, H, D = (1, 3, 64, 4, 64) if quick else (2, 3, 400, 8, 64)
    S = V * L
    dtype = torch.float32 if device.type == "cpu" else torch.bfloat16
    q, k, v = (torch.randn(B, S, H, D, device=device, dtype=dtype, requires_grad=True)
               for _ in range(3))
    rays = torch.nn.functional.normalize(torch.randn(B, S, 3, device=device), dim=-1)
    pose = torch.randn(B, V, 12, device=device)
    rf, pf = paiworld.geo_rope_frequencies(D, device=device)
    rope_bytes = 4.0 * q.numel() * q.element_size()

    def rope_fwd():
        with torch.no_grad():
            reference.geo_rope_qk(q, k, rays, pose, rf, pf, num_views=V)

    def rope_fwd_bwd():
        qr, kr = reference.geo_rope_qk(q, k, rays, pose, rf, pf, num_views=V)
        torch.autograd.backward((qr, kr), (torch.ones_like(qr), torch.ones_like(kr)))

    def attn_fwd():
        with torch.no_grad():
            reference.cross_view_attention(q, k, v, num_views=V, rays=rays, pose=pose,
                                           ray_freqs=rf, pose_freqs=pf)

    def attn_fwd_bwd():
        out = reference.cross_view_attention(q, k, v, num_views=V, rays=rays, pose=pose,
                                             ray_freqs=rf, pose_freqs=pf)
        out.backward(torch.ones_like(out))

    G, M, C, K = (1, 1024, 128, 64) if quick else (1, 8192, 512, 256)
    fm = torch.randn(G, M, C, device=device, dtype=dtype, requires_grad=True)
    ft = torch.randn(G, M, C, device=device, dtype=dtype)
    anchors = torch.randint(0, M, (G, K), device=device)

    def rel_fwd_bwd():
        reference.relation_loss(fm, ft, anchors).backward()

    shape = f"B{B} S{S} H{H} D{D}"
    dt = dtype_name(dtype)
    flops = _attention_flops(B, S, H, D)
    return [
        Case("reference geo_rope_qk", "fwd", shape, dt, "eager reference", rope_fwd,
             bytes=rope_bytes),
        Case("reference geo_rope_qk", "fwd+bwd", shape, dt, "eager reference", rope_fwd_bwd,
             bytes=2 * rope_bytes),
        Case("reference attention", "fwd", shape, dt, "eager reference", attn_fwd, flops=flops),
        Case("reference attention", "fwd+bwd", shape, dt, "eager reference", attn_fwd_bwd,
             flops=3.5 * flops),
        Case("reference relation_loss", "fwd+bwd", f"G{G} M{M} C{C} K{K}", dt,
             "eager reference", rel_fwd_bwd, flops=3 * 2.0 * G * M * K * 2 * C),
    ]
