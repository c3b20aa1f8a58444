"""CPU kernels: the C++ backend against the eager reference and ``torch.compile`` of the
reference, in the same groups. Runs only on CPU (``cases`` returns nothing elsewhere).

Shapes (quick and full alike; each call takes milliseconds):
- Geo-RoPE of q and k, forward and forward+backward: B=2, S=3*16*16, H=8, D=64, float32,
  interleaved. GB/s counts q and k read and rotated q and k written, twice for forward+backward
  (the incoming gradients read, dq and dk written). The backward is timed together with its
  forward because ``torch.compile``'s backward donates its buffers (no ``retain_graph``).
- RoPE of q and k from precomputed angles, forward and forward+backward: B=2, S=768, H=8,
  D=64, angles (1, S, 32) (positions 0..S-1, base-10000 ladder, broadcast over B), float32,
  interleaved; GB/s counted as for Geo-RoPE.
- Per-head RMSNorm + rotary embedding of q and k (``ops.qk_norm_rope``), forward and
  forward+backward (dq, dk and both weights' gradients), from angles (1, S, 32) and from Geo-RoPE
  geometry (default frequencies): B=2, S=3*16*16, H=8, D=64, float32, interleaved; the cpp
  backend against ``backend="reference"`` and ``torch.compile`` of ``reference.qk_norm_rope``.
  GB/s counted as for Geo-RoPE.
- Relation loss, forward and forward+backward: G=1, M=4096, C1=C2=256, K=128, float32.
  TFLOP/s counts the relation matmuls, 2*M*K*(C1+C2) forward plus 4*M*K*C1 backward.
"""
from __future__ import annotations

import torch

import paiworld
from benchmarks.harness import Case
from paiworld import _cpp, ops, reference

__all__ = ["cases"]


def _rope_inputs(B, V, L, H, D):
    S = V * L
    q = torch.randn(B, S, H, D)
    k = torch.randn(B, S, H, D)
    rays = torch.nn.functional.normalize(torch.randn(B, S, 3), dim=-1)
    pose = torch.randn(B, V, 12)
    ray_freqs, pose_freqs = paiworld.geo_rope_frequencies(D)
    return q, k, (rays, pose, ray_freqs, pose_freqs)


def _rope_forward(impl, q, k, *args, **kwargs):
    def fn():
        with torch.no_grad():
            return impl(q, k, *args, **kwargs)
    return fn


def _rope_forward_backward(impl, q, k, *args, **kwargs):
    q = q.detach().requires_grad_()
    k = k.detach().requires_grad_()
    g_q, g_k = torch.randn_like(q), torch.randn_like(k)

    def fn():
        q_rot, k_rot = impl(q, k, *args, **kwargs)
        return torch.autograd.grad((q_rot, k_rot), (q, k), (g_q, g_k))
    return fn


def _angle_rope_cases() -> list[Case]:
    B, S, H, D = 2, 768, 8, 64
    peers = [("cpp", _cpp.rope_qk), ("eager reference", reference.rope_qk),
             ("torch.compile(reference)", torch.compile(reference.rope_qk))]
    q, k = torch.randn(B, S, H, D), torch.randn(B, S, H, D)
    inv_freq = 10000.0 ** (-torch.arange(0, D, 2, dtype=torch.float32) / D)
    angles = (torch.arange(S, dtype=torch.float32)[:, None] * inv_freq)[None]  # (1, S, D/2)
    tensor_bytes = 4.0 * q.numel() * q.element_size()  # q and k read and written
    shape = f"B{B} S{S} H{H} D{D}"
    out = []
    for label, make, nbytes in (("fwd", _rope_forward, tensor_bytes),
                                ("fwd+bwd", _rope_forward_backward, 2 * tensor_bytes)):
        for name, impl in peers:
            out.append(Case("cpu rope_qk", label, shape, "float32", name,
                            make(impl, q, k, angles, interleaved=True), bytes=nbytes))
    return out


def _qk_norm_rope_backend(backend):
    def run(q, k, wq, wk, **rotation):
        return ops.qk_norm_rope(q, k, wq, wk, backend=backend, **rotation)
    return run


def _qk_norm_rope_forward_backward(impl, q, k, wq, wk, **rotation):
    leaves = [t.detach().requires_grad_() for t in (q, k, wq, wk)]
    grads = [torch.randn_like(q), torch.randn_like(k)]

    def fn():
        return torch.autograd.grad(impl(*leaves, **rotation), leaves, grads)
    return fn


def _qk_norm_rope_cases() -> list[Case]:
    B, V, L, H, D = 2, 3, 16 * 16, 8, 64
    q, k, (rays, pose, ray_freqs, pose_freqs) = _rope_inputs(B, V, L, H, D)
    wq, wk = 1 + 0.1 * torch.randn(D), 1 + 0.1 * torch.randn(D)
    rotations = {  # batch-sized geometry and angles, as the reference takes them
        "angles": dict(angles=torch.randn(1, V * L, D // 2).expand(B, -1, -1)),
        "Geo-RoPE": dict(rays=rays, pose=pose, ray_freqs=ray_freqs, pose_freqs=pose_freqs,
                         num_views=V)}
    peers = [("cpp", _qk_norm_rope_backend("cpp")),
             ("eager reference", _qk_norm_rope_backend("reference")),
             ("torch.compile(reference)", torch.compile(reference.qk_norm_rope))]
    tensor_bytes = 4.0 * q.numel() * q.element_size()  # q and k read and written
    out = []
    for rotation_name, rotation in rotations.items():
        for label, make, nbytes in (("fwd", _rope_forward, tensor_bytes),
                                    ("fwd+bwd", _qk_norm_rope_forward_backward,
                                     2 * tensor_bytes)):
            for name, impl in peers:
                out.append(Case("cpu qk_norm_rope", f"{label} {rotation_name}",
                                f"B{B} S{V * L} H{H} D{D}", "float32", name,
                                make(impl, q, k, wq, wk, **rotation), bytes=nbytes))
    return out


def _loss_forward(impl, f_model, f_teacher, anchors):
    def fn():
        with torch.no_grad():
            return impl(f_model, f_teacher, anchors)
    return fn


def _loss_forward_backward(impl, f_model, f_teacher, anchors):
    f_model = f_model.detach().requires_grad_()

    def fn():
        return torch.autograd.grad(impl(f_model, f_teacher, anchors), f_model)
    return fn


def cases(device: torch.device, quick: bool) -> list[Case]:
    if device.type != "cpu":
        return []
    out = []

    B, V, L, H, D = 2, 3, 16 * 16, 8, 64
    rope_peers = [("cpp", _cpp.geo_rope_qk), ("eager reference", reference.geo_rope_qk),
                  ("torch.compile(reference)", torch.compile(reference.geo_rope_qk))]
    q, k, geo = _rope_inputs(B, V, L, H, D)
    tensor_bytes = 4.0 * q.numel() * q.element_size()  # q and k read and written
    shape = f"B{B} S{V * L} H{H} D{D}"
    for label, make, nbytes in (("fwd", _rope_forward, tensor_bytes),
                                ("fwd+bwd", _rope_forward_backward, 2 * tensor_bytes)):
        for name, impl in rope_peers:
            out.append(Case("cpu geo_rope_qk", label, shape, "float32", name,
                            make(impl, q, k, *geo, num_views=V), bytes=nbytes))
    out += _angle_rope_cases()
    out += _qk_norm_rope_cases()

    G, M, C, K = 1, 4096, 256, 128
    loss_peers = [("cpp", _cpp.relation_loss), ("eager reference", reference.relation_loss),
                  ("torch.compile(reference)", torch.compile(reference.relation_loss))]
    f_model, f_teacher = torch.randn(G, M, C), torch.randn(G, M, C)
    anchors = torch.stack([torch.randperm(M)[:K] for _ in range(G)])
    fwd_flops = 2.0 * G * M * K * (C + C)
    bwd_flops = 4.0 * G * M * K * C
    shape = f"G{G} M{M} C{C} K{K}"
    for label, make, flops in (("fwd", _loss_forward, fwd_flops),
                               ("fwd+bwd", _loss_forward_backward, fwd_flops + bwd_flops)):
        for name, impl in loss_peers:
            out.append(Case("cpu relation_loss", label, shape, "float32", name,
                            make(impl, f_model, f_teacher, anchors), flops=flops))
    return out
