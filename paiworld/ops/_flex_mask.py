"""The sdpa route's group masks through FlexAttention.

A group mask is block-structured, which FlexAttention's block mask expresses directly: blocks
with no allowed pair are skipped, blocks with every pair allowed run without the mask, and the
rest evaluate ``mask_mod`` (a lookup in the group table) pair by pair. The block mask is built
from the group table (``kernels.attention.blocks.block_map``, the fused kernels' own block
lists, at FlexAttention's block of 128 tokens), never from an ``(S, S)`` tensor. A query row
with no allowed key comes out as zeros with zero gradients, as the op defines.
"""
from __future__ import annotations

import functools

import torch

__all__ = ["flex_group_attention", "uses_flex"]

# FlexAttention's default tile, for queries and keys; the block mask is built for it.
BLOCK = 128


def uses_flex(q: torch.Tensor) -> bool:
    """Whether the sdpa route gives a group mask to FlexAttention (compiled) rather than to
    SDPA as a dense bool mask: for 16-bit heads of at most 128 channels on CUDA, where
    FlexAttention is the faster of the two (it skips the masked blocks). Wider heads and
    float32 keep SDPA: FlexAttention's backward tiles for them need more shared memory than
    many CUDA cards have. PyTorch's CPU FlexAttention has no backward. (Empty tokens never
    ask: the sdpa route answers them before any mask.)"""
    return (q.device.type == "cuda" and q.dtype in (torch.float16, torch.bfloat16)
            and q.shape[-1] <= 128)


@functools.cache
def _compiled_flex():
    # Built on first use (nothing compiles at import); one compile per shape, as static
    # shapes give FlexAttention its fixed tiles (a recompile with dynamic shapes can fail
    # to build on the CPU). A function of this module, so that its compiles are counted apart
    # from other code compiling ``flex_attention`` in the same process.
    return torch.compile(_attend, dynamic=False)


def _attend(q, k, v, block_mask, scale):
    """FlexAttention of ``(B, S, H, D)`` tokens (k, v with ``H_kv`` heads), ``(B, S, H, D)``
    out."""
    from torch.nn.attention.flex_attention import flex_attention

    return flex_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2),
                          block_mask=block_mask, scale=scale,
                          enable_gqa=k.shape[2] != q.shape[2]).transpose(1, 2)


def _table_side(G: int) -> int:
    """The side of the padded group table: a power of two of at least 8, so that masks of up
    to that many groups share one compile (the table's shape is part of the compile's key;
    its values and the group size are not)."""
    return max(8, 1 << (G - 1).bit_length())


def group_block_mask(allowed: torch.Tensor, group_size: int, S: int, traced: bool = False):
    """FlexAttention's ``BlockMask`` for ``allowed`` (bool ``(B or 1, G, G)``, group i's
    queries may attend to group j's keys) over ``S = G * group_size`` tokens. ``traced``: for
    a call inside the caller's ``torch.compile``, whose compile is the caller's: the
    ``mask_mod`` indexes ``allowed`` (an input of that graph, ``_in_own_graph``) by group
    directly; the padded lookup tables below would be tensors computed inside the graph, which
    Inductor's FlexAttention lowering does not take."""
    from torch.nn.attention.flex_attention import BlockMask

    from paiworld.kernels.attention.blocks import block_map  # imports Triton: on first use

    B_mask, G = allowed.shape[0], allowed.shape[-1]
    lists = block_map(allowed, group_size, S, BLOCK, BLOCK)  # (B or 1, n, 2, 1 + n)
    partial, full = (lists[:, None, :, kind] for kind in (1, 0))  # (B or 1, 1, n, 1 + n)
    # The tail tiles of FlexAttention's kernels pass indices past S, which the clamps keep
    # inside the lookups (FlexAttention drops those positions).
    if traced:
        def mask_mod(b, h, q_idx, kv_idx):
            qg = torch.clamp(q_idx // group_size, max=G - 1)
            kg = torch.clamp(kv_idx // group_size, max=G - 1)
            return allowed[0 if B_mask == 1 else b, qg, kg]
    else:
        side = _table_side(G)
        table = allowed.new_zeros((B_mask, side, side))
        table[:, :G, :G] = allowed
        group_of = torch.arange(S, device=allowed.device) // group_size  # each token's group

        def mask_mod(b, h, q_idx, kv_idx):
            qg = group_of[torch.clamp(q_idx, max=S - 1)]
            kg = group_of[torch.clamp(kv_idx, max=S - 1)]
            return table[0 if B_mask == 1 else b, qg, kg]

    return BlockMask.from_kv_blocks(
        partial[..., 0].contiguous(), partial[..., 1:].contiguous(),
        full[..., 0].contiguous(), full[..., 1:].contiguous(),
        BLOCK_SIZE=BLOCK, mask_mod=mask_mod, seq_lengths=(S, S))


def flex_group_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                         allowed: torch.Tensor, group_size: int,
                         softmax_scale: float | None) -> torch.Tensor:
    """Masked attention by FlexAttention: ``q`` ``(B, S, H, D)``, ``k``/``v``
    ``(B, S, H_kv, D)`` (``H % H_kv == 0``), ``allowed`` bool ``(B or 1, G, G)``; returns
    ``(B, S, H, D)`` in q's dtype. Compiled (FlexAttention's eager path computes every
    score; on the CPU it has no backward)."""
    if torch.compiler.is_compiling():
        return _in_own_graph()(q, k, v, allowed, group_size, softmax_scale)
    block_mask = group_block_mask(allowed, group_size, q.shape[1])
    try:
        # Past Dynamo's recompile limit the compiled call would fall back to FlexAttention's
        # eager path, which materialises every score: an error instead.
        with torch._dynamo.config.patch(fail_on_recompile_limit_hit=True):
            return _compiled_flex()(q, k, v, block_mask, softmax_scale)
    except torch._dynamo.exc.FailOnRecompileLimitHit as err:
        raise RuntimeError(
            "cross_view_attention(backend='sdpa') with a group mask: the FlexAttention route "
            f"has been compiled for torch._dynamo.config.recompile_limit "
            f"({torch._dynamo.config.recompile_limit}) shapes already; raise that limit, or "
            "use backend='triton' (CUDA)") from err


def _traced(q, k, v, allowed, group_size: int, softmax_scale):
    """``flex_group_attention`` as the caller's compile traces it: FlexAttention in the
    graph, its ``mask_mod`` reading ``allowed`` by group."""
    block_mask = group_block_mask(allowed, group_size, q.shape[1], traced=True)
    return _attend(q, k, v, block_mask, softmax_scale)


@functools.cache
def _in_own_graph():
    # Under the caller's torch.compile: a graph break before the call, whose callee the
    # caller's compile then traces as a graph of its own, with ``allowed`` among its inputs.
    # Inductor's FlexAttention lowering takes a mask_mod's captured tensors as graph inputs
    # only, not as tensors computed in the same graph (the group table is computed from the
    # mask). Built on first use: torch.compiler.disable imports Dynamo (and Triton).
    return torch.compiler.disable(_traced, recursive=False)
