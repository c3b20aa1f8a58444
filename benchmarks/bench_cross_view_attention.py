"""Cross-view attention with Geo-RoPE: the fused Triton kernels against SDPA, FlexAttention
and the unfused pipelines, forward and forward+backward.

Full shapes, bf16: B 8, H 40, S 3600 (3 views of 30 x 40 tokens), D 128 and B 16, H 16,
S 3072 (3 views of 32 x 32), D 64, with every peer; and the other head dims the kernels are
tuned for, at S 3600 with fewer peers (SDPA cuDNN and flash, the Triton paths, the compiled
unfused pipeline): B 4, H 16, D 256 and B 8, H 40, D 32. FLOPs: ``4 B H S^2 D`` forward, 2.5x
that for the backward (forward+backward 3.5x). Tokens are ``(B, S, H, D)`` for every peer;
SDPA and FlexAttention get the ``(B, H, S, D)`` views of the same tensors (no copies), as a
user of this layout would call them. Peers without Geo-RoPE (SDPA backends, FlexAttention,
Triton plain) are the ceiling the fused kernel is measured against; the ``+ Geo-RoPE`` rows
compute the op. On a compute capability 9.0 GPU the D 128 and D 64 shapes (and the quick one)
also time the Gluon kernels through their launchers (``kernels/attention_gluon``; no autograd):
the forward on the tokens as given ("gluon (no rope)", next to SDPA cuDNN's) and with
Geo-RoPE ("gluon + Geo-RoPE": k by the Geo-RoPE kernel, q in the attention kernel), both with
the default tiles and with the other kernel ("gluon persistent ...", a program per
multiprocessor, where the default is a program per tile, and the reverse), and the
forward then the backward, with q and k rotated by the Geo-RoPE kernel first or q rotated in
the forward kernel, which stores it for the backward, and dq and dk turned back by the Geo-RoPE
kernel after the backward or by the backward itself ("... turned back in the backward": as the
dQ sum is cast, dk in the dK/dV epilogue or, where its tiles leave no room for the angles, by
a pass over dk): the routes the Triton backend can take there. They are left out (and Gluon is
not imported) on any other device.
"""
from __future__ import annotations

import dataclasses
import importlib.util

import torch
import torch.nn.functional as F

import paiworld
from benchmarks.harness import Case, compiled_flex_attention, dtype_name
from paiworld import ops, reference


def _sdpa(backend):
    from torch.nn.attention import SDPBackend, sdpa_kernel

    chosen = getattr(SDPBackend, backend)

    def run(q, k, v):
        with sdpa_kernel([chosen]):
            return F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2),
                                                  v.transpose(1, 2)).transpose(1, 2)

    return run


def _flex():
    compiled = compiled_flex_attention()

    def run(q, k, v):
        return compiled(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)).transpose(1, 2)

    return run


def _peers(device: torch.device, V: int, geometry):
    """``{name: fn(q, k, v) -> out}``: every peer that runs on ``device``."""
    rays, pose, rf, pf = geometry
    geo = dict(rays=rays, pose=pose, ray_freqs=rf, pose_freqs=pf)

    def rope_then(attention, rope=reference.geo_rope_qk):
        def run(q, k, v):
            qr, kr = rope(q, k, rays, pose, rf, pf, num_views=V)
            return attention(qr, kr, v)

        return run

    if device.type != "cuda":
        def sdpa(q, k, v):
            return F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2),
                                                  v.transpose(1, 2)).transpose(1, 2)

        peers = {
            "sdpa (no rope)": sdpa,
            "eager ref Geo-RoPE + sdpa": rope_then(sdpa),
            "eager reference": lambda q, k, v: reference.cross_view_attention(
                q, k, v, num_views=V, **geo),
        }
        if "cpp" in ops.available_backends("cross_view_attention", device):
            peers["cpp + Geo-RoPE"] = lambda q, k, v: ops.cross_view_attention(
                q, k, v, num_views=V, backend="cpp", **geo)
        return peers
    cudnn = _sdpa("CUDNN_ATTENTION")
    return {
        "sdpa cudnn (no rope)": cudnn,
        "sdpa flash (no rope)": _sdpa("FLASH_ATTENTION"),
        "sdpa efficient (no rope)": _sdpa("EFFICIENT_ATTENTION"),
        "flex_attention compiled (no rope)": _flex(),
        "triton plain (no rope)": lambda q, k, v: ops.cross_view_attention(
            q, k, v, num_views=V, backend="triton"),
        "triton fused + Geo-RoPE": lambda q, k, v: ops.cross_view_attention(
            q, k, v, num_views=V, backend="triton", **geo),
        "auto + Geo-RoPE": lambda q, k, v: ops.cross_view_attention(
            q, k, v, num_views=V, backend="auto", **geo),
        "eager ref Geo-RoPE + sdpa cudnn": rope_then(cudnn),
        "compiled ref Geo-RoPE + sdpa cudnn": rope_then(
            cudnn, torch.compile(reference.geo_rope_qk, dynamic=False)),
    }


def _gluon_peers(q: torch.Tensor, V: int, geometry):
    """``({name: fn(q, k, v) -> out}, {name: fn(q, k, v, dout) -> (dq, dk, dv)})``: the Gluon
    forward, and its forward then backward, where ``supported(q)`` holds (a compute
    capability 9.0 GPU; imported only there), else nothing."""
    if q.device.type != "cuda" or torch.cuda.get_device_capability(q.device) != (9, 0):
        return {}, {}
    from paiworld.kernels.attention_gluon.backward_launch import gluon_attention_backward
    from paiworld.kernels.attention_gluon.launch import gluon_attention_forward, supported
    from paiworld.kernels.attention_gluon.tiles import gluon_attention_tiles
    from paiworld.kernels.geo_rope.launch import geo_rope_forward

    if not supported(q):
        return {}, {}
    scale = q.shape[-1] ** -0.5
    geo = (*geometry, V, True)
    default = gluon_attention_tiles(q.shape[-1], q.dtype, q.shape[1])
    other = dataclasses.replace(default, persistent=not default.persistent)
    other_name = "gluon persistent" if other.persistent else "gluon, a program per tile,"

    def backward_then_pass(dout, q_rot, k_rot, v, out, lse):
        dq, dk, dv = gluon_attention_backward(dout, q_rot, k_rot, v, out, lse, scale)
        geo_rope_forward(dq, dk, *geo, True, in_place=True)
        return dq, dk, dv

    def backward_turning_back(dout, q_rot, k_rot, v, out, lse):
        return gluon_attention_backward(dout, q_rot, k_rot, v, out, lse, scale, geometry=geo)

    def rotation_pass(backward):
        def run(q, k, v, dout):
            q_rot, k_rot = geo_rope_forward(q, k, *geo, False)
            return backward(dout, q_rot, k_rot, v,
                            *gluon_attention_forward(q_rot, k_rot, v, scale))
        return run

    def rotated_in_kernel(backward):
        def run(q, k, v, dout):
            out, lse, q_rot, k_rot = gluon_attention_forward(q, k, v, scale, geometry=geo,
                                                             save_rotated=True)
            return backward(dout, q_rot, k_rot, v, out, lse)
        return run

    turned_back = ", dq and dk turned back in the backward"

    return {
        "gluon (no rope)": lambda q, k, v: gluon_attention_forward(q, k, v, scale)[0],
        "gluon + Geo-RoPE": lambda q, k, v: gluon_attention_forward(q, k, v, scale,
                                                                    geometry=geo)[0],
        f"{other_name} (no rope)": lambda q, k, v: gluon_attention_forward(
            q, k, v, scale, other)[0],
        f"{other_name} + Geo-RoPE": lambda q, k, v: gluon_attention_forward(
            q, k, v, scale, other, geometry=geo)[0],
    }, {
        "gluon fwd+bwd, Geo-RoPE kernel on q and k": rotation_pass(backward_then_pass),
        "gluon fwd+bwd, q rotated in kernel and saved": rotated_in_kernel(backward_then_pass),
        "gluon fwd+bwd, Geo-RoPE kernel on q and k" + turned_back:
            rotation_pass(backward_turning_back),
        "gluon fwd+bwd, q rotated in kernel and saved" + turned_back:
            rotated_in_kernel(backward_turning_back),
    }


# The peers timed at the extra head dims: SDPA, the Triton paths and the compiled pipeline.
_HEAD_DIM_PEERS = ("sdpa cudnn (no rope)", "sdpa flash (no rope)", "triton plain (no rope)",
                   "triton fused + Geo-RoPE", "auto + Geo-RoPE",
                   "compiled ref Geo-RoPE + sdpa cudnn")


def _shape_cases(device, B, V, L, H, D, dtype, peers=None):
    S = V * L
    q, k, v = (torch.randn(B, S, H, D, device=device, dtype=dtype, requires_grad=True)
               for _ in range(3))
    dout = torch.randn(B, S, H, D, device=device, dtype=dtype)
    rays = F.normalize(torch.randn(B, S, 3, device=device), dim=-1)
    pose = torch.randn(B, V, 12, device=device)
    rf, pf = paiworld.geo_rope_frequencies(D, device=device)
    flops = 4.0 * B * H * S * S * D
    shape = f"B{B} H{H} S{S} D{D}"
    cases = []
    for name, fn in _peers(device, V, (rays, pose, rf, pf)).items():
        if peers is not None and name not in peers:
            continue
        def fwd(fn=fn):
            with torch.no_grad():
                return fn(q, k, v)

        def fwd_bwd(fn=fn):
            return torch.autograd.grad(fn(q, k, v), (q, k, v), dout)

        cases.append(Case("cross_view_attention", "fwd", shape, dtype_name(dtype), name, fwd,
                          flops=flops))
        cases.append(Case("cross_view_attention", "fwd+bwd", shape, dtype_name(dtype), name,
                          fwd_bwd, flops=3.5 * flops, peak_memory=True))
    forward, training = _gluon_peers(q, V, (rays, pose, rf, pf)) if peers is None else ({}, {})
    for name, fn in forward.items():
        def fwd(fn=fn):
            with torch.no_grad():
                return fn(q, k, v)

        cases.append(Case("cross_view_attention", "fwd", shape, dtype_name(dtype), name, fwd,
                          flops=flops))
    for name, fn in training.items():
        def fwd_bwd(fn=fn):
            with torch.no_grad():
                return fn(q, k, v, dout)

        cases.append(Case("cross_view_attention", "fwd+bwd", shape, dtype_name(dtype), name,
                          fwd_bwd, flops=3.5 * flops, peak_memory=True))
    cases.sort(key=lambda c: c.group)
    return cases


def cases(device: torch.device, quick: bool) -> list[Case]:
    if device.type == "cuda" and importlib.util.find_spec("triton") is None:
        return []
    if quick:
        dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
        return _shape_cases(device, 1, 3, 64, 2, 64, dtype)
    return (_shape_cases(device, 8, 3, 1200, 40, 128, torch.bfloat16)
            + _shape_cases(device, 16, 3, 1024, 16, 64, torch.bfloat16)
            + _shape_cases(device, 4, 3, 1200, 16, 256, torch.bfloat16, _HEAD_DIM_PEERS)
            + _shape_cases(device, 8, 3, 1200, 40, 32, torch.bfloat16, _HEAD_DIM_PEERS))
