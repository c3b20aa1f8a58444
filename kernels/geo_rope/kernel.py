"""The Geo-RoPE kernel: one pass over q (and k), all heads of a block of tokens per program;
and the table kernel: the cos and sin of every token's pair angles, for kernels that rotate
one head per program and would otherwise form each angle once per head (the Gluon attention).

Forward ``y = R(theta) x``, pairwise ``(y1, y2) = (x1 c - x2 s, x1 s + x2 c)``. The map is a
rotation, so its derivative is the transposed rotation ``R(theta)^T = R(-theta)``: the
backward runs the same kernel with ``INVERSE`` (``s -> -s``). A token's cos/sin are built
once and reused for every head of q and k, so the pass over the tokens is all the memory
traffic there is.

Pair layouts (``docs/conventions.md``): ``INTERLEAVED`` pairs channels ``(2p, 2p+1)``;
otherwise (rotate-half) the head splits into quarters ``[x1_ray | x2_ray | x1_pose | x2_pose]``
of width ``N = D/4``, ray pair ``j`` being channels ``(j, j + N)`` and pose pair ``j``
channels ``(2N + j, 3N + j)``.
"""
import triton
import triton.language as tl

from .rotation import (
    geo_rope_cos_sin,
    geo_rope_pose_angles,
    geo_rope_ray_angles,
    geo_rope_token_rows,
    rotate_interleaved,
    rotate_pairs,
    token_block,
)

__all__ = ["geo_rope_kernel", "geo_rope_table_kernel"]


@triton.jit
def _store_rotate_half(out_ptrs, x0, x1, x2, x3, cos_r, sin_r, cos_p, sin_p, mask,
                       N: tl.constexpr):
    """Rotate the four rotate-half quarters in float32 and store them at ``out_ptrs + iN``."""
    y0, y1 = rotate_pairs(x0.to(tl.float32), x1.to(tl.float32), cos_r, sin_r)
    y2, y3 = rotate_pairs(x2.to(tl.float32), x3.to(tl.float32), cos_p, sin_p)
    dtype = out_ptrs.dtype.element_ty
    tl.store(out_ptrs, y0.to(dtype), mask=mask)
    tl.store(out_ptrs + N, y1.to(dtype), mask=mask)
    tl.store(out_ptrs + 2 * N, y2.to(dtype), mask=mask)
    tl.store(out_ptrs + 3 * N, y3.to(dtype), mask=mask)


@triton.jit
def _interleaved_heads(q_ptr, k_ptr, q_out_ptr, k_out_ptr, q_rows, k_rows, out_rows, tmask,
                       cos, sin, H, stride_qh, stride_qd, stride_kh, stride_kd,
                       HEAD_DIM: tl.constexpr, D_POW2: tl.constexpr, BLOCK_H: tl.constexpr,
                       HAS_K: tl.constexpr):
    """Every head of the block's tokens, interleaved pairs: tiles [BLOCK_T, BLOCK_H, D_POW2]
    loaded whole (contiguous, vectorised) and split into even/odd channels in registers;
    ``cos``/``sin`` are [BLOCK_T, 1, D_POW2 // 2].

    Heads are walked by a while loop, not ``range(0, H, BLOCK_H)``: the Triton 3.6
    interpreter (the CPU tests) calls ``int()`` on a 1-element array for a runtime range
    bound, an error with NumPy 2.4; compiled, both are the same loop."""
    d = tl.arange(0, D_POW2)
    dmask = (d < HEAD_DIM)[None, None, :]
    d64 = d.to(tl.int64)[None, None, :]
    h0 = 0
    while h0 < H:
        offs_h = (h0 + tl.arange(0, BLOCK_H)).to(tl.int64)[None, :, None]
        mask = tmask & (offs_h < H) & dmask
        xq = tl.load(q_ptr + q_rows + offs_h * stride_qh + d64 * stride_qd, mask=mask)
        if HAS_K:
            xk = tl.load(k_ptr + k_rows + offs_h * stride_kh + d64 * stride_kd, mask=mask)
        out_offs = out_rows + offs_h * HEAD_DIM + d64
        yq = rotate_interleaved(xq.to(tl.float32), cos, sin)
        tl.store(q_out_ptr + out_offs, yq.to(q_out_ptr.dtype.element_ty), mask=mask)
        if HAS_K:
            yk = rotate_interleaved(xk.to(tl.float32), cos, sin)
            tl.store(k_out_ptr + out_offs, yk.to(k_out_ptr.dtype.element_ty), mask=mask)
        h0 += BLOCK_H


@triton.jit
def _rotate_half_heads(q_ptr, k_ptr, q_out_ptr, k_out_ptr, q_rows, k_rows, out_rows, tmask,
                       cos_r, sin_r, cos_p, sin_p, H, stride_qh, stride_qd, stride_kh,
                       stride_kd, HEAD_DIM: tl.constexpr, D_POW2: tl.constexpr,
                       BLOCK_H: tl.constexpr, HAS_K: tl.constexpr):
    """Every head of the block's tokens, rotate-half: four contiguous quarter tiles
    [BLOCK_T, BLOCK_H, D_POW2 // 4] at channel offsets 0, N, 2N, 3N; the ray pairs are
    (x0, x1), the pose pairs (x2, x3). Heads walked as in ``_interleaved_heads``."""
    N: tl.constexpr = HEAD_DIM // 4
    j = tl.arange(0, D_POW2 // 4)
    jmask = (j < N)[None, None, :]
    j64 = j.to(tl.int64)[None, None, :]
    h0 = 0
    while h0 < H:
        offs_h = (h0 + tl.arange(0, BLOCK_H)).to(tl.int64)[None, :, None]
        mask = tmask & (offs_h < H) & jmask
        q_base = q_ptr + q_rows + offs_h * stride_qh
        q0 = tl.load(q_base + j64 * stride_qd, mask=mask)
        q1 = tl.load(q_base + (j64 + N) * stride_qd, mask=mask)
        q2 = tl.load(q_base + (j64 + 2 * N) * stride_qd, mask=mask)
        q3 = tl.load(q_base + (j64 + 3 * N) * stride_qd, mask=mask)
        if HAS_K:
            k_base = k_ptr + k_rows + offs_h * stride_kh
            k0 = tl.load(k_base + j64 * stride_kd, mask=mask)
            k1 = tl.load(k_base + (j64 + N) * stride_kd, mask=mask)
            k2 = tl.load(k_base + (j64 + 2 * N) * stride_kd, mask=mask)
            k3 = tl.load(k_base + (j64 + 3 * N) * stride_kd, mask=mask)
        out_offs = out_rows + offs_h * HEAD_DIM + j64
        _store_rotate_half(q_out_ptr + out_offs, q0, q1, q2, q3, cos_r, sin_r, cos_p, sin_p,
                           mask, N)
        if HAS_K:
            _store_rotate_half(k_out_ptr + out_offs, k0, k1, k2, k3, cos_r, sin_r, cos_p,
                               sin_p, mask, N)
        h0 += BLOCK_H


@triton.jit
def geo_rope_kernel(
    # pointers
    q_ptr, k_ptr, q_out_ptr, k_out_ptr, rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr,
    # sizes
    n_tokens, S, L, H,
    # strides (elements)
    stride_qb, stride_qs, stride_qh, stride_qd,
    stride_kb, stride_ks, stride_kh, stride_kd,
    stride_rb, stride_rs, stride_rc,
    stride_pb, stride_pv, stride_pc,
    stride_rf, stride_pf,
    # meta-parameters
    HEAD_DIM: tl.constexpr,     # D: fixes the quarter offsets and lets full-width masks fold
    D_POW2: tl.constexpr,       # next power of two >= D: tile width (masked when D is not one)
    BLOCK_T: tl.constexpr,      # tokens per program; their cos/sin are reused for all heads
    BLOCK_H: tl.constexpr,      # heads per loop step: tile [BLOCK_T, BLOCK_H, D_POW2]
    INTERLEAVED: tl.constexpr,  # pair layout: (2p, 2p+1) if True, else rotate-half quarters
    HAS_K: tl.constexpr,        # rotate k as well as q (geo_rope_qk); False for one tensor
    INVERSE: tl.constexpr,      # rotate by -theta: the backward (transposed rotation)
):
    # One program = BLOCK_T consecutive flat tokens n = b * S + s, all H heads of q (and k).
    # Outputs are contiguous (B, S, H, D); int64 offsets throughout (B S H D passes 2^31).
    N: tl.constexpr = HEAD_DIM // 4
    offs_n, tok_mask, b, s, q_rows, k_rows, out_rows, tmask = token_block(
        n_tokens, S, H, stride_qb, stride_qs, stride_kb, stride_ks, HEAD_DIM, BLOCK_T)
    if INTERLEAVED:
        cos, sin = geo_rope_cos_sin(rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, offs_n,
                                    tok_mask, S, L, N, stride_rb, stride_rs, stride_rc,
                                    stride_pb, stride_pv, stride_pc, stride_rf, stride_pf,
                                    D_POW2 // 2, INVERSE)
        _interleaved_heads(q_ptr, k_ptr, q_out_ptr, k_out_ptr, q_rows, k_rows, out_rows, tmask,
                           cos[:, None, :], sin[:, None, :], H, stride_qh, stride_qd,
                           stride_kh, stride_kd, HEAD_DIM, D_POW2, BLOCK_H, HAS_K)
    else:
        j = tl.arange(0, D_POW2 // 4)
        ray_rows, pose_rows = geo_rope_token_rows(offs_n, S, L, stride_rb, stride_rs,
                                                  stride_pb, stride_pv)
        theta_r = geo_rope_ray_angles(rays_ptr, ray_freqs_ptr, ray_rows, j, tok_mask, N,
                                      stride_rc, stride_rf)
        theta_p = geo_rope_pose_angles(pose_ptr, pose_freqs_ptr, pose_rows, j, tok_mask, N,
                                       stride_pc, stride_pf)
        sin_r = tl.sin(theta_r)[:, None, :]
        sin_p = tl.sin(theta_p)[:, None, :]
        if INVERSE:
            sin_r = -sin_r
            sin_p = -sin_p
        _rotate_half_heads(q_ptr, k_ptr, q_out_ptr, k_out_ptr, q_rows, k_rows, out_rows, tmask,
                           tl.cos(theta_r)[:, None, :], sin_r, tl.cos(theta_p)[:, None, :],
                           sin_p, H, stride_qh, stride_qd, stride_kh, stride_kd, HEAD_DIM,
                           D_POW2, BLOCK_H, HAS_K)


@triton.jit
def geo_rope_table_kernel(
    # pointers (cos_ptr, sin_ptr: contiguous (B, S, 2N) float32 outputs)
    rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, cos_ptr, sin_ptr,
    # sizes (N: pairs per half, D / 4)
    n_tokens, S, L, N,
    # strides (elements)
    stride_rb, stride_rs, stride_rc,
    stride_pb, stride_pv, stride_pc,
    stride_rf, stride_pf,
    # meta-parameters
    PAIRS: tl.constexpr,    # next power of two >= 2N: the tile width in pairs (masked past 2N)
    BLOCK_T: tl.constexpr,  # tokens per program
):
    # cos and sin of every pair angle of BLOCK_T flat tokens n = b * S + s, in the pair order
    # of geo_rope_pair_angles (ray pairs, then pose pairs): the table a kernel that rotates one
    # head at a time reads instead of forming each angle once per head. int64 offsets (B S D/2
    # may pass 2^31).
    offs_n = tl.program_id(0).to(tl.int64) * BLOCK_T + tl.arange(0, BLOCK_T)
    tok_mask = offs_n < n_tokens
    cos, sin = geo_rope_cos_sin(rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, offs_n,
                                tok_mask, S, L, N, stride_rb, stride_rs, stride_rc, stride_pb,
                                stride_pv, stride_pc, stride_rf, stride_pf, PAIRS, False)
    p = tl.arange(0, PAIRS)
    offs = offs_n[:, None] * (2 * N) + p[None, :]
    mask = tok_mask[:, None] & (p < 2 * N)[None, :]
    tl.store(cos_ptr + offs, cos, mask=mask)
    tl.store(sin_ptr + offs, sin, mask=mask)
