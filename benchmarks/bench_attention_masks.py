"""Masked and GQA attention (``ops.cross_view_attention`` with ``group_mask`` / ``causal_groups``
and k, v of fewer heads; ``auto`` and, on CUDA, the Triton kernels that skip forbidden block
pairs and the sdpa backend's FlexAttention route) against what a user would write: SDPA with
the dense bool mask and FlexAttention (compiled) with the equivalent block mask, and the same
ops unmasked for scale; forward and forward+backward, no Geo-RoPE (the attention core alone).

Full shapes, bf16, H 40 / H_kv 8, D 128:

- ``views``: B 8, 3 views x 1200 tokens (S 3600), each view attending to itself and the next
  one (6 of 9 view pairs);
- ``view halves``: the same tokens in 6 groups of 600 (each view split in two), a group
  attending to both halves of its own view and to the same half of the next view (18 of 36
  pairs: half density; groups not a multiple of the kernels' tiles);
- ``causal frames``: B 1, 8 frames x 3600 tokens (S 28800), block-causal (36 of 64 pairs);
- ``frame chunks``: the same tokens, each frame attending to the 4 frames of its chunk (32 of
  64 pairs: half density at the frame shape, whose groups cut the tiles at chunk edges only).

FLOPs count the allowed pairs only: ``4 B H S^2 D`` times the mask's density forward, 2.5x
that backward. Quick (CPU or GPU): B 1, 3 groups of 32 tokens, H 4 / H_kv 2, D 32.
"""
from __future__ import annotations

import functools

import torch
import torch.nn.functional as F

from benchmarks.harness import Case, compiled_flex_attention, dtype_name
from paiworld import ops
from paiworld.reference.cross_view_attention import token_mask

__all__ = ["cases"]

_NEIGHBOURS = torch.tensor([[True, True, False], [False, True, True], [True, False, True]])


def _view_halves() -> torch.Tensor:
    """``(6, 6)`` bool: 3 views of 2 groups each; group i attends to both groups of its view
    and to the group of the same half in the next view (18 of 36 pairs)."""
    view, half = torch.arange(6) // 2, torch.arange(6) % 2
    own = view[:, None] == view[None, :]
    nxt = ((view[:, None] + 1) % 3 == view[None, :]) & (half[:, None] == half[None, :])
    return own | nxt


def _frame_chunks() -> torch.Tensor:
    """``(8, 8)`` bool: 8 frames in 2 chunks of 4; a frame attends to the frames of its chunk
    (32 of 64 pairs)."""
    chunk = torch.arange(8) // 4
    return chunk[:, None] == chunk[None, :]


def _flex(group_size: int, allowed_groups: torch.Tensor, S: int, device):
    """FlexAttention with the block mask of ``allowed_groups (G, G)``, compiled."""
    from torch.nn.attention.flex_attention import create_block_mask

    table = allowed_groups.to(device)

    def mask_mod(b, h, q_idx, kv_idx):
        return table[q_idx // group_size, kv_idx // group_size]

    block_mask = create_block_mask(mask_mod, None, None, S, S, device=device)
    compiled = compiled_flex_attention()

    def run(q, k, v):
        return compiled(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2),
                        block_mask=block_mask, enable_gqa=True).transpose(1, 2)
    return run


def _dense_sdpa(allowed: torch.Tensor):
    def run(q, k, v):
        return F.scaled_dot_product_attention(
            q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2),
            attn_mask=allowed.unsqueeze(1), enable_gqa=True).transpose(1, 2)
    return run


def _peers(device, S: int, group_size: int, allowed_groups: torch.Tensor, causal: bool):
    mask = dict(group_size=group_size, causal_groups=True) if causal else dict(
        group_size=group_size, group_mask=allowed_groups.to(device))
    peers = {
        "paiworld auto (masked)": functools.partial(ops.cross_view_attention, num_views=1,
                                                    **mask),
        "paiworld auto (full, for scale)": functools.partial(ops.cross_view_attention,
                                                             num_views=1),
        "sdpa dense bool mask": _dense_sdpa(token_mask(
            S, group_size, None if causal else allowed_groups.to(device), causal, device)),
    }
    if device.type == "cuda":
        peers["triton (masked)"] = functools.partial(ops.cross_view_attention, num_views=1,
                                                     backend="triton", **mask)
        peers["triton (full, for scale)"] = functools.partial(ops.cross_view_attention,
                                                              num_views=1, backend="triton")
        peers["flex_attention compiled + block mask"] = _flex(group_size, allowed_groups, S,
                                                              device)
        # The op's own FlexAttention route: the block mask built from the group table per call.
        peers["paiworld sdpa (FlexAttention route)"] = functools.partial(
            ops.cross_view_attention, num_views=1, backend="sdpa", **mask)
    return peers


def _shape_cases(device, name, B, G, L, H, H_kv, D, dtype, allowed_groups, causal):
    S = G * L
    q = torch.randn(B, S, H, D, device=device, dtype=dtype, requires_grad=True)
    k, v = (torch.randn(B, S, H_kv, D, device=device, dtype=dtype, requires_grad=True)
            for _ in range(2))
    dout = torch.randn_like(q)
    density = float(allowed_groups.float().mean())
    flops = 4.0 * B * H * S * S * D
    shape = f"{name} B{B} S{S} ({G}x{L}) H{H}/{H_kv} D{D}"
    out = []
    for peer, fn in _peers(device, S, L, allowed_groups, causal).items():
        scale = 1.0 if "full" in peer else density

        def fwd(fn=fn):
            with torch.no_grad():
                return fn(q, k, v)

        def fwd_bwd(fn=fn):
            return torch.autograd.grad(fn(q, k, v), (q, k, v), dout)

        out.append(Case("attention_masks", "fwd", shape, dtype_name(dtype), peer, fwd,
                        flops=flops * scale))
        out.append(Case("attention_masks", "fwd+bwd", shape, dtype_name(dtype), peer, fwd_bwd,
                        flops=3.5 * flops * scale, peak_memory=True))
    return out


# The full shapes (module docstring), H 40 / H_kv 8, D 128: (name, B, G, L, allowed groups,
# block-causal), also timed at the launchers by ``benchmarks/tune_attention_gluon_masks.py``.
MASK_SHAPES = (("views", 8, 3, 1200, _NEIGHBOURS, False),
               ("view halves", 8, 6, 600, _view_halves(), False),
               ("causal frames", 1, 8, 3600, torch.ones(8, 8, dtype=torch.bool).tril(), True),
               ("frame chunks", 1, 8, 3600, _frame_chunks(), False))


def cases(device: torch.device, quick: bool) -> list[Case]:
    if quick:
        dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
        return (_shape_cases(device, "views", 1, 3, 32, 4, 2, 32, dtype, _NEIGHBOURS, False)
                + _shape_cases(device, "causal frames", 1, 3, 32, 4, 2, 32, dtype,
                               torch.ones(3, 3, dtype=torch.bool).tril(), True))
    return [case for name, B, G, L, allowed, causal in MASK_SHAPES
            for case in _shape_cases(device, name, B, G, L, 40, 8, 128, torch.bfloat16,
                                     allowed, causal)]
