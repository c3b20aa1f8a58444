"""Time the Gluon attention backward's modes and tiles against the Triton backward and cuDNN on
an sm_90 GPU, and print the table.

    python -m benchmarks.tune_attention_gluon_backward

At B 8, H 40, S 3600, D 128 and B 16, H 16, S 3072, D 64 (bf16, plain attention: q and k
given rotated), from one Gluon forward's out and lse: the Gluon backward in its
warp-specialised and single-partition modes with a few tile variants of
``gluon_backward_tiles``, the Triton backward (``attention_backward``) and SDPA cuDNN's
backward through autograd, as medians (``benchmarks.harness.time_ms``); each row's largest
difference of dq, dk and dv to the Triton backward's, relative to its largest value (a broken
tile shows there). With Geo-RoPE (3 views, q and k given rotated): the warp-specialised
backward turning dq and dk back itself (with the dQ reduction the float32 dQ sum as it is cast,
dk in the epilogue or, where the angles do not fit, by a Geo-RoPE pass over dk; with the dQ
kernel both in the epilogues), with the default tiles, with them but dk turned back by a
Geo-RoPE pass where their dK/dV kernel would hold the angles (``dk_epilogue=False``: at D 64),
with the dQ kernel's tiles, and the single-partition mode at 64 rows per program (two
programs per multiprocessor), against the plain one followed by the Geo-RoPE kernel's inverse
rotation in place (the difference is to the latter).
``--rounds N`` times the rows in turn N times over, each keeping its fastest round (a clock or
thermal drift over the run then reaches every row alike), ``--only TEXT`` keeps the rows whose
names contain a TEXT (and the Triton and cuDNN rows), ``--skip TEXT`` drops those.
Not part of ``python -m benchmarks.run``: a hang of a new kernel would stop the whole run.
The winner goes into ``kernels/attention_gluon/backward_tiles.py``.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools

import torch

from benchmarks import bench_geo_rope
from benchmarks.harness import relative_difference, time_ms
from paiworld.kernels._target import target_of
from paiworld.kernels.attention import launch as triton_launch
from paiworld.kernels.attention.tiles import attention_tiles

# name -> fields of the default ``GluonBackwardTiles`` replaced (``dataclasses.replace``).
# ws: the default sums dQ in the dK/dV kernel, split between the parts (2 slots); against it
# the split with 3 slots (D 64 only: at D 128 it does not fit), the reduction in column chunks
# (one per step at D 64, two at D 128) with 2 and 3 slots, and the dQ kernel with its own
# slots (3 at D 128, 2 at D 64) and with 2. "pipelined" (one partition) runs the dQ kernel.
# A variant whose tiles equal an earlier row's of its mode is not timed again.
VARIANTS = {"ws": {"": {}, " 3 stages": {"dkdv_stages": 3},
                   " dq chunks": {"dq_split": False},
                   " dq chunks 3 stages": {"dq_split": False, "dkdv_stages": 3}},
            "pipelined": {"": {}, " 3 stages": {"dkdv_stages": 3, "dq_stages": 3},
                          " dq 128 keys": {"dq_block_n": 128},
                          " dq 64 keys": {"dq_block_n": 64}}}
# ws with the dQ kernel: the tiles of calls whose dQ is not summed (``reducible=False``), fields
# replaced.
DQ_KERNEL_VARIANTS = {" dq kernel": {}, " dq kernel 2 stages": {"dkdv_stages": 2, "dq_stages": 2}}
# Variants of the single-partition mode only: 64 resident rows per program (4 warps), so two
# programs share a multiprocessor (their sm_90 compiles stay under 256 registers per thread
# and half the shared memory; with Geo-RoPE's angles at D 128, with one slot), each one's
# first loads and epilogue beside the other's loop. Timed with Geo-RoPE too.
PIPELINED_VARIANTS = {" 64 rows": {"dkdv_block_n": 64, "dq_block_m": 64},
                      " 64 rows 1 stage": {"dkdv_block_n": 64, "dq_block_m": 64,
                                           "dkdv_stages": 1, "dq_stages": 1}}
SHAPES = ((8, 3600, 40, 128), (16, 3072, 16, 64))


def _variants(D: int, dtype: torch.dtype, S: int):
    """``(mode + name, tiles)`` of every plain row at head dim ``D``, each distinct tile set
    once (the first name that gives it)."""
    from paiworld.kernels.attention_gluon.backward_tiles import gluon_backward_tiles

    dq_kernel = gluon_backward_tiles(D, dtype, S, reducible=False)
    pipelined = gluon_backward_tiles(D, dtype, S, "pipelined")
    named = [("ws" + name, dataclasses.replace(gluon_backward_tiles(D, dtype, S), **fields))
             for name, fields in VARIANTS["ws"].items()]
    named += [("ws" + name, dataclasses.replace(dq_kernel, **fields))
              for name, fields in DQ_KERNEL_VARIANTS.items()]
    named += [("pipelined" + name, dataclasses.replace(pipelined, **fields))
              for name, fields in {**VARIANTS["pipelined"], **PIPELINED_VARIANTS}.items()]
    rows = {}  # tiles -> the first name
    for name, tiles in named:
        rows.setdefault(tiles, name)
    return [(name, tiles) for tiles, name in rows.items()]


def _versus(got, want, against: str) -> str:
    """The largest difference of dq, dk and dv to ``want``'s, relative to its largest value."""
    return f"  rel. diff to {against} {relative_difference(got, want):.1e}"


def _cudnn_backward(q, k, v, dout, scale):
    from torch.nn.attention import SDPBackend, sdpa_kernel

    qh, kh, vh = (x.transpose(1, 2).detach().requires_grad_() for x in (q, k, v))
    with sdpa_kernel([SDPBackend.CUDNN_ATTENTION]):
        out = torch.nn.functional.scaled_dot_product_attention(qh, kh, vh, scale=scale)
    g = dout.transpose(1, 2)
    return lambda: torch.autograd.grad(out, (qh, kh, vh), g, retain_graph=True)


def geo_rope_backwards(q, k, v, dout, out, lse, scale):
    """``(epilogue, rotation_pass)``: the ws Gluon backward of q and k given rotated (3 views
    of random geometry), dq and dk turned back by Geo-RoPE in the kernels
    (``epilogue(tiles)``), or by the Geo-RoPE kernel after it (``rotation_pass(tiles)``; both
    default to the launcher's tiles)."""
    from paiworld.kernels.attention_gluon.backward_launch import gluon_attention_backward
    from paiworld.kernels.geo_rope.launch import geo_rope_forward

    B, S, H, D = q.shape
    V = 3
    geo = bench_geo_rope._inputs(B, V, S // V, 1, D, q.dtype, q.device, packed=False)[2]
    geometry = (*geo, V, True)

    def epilogue(tiles=None):
        return gluon_attention_backward(dout, q, k, v, out, lse, scale, tiles=tiles,
                                        geometry=geometry)

    def rotation_pass(tiles=None):
        dq, dk, dv = gluon_attention_backward(dout, q, k, v, out, lse, scale, tiles=tiles)
        geo_rope_forward(dq, dk, *geometry, True, in_place=True)
        return dq, dk, dv
    return epilogue, rotation_pass


def _geo_rope_rows(q, k, v, dout, out, lse, scale, keep):
    """``{name: (fn, difference text)}`` of the rows whose names ``keep`` accepts: the
    Geo-RoPE backward turning dq and dk back itself (module docstring) with the default tiles,
    with them but dk turned back by a pass (``dk_epilogue=False``, where the default's dK/dV
    kernel holds the angles), with the dQ kernel's (``reducible=False``) and with the
    single-partition tiles of
    ``PIPELINED_VARIANTS`` (each where it fits), and the default one followed by a Geo-RoPE
    pass (the difference is to it)."""
    from paiworld.kernels.attention_gluon.backward_tiles import gluon_backward_tiles

    epilogue, rotation_pass = geo_rope_backwards(q, k, v, dout, out, lse, scale)
    D, S = q.shape[-1], q.shape[1]
    default = gluon_backward_tiles(D, q.dtype, S)
    pipelined = gluon_backward_tiles(D, q.dtype, S, "pipelined")
    # the epilogue rows' tiles (None: the default); "dk by a pass" only where the default's
    # dK/dV kernel holds the angles (else it is the default)
    dk_pass = ({"ws + Geo-RoPE, dk by a pass": dataclasses.replace(default, dk_epilogue=False)}
               if default.dkdv_holds_angles(D, q.element_size()) else {})
    epilogue_tiles = {
        "ws + Geo-RoPE, epilogue": None, **dk_pass,
        "ws dq kernel + Geo-RoPE, epilogue": gluon_backward_tiles(D, q.dtype, S,
                                                                  reducible=False),
        **{f"pipelined{name} + Geo-RoPE, epilogue": dataclasses.replace(pipelined, **fields)
           for name, fields in PIPELINED_VARIANTS.items()}}
    fns = {name: functools.partial(epilogue, tiles) for name, tiles in epilogue_tiles.items()
           if keep(name) and (tiles is None or _fits(tiles, q, True, name))}
    if keep("ws, then Geo-RoPE kernel"):
        fns["ws, then Geo-RoPE kernel"] = rotation_pass
    want = rotation_pass() if fns else None
    return {name: (fn, "" if fn is rotation_pass else _versus(fn(), want, "the pass"))
            for name, fn in fns.items()}


def _fits(tiles, q, rope: bool, name: str) -> bool:
    """Whether ``tiles`` fit sm_90 for tokens like ``q`` (``rope``: with Geo-RoPE's angles);
    if not, says that row ``name`` is skipped."""
    try:
        tiles.check(q.shape[-1], q.element_size(), rope)
    except AssertionError:  # over the shared memory or registers of sm_90
        B, S, H, D = q.shape
        print(f"B{B} S{S} H{H} D{D} {name}: tiles do not fit, skipped")
        return False
    return True


def _kept(name: str, only, skip) -> bool:
    """Whether row ``name`` is timed: it contains a text of ``only`` (or ``only`` is empty)
    and none of ``skip``."""
    return ((not only or any(text in name for text in only))
            and not any(text in name for text in skip))


def _fastest_rounds(rows, device, rounds: int) -> dict[str, float]:
    """``{name: ms}``: every row's callable timed once per round, rows in turn, keeping each
    row's fastest round."""
    times: dict[str, float] = {}
    for _ in range(rounds):
        for name, (fn, _) in rows.items():
            times[name] = min(time_ms(fn, device), times.get(name, float("inf")))
    return times


def main(argv=None) -> None:
    from paiworld.kernels.attention_gluon.backward_launch import gluon_attention_backward
    from paiworld.kernels.attention_gluon.launch import gluon_attention_forward

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip", nargs="*", default=(), metavar="TEXT",
                        help="leave out the rows whose names contain TEXT")
    parser.add_argument("--only", nargs="*", default=(), metavar="TEXT",
                        help="keep only the rows whose names contain TEXT (and triton, cudnn)")
    parser.add_argument("--rounds", type=int, default=1,
                        help="time the rows in turn this many times, each keeping its fastest")
    args = parser.parse_args(argv)
    keep = functools.partial(_kept, only=args.only, skip=args.skip)
    lines = [torch.cuda.get_device_name()]
    for B, S, H, D in SHAPES:
        q, k, v, dout = (torch.randn(B, S, H, D, device="cuda", dtype=torch.bfloat16)
                         for _ in range(4))
        scale = D ** -0.5
        out, lse = gluon_attention_forward(q, k, v, scale)
        # Explicit tiles keep the Triton kernels (the default routes to the Gluon backward).
        triton_tiles = attention_tiles(D, q.dtype, False, target_of(q.device))
        triton_bwd = lambda: triton_launch.attention_backward(  # noqa: E731
            dout, None, q, k, v, out, lse, None, None, None, None, 1, False, scale,
            triton_tiles)
        want = triton_bwd()
        rows = {"triton": (triton_bwd, _versus(want, want, "triton")),
                "cudnn": (_cudnn_backward(q, k, v, dout, scale), "")}
        for name, tiles in _variants(D, q.dtype, S):
            if not keep(name) or not _fits(tiles, q, False, name):
                continue

            def gluon_bwd(tiles=tiles):
                return gluon_attention_backward(dout, q, k, v, out, lse, scale, tiles=tiles)
            rows[name] = (gluon_bwd, _versus(gluon_bwd(), want, "triton"))
        rows.update(_geo_rope_rows(q, k, v, dout, out, lse, scale, keep))
        times = _fastest_rounds(rows, q.device, args.rounds)
        for name, (_, diff_text) in rows.items():
            lines.append(f"B{B} S{S} H{H} D{D} {name:26s} {times[name]:8.3f} ms  "
                         f"{times['cudnn'] / times[name]:5.2f}x cuDNN{diff_text}")
            print(lines[-1], flush=True)
    print("\n=== Gluon attention backward ===")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
