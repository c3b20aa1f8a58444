"""The angle-RoPE kernel: one pass over q (and k), all heads of a block of tokens per program.

Forward ``y = R(a) x``, pairwise ``(y1, y2) = (x1 c - x2 s, x1 s + x2 c)`` with the angles
``a`` read from memory; its derivative is the transposed rotation ``R(-a)``: the backward runs
the same kernel with ``INVERSE``. A token's cos/sin are computed once for every head of q
and k. Pair layouts (``paiworld.reference.rope``): ``INTERLEAVED`` pairs channels
``(2p, 2p+1)``, otherwise ``(p, p + R/2)``; channels ``R .. D-1`` are copied unchanged.
"""
import triton
import triton.language as tl

from ..geo_rope.rotation import rotate_interleaved, rotate_pairs, token_block

__all__ = ["rope_kernel"]


@triton.jit
def _load_cos_sin(angles_ptr, a_rows, tok_mask, HALF: tl.constexpr, WIDTH: tl.constexpr,
                  stride_ap, INVERSE: tl.constexpr):
    """``(cos, sin)`` of the block's angles, ``[T, 1, WIDTH]`` float32; pairs ``>= HALF``
    (padding) get angle 0."""
    p = tl.arange(0, WIDTH)
    mask = tok_mask[:, None] & (p < HALF)[None, :]
    a = tl.load(angles_ptr + a_rows[:, None] + p.to(tl.int64)[None, :] * stride_ap, mask=mask,
                other=0.0).to(tl.float32)
    sin = tl.sin(a)
    if INVERSE:
        sin = -sin
    return tl.cos(a)[:, None, :], sin[:, None, :]


@triton.jit
def _interleaved_heads(x_ptr, out_ptr, x_rows, out_rows, tmask, cos, sin, h0, H, stride_xh,
                       stride_xd, HEAD_DIM: tl.constexpr, D_POW2: tl.constexpr,
                       ROTARY_DIM: tl.constexpr, BLOCK_H: tl.constexpr):
    """Heads ``h0 .. h0 + BLOCK_H`` of one tensor: the whole head tile [T, BLOCK_H, D_POW2]
    rotated as adjacent pairs; channels ``>= ROTARY_DIM`` keep their input bits."""
    d = tl.arange(0, D_POW2)
    d64 = d.to(tl.int64)[None, None, :]
    offs_h = (h0 + tl.arange(0, BLOCK_H)).to(tl.int64)[None, :, None]
    mask = tmask & (offs_h < H) & (d < HEAD_DIM)[None, None, :]
    x = tl.load(x_ptr + x_rows + offs_h * stride_xh + d64 * stride_xd, mask=mask)
    y = rotate_interleaved(x.to(tl.float32), cos, sin).to(x.dtype)
    y = tl.where((d < ROTARY_DIM)[None, None, :], y, x)
    tl.store(out_ptr + out_rows + offs_h * HEAD_DIM + d64, y.to(out_ptr.dtype.element_ty),
             mask=mask)


@triton.jit
def _rotate_half_heads(x_ptr, out_ptr, x_rows, out_rows, tmask, cos, sin, h0, H, stride_xh,
                       stride_xd, HEAD_DIM: tl.constexpr, ROTARY_DIM: tl.constexpr,
                       HALF_POW2: tl.constexpr, TAIL_POW2: tl.constexpr,
                       BLOCK_H: tl.constexpr):
    """Heads ``h0 .. h0 + BLOCK_H`` of one tensor, rotate-half: the two half tiles
    [T, BLOCK_H, HALF_POW2] at channels ``j`` and ``j + R/2``, then the pass-through channels
    ``R .. D-1`` copied (tile width ``TAIL_POW2``; none when ``R == D``)."""
    HALF: tl.constexpr = ROTARY_DIM // 2
    j = tl.arange(0, HALF_POW2)
    j64 = j.to(tl.int64)[None, None, :]
    offs_h = (h0 + tl.arange(0, BLOCK_H)).to(tl.int64)[None, :, None]
    hmask = tmask & (offs_h < H)
    mask = hmask & (j < HALF)[None, None, :]
    base = x_ptr + x_rows + offs_h * stride_xh
    x1 = tl.load(base + j64 * stride_xd, mask=mask)
    x2 = tl.load(base + (j64 + HALF) * stride_xd, mask=mask)
    y1, y2 = rotate_pairs(x1.to(tl.float32), x2.to(tl.float32), cos, sin)
    out = out_ptr + out_rows + offs_h * HEAD_DIM
    dtype = out_ptr.dtype.element_ty
    tl.store(out + j64, y1.to(dtype), mask=mask)
    tl.store(out + j64 + HALF, y2.to(dtype), mask=mask)
    if TAIL_POW2 > 0:
        c = ROTARY_DIM + tl.arange(0, TAIL_POW2)
        c64 = c.to(tl.int64)[None, None, :]
        tail_mask = hmask & (c < HEAD_DIM)[None, None, :]
        tail = tl.load(base + c64 * stride_xd, mask=tail_mask)
        tl.store(out + c64, tail.to(dtype), mask=tail_mask)


@triton.jit
def rope_kernel(
    # pointers
    q_ptr, k_ptr, q_out_ptr, k_out_ptr, angles_ptr,
    # sizes
    n_tokens, S, H,
    # strides (elements)
    stride_qb, stride_qs, stride_qh, stride_qd,
    stride_kb, stride_ks, stride_kh, stride_kd,
    stride_ab, stride_as, stride_ap,        # stride_ab 0 broadcasts one batch of angles
    # meta-parameters
    HEAD_DIM: tl.constexpr,     # D: output row width and the pass-through mask
    D_POW2: tl.constexpr,       # next power of two >= D: the interleaved tile width
    ROTARY_DIM: tl.constexpr,   # R: channels rotated; the rest are copied
    HALF_POW2: tl.constexpr,    # next power of two >= R/2: the rotate-half tile width
    TAIL_POW2: tl.constexpr,    # next power of two >= D - R (0 when R == D): the copied tail
    BLOCK_T: tl.constexpr,      # tokens per program; their cos/sin serve every head
    BLOCK_H: tl.constexpr,      # heads per loop step
    INTERLEAVED: tl.constexpr,  # pair layout: (2p, 2p+1) if True, else (p, p + R/2)
    HAS_K: tl.constexpr,        # rotate k as well as q (rope_qk); False for one tensor
    INVERSE: tl.constexpr,      # rotate by -a: the backward (transposed rotation)
):
    # One program = BLOCK_T consecutive flat tokens n = b * S + s, all H heads of q (and k).
    # Outputs are contiguous (B, S, H, D); int64 offsets throughout (B S H D passes 2^31).
    _, tok_mask, b, s, q_rows, k_rows, out_rows, tmask = token_block(
        n_tokens, S, H, stride_qb, stride_qs, stride_kb, stride_ks, HEAD_DIM, BLOCK_T)
    a_rows = b * stride_ab + s * stride_as
    if INTERLEAVED:
        cos, sin = _load_cos_sin(angles_ptr, a_rows, tok_mask, ROTARY_DIM // 2, D_POW2 // 2,
                                 stride_ap, INVERSE)
    else:
        cos, sin = _load_cos_sin(angles_ptr, a_rows, tok_mask, ROTARY_DIM // 2, HALF_POW2,
                                 stride_ap, INVERSE)
    # Heads walked by a while loop (the Triton 3.6 interpreter rejects a runtime range bound).
    h0 = 0
    while h0 < H:
        if INTERLEAVED:
            _interleaved_heads(q_ptr, q_out_ptr, q_rows, out_rows, tmask, cos, sin, h0, H,
                               stride_qh, stride_qd, HEAD_DIM, D_POW2, ROTARY_DIM, BLOCK_H)
            if HAS_K:
                _interleaved_heads(k_ptr, k_out_ptr, k_rows, out_rows, tmask, cos, sin, h0, H,
                                   stride_kh, stride_kd, HEAD_DIM, D_POW2, ROTARY_DIM, BLOCK_H)
        else:
            _rotate_half_heads(q_ptr, q_out_ptr, q_rows, out_rows, tmask, cos, sin, h0, H,
                               stride_qh, stride_qd, HEAD_DIM, ROTARY_DIM, HALF_POW2,
                               TAIL_POW2, BLOCK_H)
            if HAS_K:
                _rotate_half_heads(k_ptr, k_out_ptr, k_rows, out_rows, tmask, cos, sin, h0, H,
                                   stride_kh, stride_kd, HEAD_DIM, ROTARY_DIM, HALF_POW2,
                                   TAIL_POW2, BLOCK_H)
        h0 += BLOCK_H
