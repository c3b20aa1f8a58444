"""Geo-RoPE of q and k: the Triton kernel against the eager reference and ``torch.compile``
of the reference, forward and backward, in the same groups.

Full shapes: B 8, S 3600 (3 views of 30 x 40 tokens), H 40, D 128, bfloat16. GB/s counts the
bytes of q and k read and written (backward: the incoming gradients read, the token gradients
written; "fwd+bwd", the forward with gradients and one ``autograd.grad``: both); geometry is a
few KiB and not counted. The kernel's target is the copy bandwidth of the same run. The
"triton" peer is the backend's function (``paiworld.kernels.geo_rope.op``), without
``paiworld.ops``'s validation; "fwd+bwd" also times the call through ``paiworld.ops``. The
"fwd+bwd, CUDA graph" variant (CUDA only) replays the round trip's launches from a CUDA graph:
a short call's plain timing is its host side where that is longer than its kernels (autograd's
engine and the launches), while a training step's host runs ahead of the GPU; this gives the
device time. (The backward alone is not graphed: its graph is built outside the timed call, on
another stream than the capture's, where autograd would run its kernels.)
"""
from __future__ import annotations

import functools

import torch

import paiworld
from benchmarks.harness import Case, dtype_name
from paiworld import ops, reference

__all__ = ["cases"]


def _compiled_reference():
    # The backward case replays one graph with retain_graph=True, which compiled graphs only
    # allow when their saved buffers are not donated to the backward.
    import torch._functorch.config as functorch_config

    functorch_config.donated_buffer = False
    return torch.compile(reference.geo_rope_qk)


def _inputs(B, V, L, H, D, dtype, device, packed):
    S = V * L
    if packed:
        qkv = torch.randn(B, S, 3, H, D, device=device, dtype=dtype)
        q, k = qkv[:, :, 0], qkv[:, :, 1]
    else:
        q = torch.randn(B, S, H, D, device=device, dtype=dtype)
        k = torch.randn(B, S, H, D, device=device, dtype=dtype)
    rays = torch.nn.functional.normalize(torch.randn(B, S, 3, device=device), dim=-1)
    pose = torch.randn(B, V, 12, device=device)
    ray_freqs, pose_freqs = paiworld.geo_rope_frequencies(D, device=device)
    return q, k, (rays, pose, ray_freqs, pose_freqs)


def _forward_fn(impl, q, k, geo, V, interleaved):
    def fn():
        with torch.no_grad():
            return impl(q, k, *geo, num_views=V, interleaved=interleaved)
    return fn


def _backward_fn(impl, q, k, geo, V, interleaved):
    """One backward pass through a graph built once (``retain_graph``): only the backward is
    timed, from incoming gradients ``(g_q, g_k)`` to ``(dq, dk)``."""
    q = q.detach().requires_grad_()
    k = k.detach().requires_grad_()
    q_rot, k_rot = impl(q, k, *geo, num_views=V, interleaved=interleaved)
    g_q, g_k = torch.randn_like(q_rot), torch.randn_like(k_rot)

    def fn():
        return torch.autograd.grad((q_rot, k_rot), (q, k), (g_q, g_k), retain_graph=True)
    return fn


def _round_trip_fn(impl, q, k, geo, V, interleaved):
    """The forward with gradients and one backward through autograd from contiguous incoming
    gradients, what a training step runs."""
    q = q.detach().requires_grad_()
    k = k.detach().requires_grad_()
    g_q, g_k = torch.randn_like(q), torch.randn_like(k)

    def fn():
        q_rot, k_rot = impl(q, k, *geo, num_views=V, interleaved=interleaved)
        return torch.autograd.grad((q_rot, k_rot), (q, k), (g_q, g_k))
    return fn


def cases(device: torch.device, quick: bool) -> list[Case]:
    if quick:
        B, V, L, H, D = 1, 3, 16, 2, 32
    else:
        B, V, L, H, D = 8, 3, 1200, 40, 128
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    peers = [("eager reference", reference.geo_rope_qk),
             ("torch.compile(reference)", _compiled_reference())]
    extra = []  # peers of the round trip only
    if device.type == "cuda":
        from paiworld.kernels.geo_rope.op import geo_rope_qk

        peers.insert(0, ("triton", geo_rope_qk))
        extra = [("ops.geo_rope_qk (triton)",
                  functools.partial(ops.geo_rope_qk, backend="triton"))]
    elif "cpp" in ops.available_backends("geo_rope_qk", device):
        peers.insert(0, ("cpp", functools.partial(ops.geo_rope_qk, backend="cpp")))
    S = V * L
    shape = f"B{B} S{S} H{H} D{D}"
    out = []
    # (label, timed function, interleaved, packed qkv, tensors moved, peers)
    variants = [("fwd", _forward_fn, True, False, 4, peers),
                ("bwd", _backward_fn, True, False, 4, peers),
                ("fwd+bwd", _round_trip_fn, True, False, 8, peers[:1] + extra + peers[1:])]
    if not quick:
        variants += [("fwd rotate-half", _forward_fn, False, False, 4, peers),
                     ("fwd qkv-slices", _forward_fn, True, True, 4, peers)]
    if device.type == "cuda":  # the device time of the same calls (module docstring)
        graphed = [p for p in peers if p[0] != "eager reference"]
        variants += [("fwd+bwd, CUDA graph", _round_trip_fn, True, False, 8, graphed)]
    for label, make, interleaved, packed, tensors, variant_peers in variants:
        q, k, geo = _inputs(B, V, L, H, D, dtype, device, packed)
        nbytes = float(tensors) * q.numel() * q.element_size()
        graph = label.endswith("CUDA graph")
        for name, impl in variant_peers:
            fn = make(impl, q, k, geo, V, interleaved)
            out.append(Case("geo_rope_qk", label, shape, dtype_name(dtype), name, fn,
                            bytes=nbytes, peak_memory=label.startswith("fwd") and not graph,
                            graph=graph))
    return out

