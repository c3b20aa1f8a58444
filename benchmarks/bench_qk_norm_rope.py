"""Per-head RMSNorm + rotary embedding of q and k (``ops.qk_norm_rope``): the fused Triton
kernels (on CPU the C++ ones) against what a user writes (``F.rms_norm`` then the reference
rotation, eager and under ``torch.compile``) and against paiworld unfused (``F.rms_norm`` then
the Triton rotary kernel), forward, backward and forward + backward, in the same groups.

Full shapes: B 8, S 3600, H 40, D 128, bfloat16, weights float32, rotation from angles
``(1, S, 64)`` (interleaved) or from Geo-RoPE geometry (3 views, interleaved). GB/s counts q
and k read and written forward (4 tensors), the backward alone (from a graph built once) q, k
and their incoming gradients read and dq, dk written (6 tensors), forward + backward both
(10 tensors); weights, angles and geometry are a small fraction and not counted. The fused
kernels' target is the copy bandwidth of the run. The "fwd+bwd, CUDA graph" variant (CUDA
only) replays the round trip's launches from a CUDA graph, its device time: the plain timing of
a backward this short measures its host side (autograd's engine, the launches and the
weight-gradient sums) on hosts slower than its kernels, while a training step's host runs
ahead of the GPU. The backward's device time is the difference to the forward's.
"""
from __future__ import annotations


import torch
import torch.nn.functional as F

from benchmarks.harness import Case, dtype_name
from paiworld import geo_rope_frequencies, ops, reference

__all__ = ["cases"]

EPS = 1e-6


def _norms_then(rotate_qk):
    """``F.rms_norm`` (PyTorch's) of q and k, then ``rotate_qk(nq, nk, rotation)``: the head
    norms and the rotation apart."""
    def run(q, k, wq, wk, rotation):
        D = q.shape[-1]
        return rotate_qk(F.rms_norm(q, (D,), wq, EPS), F.rms_norm(k, (D,), wk, EPS), rotation)
    return run


def _reference_rotation(q, k, rotation):
    if "angles" in rotation:
        return reference.rope_qk(q, k, rotation["angles"].expand(q.shape[0], -1, -1))
    return reference.geo_rope_qk(q, k, **rotation)


def _triton_rotation(q, k, rotation):
    if "angles" in rotation:
        return ops.rope_qk(q, k, rotation["angles"], backend="triton")
    return ops.geo_rope_qk(q, k, backend="triton", **rotation)


_user = _norms_then(_reference_rotation)       # the unfused form a user writes
_unfused = _norms_then(_triton_rotation)       # paiworld's rotary kernel after PyTorch's norm


def _fused(backend: str):
    def run(q, k, wq, wk, rotation):
        return ops.qk_norm_rope(q, k, wq, wk, eps=EPS, backend=backend, **rotation)
    return run


def _fwd(impl, q, k, wq, wk, rotation):
    def fn():
        with torch.no_grad():
            return impl(q, k, wq, wk, rotation)
    return fn


def _fwd_bwd(impl, q, k, wq, wk, rotation):
    leaves = [t.detach().requires_grad_() for t in (q, k, wq, wk)]
    grads = [torch.randn_like(q), torch.randn_like(k)]

    def fn():
        return torch.autograd.grad(impl(*leaves, rotation), leaves, grads)
    return fn


def _bwd(impl, q, k, wq, wk, rotation):
    leaves = [t.detach().requires_grad_() for t in (q, k, wq, wk)]
    outs = impl(*leaves, rotation)
    grads = [torch.randn_like(q), torch.randn_like(k)]

    def fn():
        return torch.autograd.grad(outs, leaves, grads, retain_graph=True)
    return fn


def _rotations(B, S, D, device):
    V = 3
    rays = F.normalize(torch.randn(1, S, 3, device=device), dim=-1).expand(B, -1, -1)
    pose = torch.randn(B, V, 12, device=device)
    ray_freqs, pose_freqs = geo_rope_frequencies(D, device=device)
    return {"angles": dict(angles=torch.randn(1, S, D // 2, device=device)),
            "Geo-RoPE": dict(rays=rays, pose=pose, ray_freqs=ray_freqs, pose_freqs=pose_freqs,
                             num_views=V)}


def cases(device: torch.device, quick: bool) -> list[Case]:
    B, S, H, D = (1, 48, 2, 32) if quick else (8, 3600, 40, 128)
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    peers = [("eager RMSNorm + reference RoPE", _user),
             ("torch.compile(RMSNorm + reference RoPE)", torch.compile(_user))]
    own = "triton" if device.type == "cuda" else "cpp"
    if own in ops.available_backends("qk_norm_rope", device):
        peers.insert(0, (f"{own} fused", _fused(own)))
    if device.type == "cuda":
        peers.insert(1, ("RMSNorm + triton RoPE (unfused)", _unfused))
    q, k = (torch.randn(B, S, H, D, device=device, dtype=dtype) for _ in range(2))
    wq, wk = (1 + 0.1 * torch.randn(D, device=device) for _ in range(2))
    tensor_bytes = q.numel() * q.element_size()
    shape = f"B{B} S{S} H{H} D{D}"
    out = []
    variants = [("fwd", _fwd, 4.0, peers), ("bwd", _bwd, 6.0, peers),
                ("fwd+bwd", _fwd_bwd, 10.0, peers)]
    if device.type == "cuda":  # the device time of the same calls (module docstring)
        graphed = [p for p in peers if p[0].startswith(("triton", "torch.compile"))]
        variants += [("fwd+bwd, CUDA graph", _fwd_bwd, 10.0, graphed)]
    for rotation_name, rotation in _rotations(B, S, D, device).items():
        for variant, make, tensors, variant_peers in variants:
            for name, impl in variant_peers:
                out.append(Case("qk_norm_rope", f"{variant} {rotation_name}", shape,
                                dtype_name(dtype), name,
                                make(impl, q, k, wq, wk, rotation),
                                bytes=tensors * tensor_bytes, peak_memory=variant == "fwd",
                                graph=variant.endswith("CUDA graph")))
    return out
