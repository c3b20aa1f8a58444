"""The online softmax of one key block of the Gluon attention forward (sm_90), with its masks,
and the forward's epilogue: what a consumer warpgroup does between its two wgmmas
(``forward.py`` says where) and after its last one.

A step takes raw scores ``s = q k^T`` (float32, the wgmma accumulator layout) and the running
row max ``m`` and sum ``l`` (base 2, ``qk_scale = c log2(e)``):

    m' = max(m, qk_scale * rowmax(s)),  p = 2^(qk_scale s - m'),  alpha = 2^(m - m'),
    l' = alpha l + rowsum(p)

masking the scores first (``NO_MASK``: nothing; ``TAIL_MASK``: keys at or past S; ``PAIR_MASK
+ SPAN``: those and the pairs a group mask forbids, ``masks.py``). The epilogue writes ``lse =
ln(2) (m + log2(l))`` and ``out = o / l``.

Every exp2 runs on the special-function unit: computing a share of them as a polynomial on the
FMA pipe measured slower on sm_90 at D 64 and 128 (``benchmarks/RESULTS.md``).
"""
from triton.experimental import gluon
from triton.experimental.gluon import language as gl
from triton.experimental.gluon.language.nvidia.hopper import fence_async_shared, tma

from .masks import finite_max, mask_tile, mask_tile_with, row_stats, tile_entries
from .tile_ops import LN2, box_tile, keys_below, operand

__all__ = ["NO_MASK", "TAIL_MASK", "PAIR_MASK", "softmax_step", "with_entries", "epilogue"]

# softmax_step's masks: none, keys past S, or (PAIR_MASK + SPAN) masks.py's pair test.
NO_MASK, TAIL_MASK, PAIR_MASK = gl.constexpr(0), gl.constexpr(1), gl.constexpr(2)


@gluon.jit
def softmax_step(s, m_i, l_i, qk_scale, start_n, S, mask, MASKED: gl.constexpr,
                 s_layout: gl.constexpr, o_layout: gl.constexpr, dtype: gl.constexpr):
    """One key block of the online softmax: ``(p, alpha, m', l')`` for raw scores ``s``
    (q k^T, float32), with p in the token dtype as the A operand of the P V wgmma and alpha in
    the rows of the O accumulator. ``MASKED``: ``TAIL_MASK``: keys at or past S get -inf
    (block 0 and a partial last block; full blocks, ``NO_MASK``, skip the compare and
    select); ``PAIR_MASK + SPAN``: so do the pairs the mask forbids (``mask``: ``(groups,
    row0)``, ``masks.py``; for an unrolled walk, SPAN > 0, ``(groups, row0, entries)`` with
    its table entries loaded ahead: ``with_entries``), and rows with no allowed key yet
    subtract 0, not their -inf max."""
    if MASKED >= PAIR_MASK:
        if MASKED > PAIR_MASK:
            groups, row0, entries = mask
            s = mask_tile_with(s, entries, groups, start_n, float("-inf"), MASKED - PAIR_MASK)
        else:
            groups, row0 = mask
            s = mask_tile(s, groups, row0, start_n, float("-inf"), 0, False)
        m_new = gl.maximum(m_i, gl.max(s, axis=1) * qk_scale)
        m_use = finite_max(m_new)
    else:
        if MASKED == TAIL_MASK:
            s = keys_below(s, start_n, S, s_layout)
        m_new = gl.maximum(m_i, gl.max(s, axis=1) * qk_scale)
        m_use = m_new
    p = gl.exp2(s * qk_scale - gl.expand_dims(m_use, 1))
    alpha = gl.exp2(m_i - m_use)
    l_new = l_i * alpha + gl.sum(p, axis=1)
    p = operand(p, o_layout, dtype)
    alpha = gl.convert_layout(alpha, gl.SliceLayout(1, o_layout))
    return p, alpha, m_new, l_new


@gluon.jit
def with_entries(mask, start_n, SPAN: gl.constexpr, s_layout: gl.constexpr,
                 ROWS: gl.constexpr):
    """``(groups, row0, entries)``: ``mask`` (``(groups, row0)``) with the table entries of the
    unrolled pair test (``SPAN`` > 0) of keys ``start_n ..`` loaded; called before a step waits
    for K and its turn, so their latency is off the path from S to the softmax."""
    groups, row0 = mask
    return groups, row0, tile_entries(groups, row0, start_n, ROWS, s_layout, SPAN, False)


@gluon.jit
def epilogue(o, m_i, l_i, q_box, o_desc, lse_ptr, b, h, H, row0, S,
             s_layout: gl.constexpr, o_layout: gl.constexpr, HAS_MASK: gl.constexpr):
    """lse of the rows below S, and out = o / l through the Q box's shared memory and one TMA
    store (rows past S dropped by the hardware), issued, not waited for: the caller's
    ``tma.store_wait`` comes before the box is written again and before the program ends;
    ``HAS_MASK``: ``masks.row_stats``."""
    ROWS: gl.constexpr = q_box.shape[1]
    rows = row0 + gl.arange(0, ROWS, layout=gl.SliceLayout(1, s_layout))
    if HAS_MASK:
        lse, l_i = row_stats(m_i, l_i)
    else:
        lse = (m_i + gl.log2(l_i)) * LN2
    gl.store(lse_ptr + (b.to(gl.int64) * H + h) * S + rows, lse, mask=rows < S)
    inv_l = gl.convert_layout(1.0 / l_i, gl.SliceLayout(1, o_layout))
    out = o * gl.expand_dims(inv_l, 1)
    box_tile(q_box).store(out.to(o_desc.dtype))
    fence_async_shared()
    tma.async_copy_shared_to_global(o_desc, [b, row0, h, 0], q_box)
