"""Group masks in the Gluon attention kernels (sm_90): the table entries of a tile's groups,
the pair test applied to a score tile, and the row statistics of queries that see no key.

Tokens come in groups of ``group_size``; a ``(G, G)`` int8 table (one batch entry's slice of
the ``(B or 1, G, G)`` contiguous table of ``..attention.blocks``) has ``table[i, j] != 0``
when the queries of group i may attend to the keys of group j. A kernel's tile is ``[ROWS,
COLS]`` in a distributed layout (the wgmma accumulator layout of its S tile, or of S^T): rows
are tokens ``row0 .. row0 + ROWS`` and columns tokens ``col0 .. col0 + COLS`` of one sequence
of ``S`` tokens. In the forward and the dQ kernel rows are queries and columns keys; in the
dK/dV kernel rows are keys and columns queries (``ROWS_ARE_KEYS``: the table is read
transposed). Tokens at or past S (zero-filled TMA rows, a partial last block) are never
allowed, so the pair test is also the tile's tail bound.

``groups`` is ``(table, group_size, G)``: the int8 pointer to this batch entry's table, the
tokens per group and the group count (``G * group_size == S``).

The test walks the column groups the tile touches (``SPAN`` of them at most, a constexpr from
``column_span``): for each, one table entry per row (``[ROWS]`` int8 loads in the rows' slice
layout, a few per thread) and, on the tile, a compare of the column against the group's
bounds and a select. No ``[ROWS, COLS]`` gather and no mask tile is held: the tile itself is
rewritten, so the registers of a wgmma pipeline stage are not crowded. ``SPAN`` up to
``UNROLLED_SPAN`` unrolls the walk; a larger one (narrow groups) walks the groups the tile
touches in a loop. The unrolled walk's entries depend only on the tile's position, so the
kernels load them (``tile_entries``) before waiting for the tile's operands and apply them
after its product (``mask_tile_with``): the loads' latency then overlaps the wait and the
wgmma instead of following them.

Masked scores are -inf; a row with no allowed column yet keeps its running max at -inf, so
the online softmax subtracts ``finite_max(m)`` (0 for such rows) and never forms
``-inf - -inf``; its l stays 0, and ``row_stats`` gives it ``lse = -inf`` and a divisor of 1
(out = 0, never NaN). A backward that subtracts a stored lse must do the same for lse = -inf
rows (``finite_max(lse)``: their scores are all -inf, so p = 0). NaN scores of allowed pairs go
through unchanged.
"""
import torch
from triton.experimental import gluon
from triton.experimental.gluon import language as gl

from .._launch import cdiv
from .tile_ops import LN2

__all__ = ["UNROLLED_SPAN", "check_groups", "column_span", "row_lists", "listed_counts",
           "listed_row", "every_block", "partial_block", "listed_block", "group_entries",
           "tile_entries", "mask_tile", "mask_tile_with", "finite_max", "row_stats"]

UNROLLED_SPAN = 2  # the most column groups per tile whose walk is unrolled (more spill)


def check_groups(q, groups) -> None:
    """Host side: asserts that ``groups`` (or None) is a group mask of tokens like q ``(B, S,
    H, D)``: an int8 ``(B or 1, G, G)`` contiguous table on q's device and an int group size
    with ``G * group_size == S``."""
    if groups is None:
        return
    table, group_size = groups
    B, S = q.shape[:2]
    assert isinstance(group_size, int) and group_size > 0, group_size
    assert table.dtype == torch.int8 and table.is_contiguous(), (table.dtype, table.stride())
    assert table.dim() == 3 and table.shape[0] in (1, B), table.shape
    assert table.shape[1] == table.shape[2] == S // group_size, (table.shape, S, group_size)
    assert S % group_size == 0 and table.device == q.device, (S, group_size, table.device)


def column_span(group_size: int, cols: int) -> int:
    """Host side: the ``SPAN`` constexpr of tiles ``cols`` columns wide starting at multiples of
    ``cols``: the most groups such a tile touches (``cdiv(cols - 1, group_size) + 1``), or 0
    when that is more than ``UNROLLED_SPAN`` (the walk then loops)."""
    span = cdiv(cols - 1, group_size) + 1
    return span if span <= UNROLLED_SPAN else 0


@gluon.jit
def row_lists(block_map, b, stride_b, row, n_cols):
    """``lists``: where row block ``row`` of batch ``b`` keeps its lists in a block map
    (``..attention.blocks``; int32 pointer, batch stride ``stride_b``, 0 when shared; ``n_cols``
    loop blocks): ``(its kind-0 list, the length of a list)``, the kind-1 list one length
    further."""
    width = 1 + n_cols
    return block_map + b.to(gl.int64) * stride_b + row * (2 * width), width


@gluon.jit
def listed_counts(lists):
    """``(n_every, n)`` of a row's ``lists``: how many of its blocks are fully allowed and how
    many are listed in all."""
    every, width = lists
    n_every = gl.load(every)
    return n_every, n_every + gl.load(every + width)


@gluon.jit
def listed_row(block_map, b, stride_b, row, n_cols):
    """``(lists, n_every, n)`` of row block ``row`` (``row_lists``, ``listed_counts``): item
    ``i < n`` of its walk is ``listed_block(lists, n_every, i)``."""
    lists = row_lists(block_map, b, stride_b, row, n_cols)
    n_every, n = listed_counts(lists)
    return lists, n_every, n


@gluon.jit
def every_block(lists, i):
    """The loop block of the row's ``i``-th fully allowed block."""
    return gl.load(lists[0] + 1 + i)


@gluon.jit
def partial_block(lists, i):
    """The loop block of the row's ``i``-th partly allowed block."""
    every, width = lists
    return gl.load(every + width + 1 + i)


@gluon.jit
def listed_block(lists, n_every, i):
    """The loop block of item ``i`` of a row's walk (``listed_row``): the fully allowed blocks
    first (items ``0 .. n_every - 1``), then the partly allowed ones."""
    every, width = lists
    return gl.load(every + 1 + i + (i >= n_every).to(gl.int32) * (width - n_every))


@gluon.jit
def group_entries(groups, rows, g, ROWS_ARE_KEYS: gl.constexpr):
    """``[ROWS]`` int8 in the layout of ``rows``: the table entry of each row token's group
    against column group ``g`` (``table[row group, g]``; ``table[g, row group]`` with
    ``ROWS_ARE_KEYS``), 0 where the row is at or past S or ``g >= G``.

    Args:
        groups: ``(table, group_size, G)`` (module docstring).
        rows: ``[ROWS]`` int32 row tokens (e.g. ``SliceLayout(1, acc_layout)``).
        g: int32 scalar, a column group (any, even past the table).
    """
    table, group_size, G = groups
    ok = (rows < G * group_size) & (g < G)
    if ROWS_ARE_KEYS:
        at = table + g * G + rows // group_size
    else:
        at = table + (rows // group_size) * G + g
    return gl.load(at, mask=ok, other=0)


@gluon.jit
def _apply_group(x, cols, g, entries, fill, group_size):
    """``x`` with ``fill`` at the columns of group ``g`` whose rows' ``entries`` (their
    ``group_entries`` against ``g``) are 0."""
    in_g = gl.expand_dims((cols >= g * group_size) & (cols < (g + 1) * group_size), 0)
    return gl.where(in_g & gl.expand_dims(entries == 0, 1), fill, x)


@gluon.jit
def _mask_group(x, rows, cols, g, fill, groups, ROWS_ARE_KEYS: gl.constexpr):
    """``x`` with ``fill`` at the columns of group ``g`` whose rows may not attend to it."""
    return _apply_group(x, cols, g, group_entries(groups, rows, g, ROWS_ARE_KEYS), fill,
                        groups[1])


@gluon.jit
def tile_entries(groups, row0, col0, ROWS: gl.constexpr, layout: gl.constexpr,
                 SPAN: gl.constexpr, ROWS_ARE_KEYS: gl.constexpr):
    """``(e0, e1)``: the table entries the unrolled pair test (``SPAN`` 1 or 2) of a tile of
    ``ROWS`` rows in ``layout`` at ``(row0, col0)`` reads, ``[ROWS]`` int8 each
    (``group_entries`` against its first and second column groups; ``e1`` is ``e0`` when SPAN
    is 1). Loaded before the tile's product is waited for, so their latency overlaps it
    (``mask_tile_with``)."""
    gl.static_assert((SPAN == 1) | (SPAN == 2), "an unrolled walk (UNROLLED_SPAN)")
    rows = row0 + gl.arange(0, ROWS, layout=gl.SliceLayout(1, layout))
    first = col0 // groups[1]
    e0 = group_entries(groups, rows, first, ROWS_ARE_KEYS)
    if SPAN == 2:
        e1 = group_entries(groups, rows, first + 1, ROWS_ARE_KEYS)
    else:
        e1 = e0
    return e0, e1


@gluon.jit
def mask_tile_with(x, entries, groups, col0, fill, SPAN: gl.constexpr):
    """``mask_tile`` of the unrolled walk (``SPAN`` 1 or 2) with its table entries loaded
    ahead (``tile_entries`` of the same tile)."""
    layout: gl.constexpr = x.type.layout
    COLS: gl.constexpr = x.shape[1]
    group_size = groups[1]
    cols = col0 + gl.arange(0, COLS, layout=gl.SliceLayout(0, layout))
    first = col0 // group_size
    x = _apply_group(x, cols, first, entries[0], fill, group_size)
    if SPAN == 2:
        x = _apply_group(x, cols, first + 1, entries[1], fill, group_size)
    return x


@gluon.jit
def mask_tile(x, groups, row0, col0, fill, SPAN: gl.constexpr, ROWS_ARE_KEYS: gl.constexpr):
    """The tile ``x`` (``[ROWS, COLS]``, any dtype and distributed layout; rows and columns as
    the module docstring says) with ``fill`` where its pair is not allowed or either token is
    at or past S; same shape, dtype and layout.

    Args:
        groups: ``(table, group_size, G)``.
        row0, col0: int32 first row and column tokens; col0 a multiple of ``COLS`` when
            ``SPAN`` is nonzero.
        SPAN: ``column_span(group_size, COLS)``: the unrolled walk's length, or 0 (a loop).
    """
    layout: gl.constexpr = x.type.layout
    ROWS: gl.constexpr = x.shape[0]
    COLS: gl.constexpr = x.shape[1]
    if SPAN > 0:
        entries = tile_entries(groups, row0, col0, ROWS, layout, SPAN, ROWS_ARE_KEYS)
        x = mask_tile_with(x, entries, groups, col0, fill, SPAN)
    else:
        group_size = groups[1]
        rows = row0 + gl.arange(0, ROWS, layout=gl.SliceLayout(1, layout))
        cols = col0 + gl.arange(0, COLS, layout=gl.SliceLayout(0, layout))
        for g in range(col0 // group_size, (col0 + COLS - 1) // group_size + 1):
            x = _mask_group(x, rows, cols, g, fill, groups, ROWS_ARE_KEYS)
    return x


@gluon.jit
def finite_max(m):
    """The running row max ``m`` (float32, any shape) with -inf (a row with no allowed column
    yet) replaced by 0: what ``2^(t - m)`` and ``2^(m_old - m)`` subtract, so that a row of
    -inf scores gives 0 and not NaN."""
    return gl.where(m == float("-inf"), 0.0, m)


@gluon.jit
def row_stats(m, l):
    """``(lse, l')`` of rows with base-2 running max ``m`` and sum ``l`` (float32 ``[ROWS]``):
    the natural-log lse ``ln2 (m + log2 l)`` and the divisor of ``out = o / l'``; a row with
    no allowed column (l == 0) gets lse = -inf and l' = 1, so its out (o = 0) is 0."""
    empty = l == 0.0
    l = gl.where(empty, 1.0, l)
    lse = gl.where(empty, float("-inf"), (m + gl.log2(l)) * LN2)
    return lse, l
