"""Tile policy of the Gluon attention forward: block shapes, ring depth, warps and register
budgets, for one problem.

``gluon_attention_tiles`` builds a ``GluonAttentionTiles`` from the head dim, the token dtype
and the sequence length; the launcher takes it as an argument (default: built for its inputs),
so tuning and report tools pass their own.

Constraints the numbers follow (sm_90: 227 KiB of shared memory and 64 K registers per block):

- Each consumer warpgroup owns 64 query rows (one m64 wgmma row block per warp quad), so its
  S tile costs ``BLOCK_N / 2`` float32 registers per thread, the O accumulator ``D / 2``, and
  P (16-bit, register operand) ``BLOCK_N / 4`` twice over (the one in flight and the next).
- Gluon tensors have power-of-two shapes, so ``BLOCK_N`` is 64 or 128 (not 176).
- Shared memory: the Q tiles (two sets for the persistent kernel) plus ``stages`` K and V
  boxes; the ring holds no more slots than there are key blocks (short sequences then fit two
  programs per multiprocessor).
- Warp specialisation: warps and registers are handed out per warpgroup, so the 1-warp
  producer takes a whole warpgroup's registers at ``producer_regs``; the consumers share the
  rest, in multiples of 8 per thread; ``maxnreg`` is the launch's per-thread budget over all
  warpgroups, from which the default partition (consumer 0) gets what the workers leave.

Choices (bf16 at B 8, H 40, S 3600, D 128 and B 16, H 16, S 3072, D 64, the fastest of the
candidates measured on sm_90: ring depth 2-4, ping-pong on/off, 2 or 3 consumers, BLOCK_N
64/128): D 128 takes 2 consumers at 240 registers with a 2-slot ring and ping-pong (a third
consumer would spill at 160); D 64 takes 3 consumers at 160 registers with a 3-slot ring and
ping-pong (softmax-heavier per product, so three warpgroups hide it better than two); D 128
full attention runs the persistent kernel (``gluon_attention_tiles`` says where). The
Geo-RoPE of the Q tiles (``HAS_ROPE``) takes the same tiles: its registers are live only
before the key loop, which sets the budget (ptxas starts to spill at the same consumer budget
with and without it).
"""
from __future__ import annotations

import dataclasses
import functools

import torch

from .._launch import cdiv

__all__ = ["GluonAttentionTiles", "gluon_attention_tiles", "REGISTERS", "SMEM",
           "ROWS_PER_WARPGROUP", "register_split", "maxnreg"]

# The sm_90 budgets both Gluon tile policies (forward, backward) follow.
REGISTERS = 64 * 1024  # per block
SMEM = 227 * 1024      # per block
ROWS_PER_WARPGROUP = 64


@dataclasses.dataclass(frozen=True)
class GluonAttentionTiles:
    """Launch choices of the Gluon attention forward (see the module docstring)."""

    consumers: int       # warpgroups computing (64 query rows each)
    block_n: int         # keys per step of the loop (the S tile's columns)
    stages: int          # slots of the K and V rings
    pingpong: bool       # consumers take turns issuing their wgmmas
    producer_regs: int   # registers per thread of the producer warpgroup (setmaxnreg)
    consumer_regs: int   # registers per thread of each consumer warpgroup (setmaxnreg)
    # one program per multiprocessor walking the tiles, its Q boxes double-buffered
    # (``forward_persistent.py``): full attention without a stored rotated q only
    persistent: bool = False

    @property
    def block_m(self) -> int:
        """Query rows per program."""
        return ROWS_PER_WARPGROUP * self.consumers

    @property
    def num_warps(self) -> int:
        """The launch's ``num_warps``: the default partition, one consumer warpgroup."""
        return 4

    @property
    def q_rows(self) -> int:
        """Rows of a Q (and out, q_rot) TMA box: one consumer's."""
        return ROWS_PER_WARPGROUP

    @property
    def maxnreg(self) -> int:
        """The per-thread register budget over all warpgroups (consumers + producer)."""
        return maxnreg(self.producer_regs, self.consumer_regs, self.consumers)

    def smem_bytes(self, D: int, itemsize: int) -> int:
        """Shared memory of the tiles: Q boxes (two sets when persistent), K and V rings
        (barriers not counted)."""
        q_sets = 2 if self.persistent else 1
        return (q_sets * self.block_m + 2 * self.stages * self.block_n) * D * itemsize


def register_split(consumers: int) -> tuple[int, int]:
    """``(producer_regs, consumer_regs)`` of a warp-specialised kernel with ``consumers``
    consumer warpgroups: the producer at the minimum that holds its loop, the consumers at the
    most that 64 K registers leave, a multiple of 8."""
    producer = 24
    return producer, (REGISTERS // 128 - producer) // consumers // 8 * 8


def maxnreg(producer_regs: int, consumer_regs: int, consumers: int) -> int:
    """The launch's per-thread register budget over the consumer and producer warpgroups."""
    return (producer_regs + consumers * consumer_regs) // (consumers + 1)


@functools.lru_cache(maxsize=256)
def gluon_attention_tiles(D: int, dtype: torch.dtype, S: int, group_size: int | None = None,
                          stores_q_rot: bool = False) -> GluonAttentionTiles:
    """The tiles for heads of width ``D`` (64 or 128), ``dtype`` tokens (bfloat16 or float16)
    and sequences of ``S`` tokens, with a group mask of ``group_size`` tokens per group (None:
    no mask), storing the rotated q or not (``stores_q_rot``). Groups narrower than a key
    block (a block then spans two or more groups, each walked by the pair test, ``masks.py``)
    take 2 consumers at D 64: at 3 the consumers' 160 registers spill.

    Persistent at D 128 for full attention without a stored rotated q, where the ring has
    more than one slot: measured faster than a program per tile on sm_90 at B 8, H 40, S 3600,
    with and without Geo-RoPE, and slower at D 64 (B 16, H 16, S 3072;
    ``benchmarks/bench_cross_view_attention.py``, "gluon persistent" rows). With a one-slot
    ring (S up to one key block) the per-tile grid fits two programs per multiprocessor, which
    a persistent grid of one per multiprocessor would give up."""
    assert D in (64, 128) and dtype in (torch.float16, torch.bfloat16), (D, dtype)
    block_n = 128
    if D == 128:
        consumers, stages, pingpong = 2, 2, True
    elif group_size is not None and group_size < block_n:
        consumers, stages, pingpong = 2, 3, True
    else:
        consumers, stages, pingpong = 3, 3, True
    n_blocks = max(1, cdiv(S, block_n))
    stages = min(stages, n_blocks)
    persistent = D == 128 and group_size is None and not stores_q_rot and stages > 1
    producer, consumer = register_split(consumers)
    tiles = GluonAttentionTiles(consumers=consumers, block_n=block_n, stages=stages,
                                pingpong=pingpong, producer_regs=producer,
                                consumer_regs=consumer, persistent=persistent)
    assert tiles.smem_bytes(D, 2) <= SMEM, tiles
    return tiles
