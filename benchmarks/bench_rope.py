"""Rotary embedding of q and k from precomputed angles (``ops.rope_qk``): the Triton kernel
(on CPU the C++ one) against the eager reference and ``torch.compile`` of the reference,
forward and forward + backward, in the same groups.

Full shapes: B 8, S 3600, H 40, D 128, bfloat16, the angles of a 3D RoPE shared by the batch
``(1, S, 64)`` float32, both pair layouts. GB/s counts q and k read and written, and for
forward + backward also the incoming gradients read and the token gradients written (twice
the forward's bytes); the angles are a small fraction of that and not counted. The kernel's
target is the copy bandwidth of the same run.
"""
from __future__ import annotations

import functools

import torch

from benchmarks.harness import Case, dtype_name
from paiworld import ops, reference

__all__ = ["cases"]


def _fwd(impl, q, k, angles, interleaved):
    def fn():
        with torch.no_grad():
            return impl(q, k, angles, interleaved=interleaved)
    return fn


def _fwd_bwd(impl, q, k, angles, interleaved):
    q, k = q.detach().requires_grad_(), k.detach().requires_grad_()
    g_q, g_k = torch.randn_like(q), torch.randn_like(k)

    def fn():
        out = impl(q, k, angles, interleaved=interleaved)
        return torch.autograd.grad(out, (q, k), (g_q, g_k))
    return fn


def _reference(q, k, angles, interleaved):
    return reference.rope_qk(q, k, angles.expand(q.shape[0], -1, -1), interleaved=interleaved)


def cases(device: torch.device, quick: bool) -> list[Case]:
    B, S, H, D = (1, 48, 2, 32) if quick else (8, 3600, 40, 128)
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    own = "triton" if device.type == "cuda" else "cpp"
    peers = [("eager reference", _reference),
             ("torch.compile(reference)", torch.compile(_reference))]
    if own in ops.available_backends("rope_qk", device):
        peers.insert(0, (own, functools.partial(ops.rope_qk, backend=own)))
    q = torch.randn(B, S, H, D, device=device, dtype=dtype)
    k = torch.randn(B, S, H, D, device=device, dtype=dtype)
    angles = torch.randn(1, S, D // 2, device=device)
    tensor_bytes = 4.0 * q.numel() * q.element_size()
    shape = f"B{B} S{S} H{H} D{D}"
    out = []
    for interleaved in (True, False):
        layout = "interleaved" if interleaved else "rotate-half"
        for variant, make, nbytes in (("fwd", _fwd, tensor_bytes),
                                      ("fwd+bwd", _fwd_bwd, 2.0 * tensor_bytes)):
            for name, impl in peers:
                out.append(Case("rope_qk", f"{variant} {layout}", shape, dtype_name(dtype), name,
                                make(impl, q, k, angles, interleaved), bytes=nbytes,
                                peak_memory=variant == "fwd"))
    return out
