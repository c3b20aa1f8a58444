"""Anchor-sampled relation loss (Latent 3D-REPA): the fused Triton kernels against the eager
reference and ``torch.compile`` of the reference, forward + backward, in the same groups.

Full shapes, bfloat16 (one training step's two terms):
  temporal: G=1 (a clip), M=28800 (8 frames x 3600 tokens), C1=C2=1024, K=512;
  spatial:  G=8 (one group per frame), M=3600, C1=C2=1024, K=256.
Each timed call is ``loss = relation_loss(f_model, f_teacher, anchors)`` followed by
``torch.autograd.grad(loss, f_model)``.

FLOPs count the useful minimum of forward + backward: the forward's cosine tiles,
``2 M K (C1 + C2) G`` (matrix products, tensor cores), plus the backward's two gradient
products ``sum_a h[i,a] u_a`` and ``sum_i h[i,a] u_i``, ``4 M K C1 G``.  The Triton backward also
recomputes the cosine tiles (another ``2 M K (C1 + C2) G``, not counted), so ``% matmul`` is
the share of the bf16 matmul ceiling spent on that minimum.  Bytes: both inputs read once and
the gradient written once.  ``peak MiB`` is the extra peak memory of one call and includes the
returned gradient (``f_model``'s size). The "triton" peer is the backend's function
(``paiworld.kernels.relation_loss.op``), without ``paiworld.ops``'s validation (whose anchor
range check synchronises).
"""
from __future__ import annotations

import functools

import torch

from benchmarks.harness import Case, dtype_name
from paiworld import ops, reference

__all__ = ["cases"]


def _compiled_reference():
    return torch.compile(reference.relation_loss)


def _inputs(G, M, C1, C2, K, dtype, device):
    f_teacher = torch.randn(G, M, C2, device=device)
    f_model = (0.7 * f_teacher @ (torch.randn(C2, C1, device=device) / C2 ** 0.5)
               + 0.5 * torch.randn(G, M, C1, device=device)).to(dtype).requires_grad_()
    gen = torch.Generator(device=device).manual_seed(0)
    scores = torch.rand(G, M, generator=gen, device=device)
    anchors = torch.topk(scores, K, dim=1).indices
    return f_model, f_teacher.to(dtype), anchors


def _fwd_bwd(impl, f_model, f_teacher, anchors):
    def fn():
        loss = impl(f_model, f_teacher, anchors, beta=1.0)
        return torch.autograd.grad(loss, f_model)
    return fn


def cases(device: torch.device, quick: bool) -> list[Case]:
    if quick:
        shapes = [("temporal", 1, 512, 64, 48, 32), ("spatial", 4, 128, 64, 48, 16)]
    else:
        shapes = [("temporal", 1, 28800, 1024, 1024, 512), ("spatial", 8, 3600, 1024, 1024, 256)]
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    peers = [("eager reference", reference.relation_loss),
             ("torch.compile(reference)", _compiled_reference())]
    if device.type == "cuda":
        from paiworld.kernels.relation_loss.op import relation_loss

        peers.insert(0, ("triton", relation_loss))
    elif "cpp" in ops.available_backends("relation_loss", device):
        peers.insert(0, ("cpp", functools.partial(ops.relation_loss, backend="cpp")))
    out = []
    for label, G, M, C1, C2, K in shapes:
        f_model, f_teacher, anchors = _inputs(G, M, C1, C2, K, dtype, device)
        flops = 2.0 * M * K * (C1 + C2) * G + 4.0 * M * K * C1 * G
        nbytes = float(2 * f_model.numel() * f_model.element_size()
                       + f_teacher.numel() * f_teacher.element_size())
        shape = f"{label} G{G} M{M} C{C1}/{C2} K{K}"
        for name, impl in peers:
            out.append(Case("relation_loss", "fwd+bwd", shape, dtype_name(dtype), name,
                            _fwd_bwd(impl, f_model, f_teacher, anchors), flops=flops,
                            bytes=nbytes, peak_memory=True))
    return out
