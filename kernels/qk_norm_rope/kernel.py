"""The fused per-head RMSNorm + rotary kernels: one read and one write of q and k forward, one
read of q, k and their gradients and one write of dq, dk backward.

Per token and head of ``x`` (q or k), weight ``w`` ``(D,)``, pairs ``(x1, x2)`` of channels
``(c1(p), c2(p))`` turning by ``theta_p``:

    r = rsqrt(mean(x^2) + eps),  n = w x r,  (y1, y2) = (n1 cos - n2 sin, n1 sin + n2 cos)

Backward with ``g = dL/dy``: ``dn = R(-theta) g`` (the transposed rotation), ``u = w dn``,

    dx = r u - r^3 x (u . x) / D,    dw = sum over tokens and heads of dn x r

(``dr/dx = -r^3 x / D``). Worked check, D = 2, w = 1, eps = 0, x = (3, 4), theta = 0: r = 1 /
sqrt(12.5), and with g = (1, 0): u . x = 3, dx = r (1, 0) - r^3 (3, 4) 3 / 2 = (0.1810, -0.1358),
orthogonal to x, as the gradient of a scale-invariant map must be.

A program owns ``BLOCK_T`` consecutive flat tokens and walks the heads of q, then of k,
``BLOCK_H`` at a time; a token's cos/sin are built once (from ``angles``, or from the
geometry when ``GEO``) and serve every head. Tiles are ``[BLOCK_T, BLOCK_H, P_POW2]`` pair
tiles: interleaved heads load as whole contiguous rows split into adjacent pairs; rotate-half
ones through the layout's channel map (``(p, p + D/2)`` of angle RoPE; Geo-RoPE's rotate-half
within each half). The backward writes per-program weight-gradient rows that the
launcher sums in a fixed order (deterministic, no atomics).
"""
import triton
import triton.language as tl

from ..geo_rope.rotation import geo_rope_pair_angles, geo_rope_token_rows, rotate_pairs

__all__ = ["qk_norm_rope_fwd_kernel", "qk_norm_rope_bwd_kernel"]


@triton.jit
def _pair_channels(HEAD_DIM: tl.constexpr, P_POW2: tl.constexpr, INTERLEAVED: tl.constexpr,
                   GEO: tl.constexpr):
    """``(c1, c2, ok)``: the channels of pair ``p`` (``[P_POW2]`` int64; past the head for
    padding pairs, which every access masks) and whether ``p`` is a real pair (``p < D/2``).
    Interleaved: ``(2p, 2p+1)``. Rotate-half: ``(p, p + D/2)`` for angles, ``(p, p + D/4)``
    then ``(p + D/4, p + D/2)`` within the ray and pose halves for Geo-RoPE
    (``paiworld.reference.geo_rope``)."""
    p = tl.arange(0, P_POW2)
    ok = p < HEAD_DIM // 2
    if INTERLEAVED:
        c1 = 2 * p
        c2 = c1 + 1
    elif GEO:
        N: tl.constexpr = HEAD_DIM // 4
        c1 = tl.where(p < N, p, p + N)
        c2 = c1 + N
    else:
        c1 = p
        c2 = p + HEAD_DIM // 2
    return c1.to(tl.int64), c2.to(tl.int64), ok


@triton.jit
def _token_cos_sin(angles_ptr, rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, offs_n,
                   tok_mask, pair_ok, S, L, stride_ab, stride_as, stride_ap, stride_rb,
                   stride_rs, stride_rc, stride_pb, stride_pv, stride_pc, stride_rf, stride_pf,
                   HEAD_DIM: tl.constexpr, P_POW2: tl.constexpr, GEO: tl.constexpr):
    """``(cos, sin)`` of every pair of the block's tokens, ``[T, 1, P_POW2]`` float32: from
    ``angles[b, s, p]``, or built from the geometry (ray pairs, then pose pairs)."""
    p = tl.arange(0, P_POW2)
    if GEO:
        ray_rows, pose_rows = geo_rope_token_rows(offs_n, S, L, stride_rb, stride_rs,
                                                  stride_pb, stride_pv)
        theta = geo_rope_pair_angles(rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr,
                                     ray_rows, pose_rows, p, tok_mask, HEAD_DIM // 4, stride_rc,
                                     stride_pc, stride_rf, stride_pf)
    else:
        rows = _token_rows(offs_n, S, stride_ab, stride_as)
        theta = tl.load(angles_ptr + rows[:, None] + p.to(tl.int64)[None, :] * stride_ap,
                        mask=tok_mask[:, None] & pair_ok[None, :], other=0.0).to(tl.float32)
    return tl.cos(theta)[:, None, :], tl.sin(theta)[:, None, :]


@triton.jit
def _token_rows(offs_n, S, stride_b, stride_s):
    """``[T]`` int64 offsets of the block's flat tokens ``n = b S + s`` in a tensor of batch
    stride ``stride_b`` and token stride ``stride_s`` (computed once, outside the head loops)."""
    b = offs_n // S
    return b * stride_b + (offs_n - b * S) * stride_s


@triton.jit
def _head_rows(token_rows, h0, stride_h, BLOCK_H: tl.constexpr):
    """``[T, BLOCK_H, 1]`` int64 offsets of heads ``h0 ..`` of the block's tokens."""
    offs_h = (h0 + tl.arange(0, BLOCK_H)).to(tl.int64)
    return token_rows[:, None, None] + offs_h[None, :, None] * stride_h


@triton.jit
def _pair_weights(w_ptr, c1, c2, pair_ok):
    """The norm weight at each pair's two channels, ``[1, 1, P_POW2]`` float32 each."""
    w1 = tl.load(w_ptr + c1, mask=pair_ok, other=0.0).to(tl.float32)
    w2 = tl.load(w_ptr + c2, mask=pair_ok, other=0.0).to(tl.float32)
    return w1[None, None, :], w2[None, None, :]


@triton.jit
def _token_block(angles_ptr, rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, n_tokens, S, L,
                 stride_ab, stride_as, stride_ap, stride_rb, stride_rs, stride_rc, stride_pb,
                 stride_pv, stride_pc, stride_rf, stride_pf, HEAD_DIM: tl.constexpr,
                 P_POW2: tl.constexpr, BLOCK_T: tl.constexpr, INTERLEAVED: tl.constexpr,
                 GEO: tl.constexpr):
    """What both kernels start from: ``(offs_n, tok_mask, c1, c2, pair_ok, cos, sin)``, the
    program's ``BLOCK_T`` flat tokens (int64) and which are real, the pair channels
    (``_pair_channels``) and the tokens' cos/sin (``_token_cos_sin``)."""
    offs_n = tl.program_id(0).to(tl.int64) * BLOCK_T + tl.arange(0, BLOCK_T).to(tl.int64)
    tok_mask = offs_n < n_tokens
    c1, c2, pair_ok = _pair_channels(HEAD_DIM, P_POW2, INTERLEAVED, GEO)
    cos, sin = _token_cos_sin(angles_ptr, rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr,
                              offs_n, tok_mask, pair_ok, S, L, stride_ab, stride_as, stride_ap,
                              stride_rb, stride_rs, stride_rc, stride_pb, stride_pv, stride_pc,
                              stride_rf, stride_pf, HEAD_DIM, P_POW2, GEO)
    return offs_n, tok_mask, c1, c2, pair_ok, cos, sin


@triton.jit
def _head_mask(tok_mask, h0, H, BLOCK_H: tl.constexpr):
    """``[T, BLOCK_H, 1]``: real tokens and heads ``h0 .. h0 + BLOCK_H`` that exist."""
    return tok_mask[:, None, None] & ((h0 + tl.arange(0, BLOCK_H)) < H)[None, :, None]


@triton.jit
def _load_pairs(ptr, rows, c1, c2, stride_d, th_mask, pair_ok, HEAD_DIM: tl.constexpr,
                P_POW2: tl.constexpr, INTERLEAVED: tl.constexpr):
    """``(x1, x2)``, each ``[T, BLOCK_H, P_POW2]`` float32 (0 where masked). Interleaved: one
    contiguous ``[.., 2 P_POW2]`` load split into its adjacent pairs (vector loads); otherwise
    one load per half through the channel map (contiguous runs)."""
    if INTERLEAVED:
        d = tl.arange(0, 2 * P_POW2)
        x = tl.load(ptr + rows + d.to(tl.int64)[None, None, :] * stride_d,
                    mask=th_mask & (d < HEAD_DIM)[None, None, :], other=0.0).to(tl.float32)
        x1, x2 = tl.split(tl.reshape(x, x.shape[:-1] + [P_POW2, 2]))
    else:
        mask = th_mask & pair_ok[None, None, :]
        x1 = tl.load(ptr + rows + c1[None, None, :] * stride_d, mask=mask, other=0.0)
        x2 = tl.load(ptr + rows + c2[None, None, :] * stride_d, mask=mask, other=0.0)
        x1, x2 = x1.to(tl.float32), x2.to(tl.float32)
    return x1, x2


@triton.jit
def _store_pairs(ptr, rows, y1, y2, c1, c2, th_mask, pair_ok, HEAD_DIM: tl.constexpr,
                 P_POW2: tl.constexpr, INTERLEAVED: tl.constexpr):
    """Store pairs where ``_load_pairs`` reads them, in a contiguous ``(.., D)`` row layout."""
    dtype = ptr.dtype.element_ty
    if INTERLEAVED:
        d = tl.arange(0, 2 * P_POW2)
        y = tl.reshape(tl.join(y1, y2), y1.shape[:-1] + [2 * P_POW2])
        tl.store(ptr + rows + d.to(tl.int64)[None, None, :], y.to(dtype),
                 mask=th_mask & (d < HEAD_DIM)[None, None, :])
    else:
        mask = th_mask & pair_ok[None, None, :]
        tl.store(ptr + rows + c1[None, None, :], y1.to(dtype), mask=mask)
        tl.store(ptr + rows + c2[None, None, :], y2.to(dtype), mask=mask)


@triton.jit
def _inv_rms(x1, x2, eps, HEAD_DIM: tl.constexpr):
    """``[T, BLOCK_H, 1]`` float32 ``rsqrt(mean(x^2) + eps)`` (padding pairs load as 0)."""
    ms = (tl.sum(x1 * x1, 2) + tl.sum(x2 * x2, 2)) / HEAD_DIM
    return tl.rsqrt(ms + eps)[:, :, None]


@triton.jit
def _norm_rotate_heads(x_ptr, w_ptr, out_ptr, offs_n, tok_mask, c1, c2, pair_ok, cos, sin,
                       S, H, stride_xb, stride_xs, stride_xh, stride_xd, eps,
                       HEAD_DIM: tl.constexpr, P_POW2: tl.constexpr, BLOCK_H: tl.constexpr,
                       INTERLEAVED: tl.constexpr):
    """Forward over every head of one tensor: ``y = R(theta) (w x r)`` into the contiguous
    ``(B, S, H, D)`` output."""
    w1, w2 = _pair_weights(w_ptr, c1, c2, pair_ok)
    x_tokens = _token_rows(offs_n, S, stride_xb, stride_xs)
    o_tokens = offs_n * H * HEAD_DIM  # the contiguous output
    h0 = 0
    while h0 < H:  # steps in order: the forward reaches copy speed without pipelining
        x_rows = _head_rows(x_tokens, h0, stride_xh, BLOCK_H)
        o_rows = _head_rows(o_tokens, h0, HEAD_DIM, BLOCK_H)
        th_mask = _head_mask(tok_mask, h0, H, BLOCK_H)
        x1, x2 = _load_pairs(x_ptr, x_rows, c1, c2, stride_xd, th_mask, pair_ok, HEAD_DIM,
                             P_POW2, INTERLEAVED)
        r = _inv_rms(x1, x2, eps, HEAD_DIM)
        y1, y2 = rotate_pairs(x1 * r * w1, x2 * r * w2, cos, sin)
        _store_pairs(out_ptr, o_rows, y1, y2, c1, c2, th_mask, pair_ok, HEAD_DIM, P_POW2,
                     INTERLEAVED)
        h0 += BLOCK_H


@triton.jit
def qk_norm_rope_fwd_kernel(
    # pointers
    q_ptr, k_ptr, q_w_ptr, k_w_ptr, q_out_ptr, k_out_ptr,
    angles_ptr, rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr,  # angles, or the geometry
    # sizes (L: tokens per view, for the pose of a token)
    n_tokens, S, L, H_q, H_k,
    # strides (elements)
    stride_qb, stride_qs, stride_qh, stride_qd,
    stride_kb, stride_ks, stride_kh, stride_kd,
    stride_ab, stride_as, stride_ap,   # stride_ab 0 broadcasts one batch of angles
    stride_rb, stride_rs, stride_rc,
    stride_pb, stride_pv, stride_pc,
    stride_rf, stride_pf,
    # scalars
    eps,
    # meta-parameters
    HEAD_DIM: tl.constexpr,     # D: the norm's mean and the output row width
    P_POW2: tl.constexpr,       # next power of two >= D/2: the pair tile width
    BLOCK_T: tl.constexpr,      # tokens per program; their cos/sin serve every head
    BLOCK_H: tl.constexpr,      # heads per loop step
    INTERLEAVED: tl.constexpr,  # pair layout: (2p, 2p+1), else the rotation's rotate-half
    GEO: tl.constexpr,          # angles from the geometry (Geo-RoPE), else from angles_ptr
):
    offs_n, tok_mask, c1, c2, pair_ok, cos, sin = _token_block(
        angles_ptr, rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, n_tokens, S, L, stride_ab,
        stride_as, stride_ap, stride_rb, stride_rs, stride_rc, stride_pb, stride_pv, stride_pc,
        stride_rf, stride_pf, HEAD_DIM, P_POW2, BLOCK_T, INTERLEAVED, GEO)
    _norm_rotate_heads(q_ptr, q_w_ptr, q_out_ptr, offs_n, tok_mask, c1, c2, pair_ok, cos, sin,
                       S, H_q, stride_qb, stride_qs, stride_qh, stride_qd, eps, HEAD_DIM,
                       P_POW2, BLOCK_H, INTERLEAVED)
    _norm_rotate_heads(k_ptr, k_w_ptr, k_out_ptr, offs_n, tok_mask, c1, c2, pair_ok, cos, sin,
                       S, H_k, stride_kb, stride_ks, stride_kh, stride_kd, eps, HEAD_DIM,
                       P_POW2, BLOCK_H, INTERLEAVED)


@triton.jit
def _norm_rotate_heads_bwd(x_ptr, w_ptr, g_ptr, dx_ptr, dw_ptr, offs_n, tok_mask, c1, c2,
                           pair_ok, cos, sin, S, H, stride_xb, stride_xs, stride_xh, stride_xd,
                           stride_gb, stride_gs, stride_gh, stride_gd, eps,
                           HEAD_DIM: tl.constexpr, P_POW2: tl.constexpr, BLOCK_T: tl.constexpr,
                           BLOCK_H: tl.constexpr, INTERLEAVED: tl.constexpr,
                           STAGES: tl.constexpr):
    """Backward over every head of one tensor: dx into the contiguous ``(B, S, H, D)`` output,
    and this program's row of the weight gradient at ``dw_ptr`` (``(D,)`` float32)."""
    w1, w2 = _pair_weights(w_ptr, c1, c2, pair_ok)
    # The weight gradient accumulates elementwise over the head steps and is reduced over the
    # tile's tokens and heads once, after the loop: a reduction across the tile's warps costs a
    # shared-memory round trip and barriers, once per program rather than once per step.
    dw1 = tl.zeros([BLOCK_T, BLOCK_H, P_POW2], dtype=tl.float32)
    dw2 = tl.zeros([BLOCK_T, BLOCK_H, P_POW2], dtype=tl.float32)
    x_tokens = _token_rows(offs_n, S, stride_xb, stride_xs)
    g_tokens = _token_rows(offs_n, S, stride_gb, stride_gs)
    o_tokens = offs_n * H * HEAD_DIM  # the contiguous dx
    for h0 in tl.range(0, H, BLOCK_H, num_stages=STAGES):
        x_rows = _head_rows(x_tokens, h0, stride_xh, BLOCK_H)
        g_rows = _head_rows(g_tokens, h0, stride_gh, BLOCK_H)
        o_rows = _head_rows(o_tokens, h0, HEAD_DIM, BLOCK_H)
        th_mask = _head_mask(tok_mask, h0, H, BLOCK_H)
        g1, g2 = _load_pairs(g_ptr, g_rows, c1, c2, stride_gd, th_mask, pair_ok, HEAD_DIM,
                             P_POW2, INTERLEAVED)
        dn1, dn2 = rotate_pairs(g1, g2, cos, -sin)
        x1, x2 = _load_pairs(x_ptr, x_rows, c1, c2, stride_xd, th_mask, pair_ok, HEAD_DIM,
                             P_POW2, INTERLEAVED)
        r = _inv_rms(x1, x2, eps, HEAD_DIM)
        u1, u2 = dn1 * w1, dn2 * w2
        ux = (tl.sum(u1 * x1, 2) + tl.sum(u2 * x2, 2))[:, :, None] / HEAD_DIM
        r3 = r * r * r
        _store_pairs(dx_ptr, o_rows, r * u1 - r3 * x1 * ux, r * u2 - r3 * x2 * ux, c1, c2,
                     th_mask, pair_ok, HEAD_DIM, P_POW2, INTERLEAVED)
        dw1 += dn1 * x1 * r
        dw2 += dn2 * x2 * r
    tl.store(dw_ptr + c1, tl.sum(tl.sum(dw1, 0), 0), mask=pair_ok)
    tl.store(dw_ptr + c2, tl.sum(tl.sum(dw2, 0), 0), mask=pair_ok)


@triton.jit
def qk_norm_rope_bwd_kernel(
    # pointers (dq_w / dk_w: (programs, D) float32 rows of the weight gradients)
    q_ptr, k_ptr, q_w_ptr, k_w_ptr, gq_ptr, gk_ptr, dq_ptr, dk_ptr, dq_w_ptr, dk_w_ptr,
    angles_ptr, rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr,
    # sizes
    n_tokens, S, L, H_q, H_k,
    # strides (elements)
    stride_qb, stride_qs, stride_qh, stride_qd,
    stride_kb, stride_ks, stride_kh, stride_kd,
    stride_gqb, stride_gqs, stride_gqh, stride_gqd,
    stride_gkb, stride_gks, stride_gkh, stride_gkd,
    stride_ab, stride_as, stride_ap,
    stride_rb, stride_rs, stride_rc,
    stride_pb, stride_pv, stride_pc,
    stride_rf, stride_pf,
    # scalars
    eps,
    # meta-parameters (as the forward)
    HEAD_DIM: tl.constexpr, P_POW2: tl.constexpr, BLOCK_T: tl.constexpr,
    BLOCK_H: tl.constexpr, INTERLEAVED: tl.constexpr, GEO: tl.constexpr,
    STAGES: tl.constexpr,       # head steps in flight: later steps' loads issued ahead
):
    offs_n, tok_mask, c1, c2, pair_ok, cos, sin = _token_block(
        angles_ptr, rays_ptr, pose_ptr, ray_freqs_ptr, pose_freqs_ptr, n_tokens, S, L, stride_ab,
        stride_as, stride_ap, stride_rb, stride_rs, stride_rc, stride_pb, stride_pv, stride_pc,
        stride_rf, stride_pf, HEAD_DIM, P_POW2, BLOCK_T, INTERLEAVED, GEO)
    pid = tl.program_id(0).to(tl.int64)  # this program's row of the weight gradients
    _norm_rotate_heads_bwd(q_ptr, q_w_ptr, gq_ptr, dq_ptr, dq_w_ptr + pid * HEAD_DIM, offs_n,
                           tok_mask, c1, c2, pair_ok, cos, sin, S, H_q, stride_qb, stride_qs,
                           stride_qh, stride_qd, stride_gqb, stride_gqs, stride_gqh, stride_gqd,
                           eps, HEAD_DIM, P_POW2, BLOCK_T, BLOCK_H, INTERLEAVED, STAGES)
    _norm_rotate_heads_bwd(k_ptr, k_w_ptr, gk_ptr, dk_ptr, dk_w_ptr + pid * HEAD_DIM, offs_n,
                           tok_mask, c1, c2, pair_ok, cos, sin, S, H_k, stride_kb, stride_ks,
                           stride_kh, stride_kd, stride_gkb, stride_gks, stride_gkh, stride_gkd,
                           eps, HEAD_DIM, P_POW2, BLOCK_T, BLOCK_H, INTERLEAVED, STAGES)
