"""Launchers of the attention kernels: no autograd; inputs validated by ``paiworld.ops``.

``attention_forward`` rotates what the tile policy says outside the kernel (k, or q and k for
wide heads, by the Geo-RoPE kernel) and launches the forward on the descriptor (TMA) path or
the pointer path; ``attention_backward`` launches delta, dK/dV and dQ. Both take an
``AttentionTiles`` (default: ``attention_tiles`` for their inputs). Where the Gluon kernels
for sm_90 take the call (``.gluon_route``; default tiles and a positive scale, with or
without a group mask), the forward runs the Gluon forward (Geo-RoPE: k rotated by the Geo-RoPE
kernel, q by the Gluon kernel or with k, as ``gluon_route.rotates_q`` says), and the backward
the Gluon backward, whose dq and dk the Geo-RoPE kernel then rotates back; each side's outputs
are what the other reads.
"""
from __future__ import annotations

import functools

import torch
import triton
from triton.tools.tensor_descriptor import TensorDescriptor

from paiworld._dtypes import KERNEL_TOKEN_DTYPES

from .._interpreter import patch_interpreter_loops
from .._launch import LOG2E, MAX_GRID_YZ, cdiv, device_guard, tma_addressable
from .._target import target_of
from ..geo_rope.launch import geo_rope_forward
from . import gluon_route
from .blocks import mask_tensors, no_mask_tensors
from .backward import attention_delta_kernel, attention_dkdv_kernel, attention_dq_kernel
from .forward import attention_fwd_kernel
from .tiles import AttentionTiles, Tile, attention_tiles, tile_width

__all__ = ["attention_forward", "attention_backward", "uses_tma"]

_KERNELS = {"fwd": attention_fwd_kernel, "fwd_tma": attention_fwd_kernel,
            "dkdv": attention_dkdv_kernel, "dq": attention_dq_kernel}
# The forward's token arguments and the rows of their TMA boxes.
_FWD_TMA_ROWS = {"q_src": "BLOCK_M", "k_src": "BLOCK_N", "v_src": "BLOCK_N",
                 "out_dst": "BLOCK_M", "q_rot_dst": "BLOCK_M"}


def _fwd_tma_pre_hook(nargs) -> None:
    """Give the forward's descriptors the boxes of a tile: ``[1, rows, 1, D_PAD]``."""
    for name, rows in _FWD_TMA_ROWS.items():
        nargs[name].block_shape = [1, nargs[rows], 1, nargs["D_PAD"]]


def _bench(fn, quantiles):
    return triton.testing.do_bench(fn, warmup=10, rep=40, quantiles=quantiles)


@functools.cache
def _launchable(kind: str, candidates: tuple[Tile, ...]):
    """``(kernel, fixed meta-parameters)`` of ``kind`` ("fwd", "fwd_tma", "dkdv", "dq"): the
    raw kernel with its tile for one candidate, else an autotuner over the candidates (no
    fixed meta). With fixed meta the launcher sets the TMA boxes itself."""
    fn = _KERNELS[kind]
    patch_interpreter_loops()
    if len(candidates) == 1:
        ((bm, bn, warps, stages),) = candidates
        return fn, {"BLOCK_M": bm, "BLOCK_N": bn, "num_warps": warps, "num_stages": stages}
    hook = _fwd_tma_pre_hook if kind == "fwd_tma" else None
    configs = [triton.Config({"BLOCK_M": bm, "BLOCK_N": bn}, num_warps=w, num_stages=s,
                             pre_hook=hook) for bm, bn, w, s in candidates]
    # HAS_ROPE is in the key: the rotation's prologue/epilogue registers can change the winner;
    # so is the GQA ratio (the dK/dV loop over query heads). Masked launches take one tile
    # (``AttentionTiles.first_candidates``), so the mask needs no key.
    # The autotuner adds the dtypes of tensor arguments; descriptors have none, so float16 and
    # bfloat16 launches of the TMA path share one pick (same candidates, same speed).
    return triton.autotune(configs, key=["S", "HEAD_DIM", "HAS_ROPE", "KV_GROUP"],
                           do_bench=_bench)(fn), {}


def _dot_precision(dtype: torch.dtype) -> str:
    # float32 tokens: exact IEEE products (TF32 would drop 13 mantissa bits); 16-bit: tensor cores.
    return "ieee" if dtype == torch.float32 else "tf32"


def _unit_last(x: torch.Tensor) -> torch.Tensor:
    return x if x.stride(-1) == 1 else x.contiguous()


def _geometry_args(rays, pose, ray_freqs, pose_freqs, like: torch.Tensor):
    """Pointer and stride arguments of the geometry (dummies, never read, when it is None)."""
    if rays is None:
        return (like, like, like, like), (0,) * 8
    return ((rays, pose, ray_freqs, pose_freqs),
            (*rays.stride(), *pose.stride(), ray_freqs.stride(0), pose_freqs.stride(0)))


def uses_tma(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, tiles: AttentionTiles) -> bool:
    """Whether the forward of (rotated) q, k, v takes its tensor-descriptor path: the tiles
    allow it (``AttentionTiles.tma``) and every token tensor is TMA-addressable."""
    return tiles.tma and all(tma_addressable(x) for x in (q, k, v))


def _descriptor(x: torch.Tensor) -> TensorDescriptor:
    """Descriptor of a (B, S, H, D) tensor; ``_fwd_tma_pre_hook`` sets its box per tile."""
    return TensorDescriptor(x, list(x.shape), list(x.stride()), [1, 1, 1, x.shape[-1]])


def _rotate_pair(q, k, geo, in_place: bool = False):
    """``(q, k)`` rotated by the Geo-RoPE kernel (``geo``: its arguments after k): one launch,
    or two for GQA, where k has heads of its own count."""
    if k.shape == q.shape:
        return geo_rope_forward(q, k, *geo, in_place=in_place)
    return (geo_rope_forward(q, None, *geo, in_place=in_place)[0],
            geo_rope_forward(k, None, *geo, in_place=in_place)[0])


def _rotated_inputs(q, k, rays, pose, ray_freqs, pose_freqs, num_views, interleaved,
                    rotate_q: bool):
    """``(q_in, k_in)`` as the forward reads them: k rotated by the Geo-RoPE kernel, and q with
    it (one launch; two for GQA) when ``rotate_q`` (the forward does not rotate q itself); as
    given without geometry."""
    if rays is None:
        return q, k
    geo = (rays, pose, ray_freqs, pose_freqs, num_views, interleaved, False)
    if not rotate_q:
        return q, geo_rope_forward(k, None, *geo)[0]
    return _rotate_pair(q, k, geo)


def _forward_tokens(q_in, k_in, v, out, q_rot, store_q_rot: bool, tma: bool,
                    tiles: AttentionTiles, d_pad: int):
    """``(token arguments, kernel, meta)`` of the forward launch: tensor descriptors on the
    TMA path (one per argument: q, k, v may be one tensor, with boxes of their own; out
    stands in for q_rot when that is not stored), else the tensors themselves."""
    if not tma:
        kernel, meta = _launchable("fwd", tiles.fwd)
        return (q_in, k_in, v, out, q_rot if store_q_rot else out), kernel, meta
    kernel, meta = _launchable("fwd_tma", tiles.fwd_tma)
    o_desc = _descriptor(out)
    tokens = (_descriptor(q_in), _descriptor(k_in), _descriptor(v), o_desc,
              _descriptor(q_rot) if store_q_rot else o_desc)
    if meta:  # a fixed tile: no autotuner runs the pre-hook
        _fwd_tma_pre_hook({**dict(zip(_FWD_TMA_ROWS, tokens, strict=True)), **meta,
                           "D_PAD": d_pad})
    return tokens, kernel, meta


def _mask_args(groups, like: torch.Tensor, S: int, meta: dict, rows: str, cols: str,
               rows_are_keys: bool = False):
    """``(pointers, (group_size, G), batch strides, WIDE_GROUPS)`` of a kernel's group mask:
    the table and its block map for the kernel's tile (``meta[rows]`` x ``meta[cols]``
    tokens; keys ``meta["BLOCK_N"]``). ``groups`` is ``(table (B or 1, G, G) int8 contiguous,
    group_size)``, or None (``like`` stands in, never read)."""
    if groups is None:  # an autotuned launch has no fixed tile (``meta`` empty) and needs none
        return (*no_mask_tensors(like), False)
    return (*mask_tensors(groups, S, meta[rows], meta[cols], rows_are_keys),
            groups[1] >= meta["BLOCK_N"])


# The launches put heads on grid axis 1 (more than MAX_GRID_YZ are refused) and the batch on
# axis 2 (a larger B runs in chunks of MAX_GRID_YZ).
def _check_heads(H: int) -> None:
    if H > MAX_GRID_YZ:
        raise ValueError(f"q: the triton attention takes at most {MAX_GRID_YZ} heads, got {H}")


def _batch_chunks(B: int) -> list[slice]:
    return [slice(b, min(b + MAX_GRID_YZ, B)) for b in range(0, B, MAX_GRID_YZ)]


def _batch_slice(chunk: slice, tensors) -> list:
    """The batch ``chunk`` of each tensor (None stays None; an empty rotated q/k stays empty)."""
    return [t if t is None or t.dim() == 1 else t[chunk] for t in tensors]


def _groups_slice(chunk: slice, groups):
    """The batch ``chunk`` of a group mask (one shared table stays whole)."""
    if groups is None or groups[0].shape[0] == 1:
        return groups
    return groups[0][chunk], groups[1]


def _cat_batch(parts) -> torch.Tensor:
    """The chunks' outputs along the batch (empty ``(0,)`` placeholders stay one)."""
    return parts[0] if parts[0].dim() == 1 else torch.cat(parts)


def _gluon_may(softmax_scale: float, tiles) -> bool:
    """A call the Gluon kernels may take, tokens aside: the default tiles and a positive scale
    (``gluon_route`` says which tokens)."""
    return tiles is None and softmax_scale > 0


def _gluon_forward(q, k, v, rays, pose, ray_freqs, pose_freqs, num_views: int,
                   interleaved: bool, softmax_scale: float, keep: bool, groups):
    """``attention_forward`` by the Gluon kernel: with geometry, k rotated by the Geo-RoPE
    kernel and q by the attention kernel where ``gluon_route.rotates_q``, else both by the
    Geo-RoPE kernel first; the rotated q and k are kept when ``keep``."""
    if rays is not None and gluon_route.rotates_q(q, keep):
        geometry = (rays, pose, ray_freqs, pose_freqs, num_views, interleaved)
        out, lse = gluon_route.forward(q, k, v, softmax_scale, geometry, groups)
    else:
        q, k = _rotated_inputs(q, k, rays, pose, ray_freqs, pose_freqs, num_views, interleaved,
                               True)
        out, lse = gluon_route.forward(q, k, v, softmax_scale, groups=groups)
        if keep:
            return out, lse, q, k
    empty = torch.empty((0,), dtype=q.dtype, device=q.device)
    return out, lse, empty, empty.clone()


def _gluon_backward(dout, dlse, q_rot, k_rot, v, out, lse, rays, pose, ray_freqs, pose_freqs,
                    num_views: int, interleaved: bool, softmax_scale: float, groups):
    """``attention_backward`` by the Gluon kernel: with geometry, dq and dk turned back by the
    transposed rotation in its epilogues where ``gluon_route.rotates_grads``, else by the
    Geo-RoPE kernel in place after it."""
    geometry = None if rays is None else (rays, pose, ray_freqs, pose_freqs, num_views,
                                          interleaved)
    in_kernel = geometry is not None and gluon_route.rotates_grads(q_rot)
    dq, dk, dv = gluon_route.backward(dout, dlse, q_rot, k_rot, v, out, lse, softmax_scale,
                                      groups, geometry if in_kernel else None)
    if geometry is not None and not in_kernel:
        _rotate_pair(dq, dk, (*geometry, True), in_place=True)
    return dq, dk, dv


def attention_forward(q, k, v, rays, pose, ray_freqs, pose_freqs, num_views: int,
                      interleaved: bool, softmax_scale: float, save_rotated: bool,
                      tiles: AttentionTiles | None = None, groups=None):
    """Forward launches.

    Args:
        q: ``(B, S, H, D)``; k, v: ``(B, S, H_kv, D)`` with ``H_kv`` dividing ``H`` (GQA);
            float16/bfloat16/float32, one dtype, any strides.
        rays ``(B, S, 3)``, pose ``(B, V, 12)``, ray_freqs/pose_freqs ``(D/4,)`` (float32/64),
            or all None for plain attention.
        num_views: ``V``. interleaved: Geo-RoPE pair layout. softmax_scale: ``c`` (any finite).
        save_rotated: also return the rotated q and k (what the backward reads).
        tiles: default: the Gluon forward where it applies (module docstring), else
            ``attention_tiles(D, q.dtype, rays is not None, target_of(q.device))``.
        groups: ``(table, group_size)``: the int8 ``(B or 1, G, G)`` contiguous table of
            which group of ``group_size`` tokens attends to which; None: no mask.

    Returns:
        ``(out, lse, q_rot, k_rot)``: out ``(B, S, H, D)`` contiguous in q's dtype, lse
        ``(B, H, S)`` float32 (natural log; -inf where a query has no allowed key, whose out
        is 0), q_rot/k_rot (shapes of q and k) contiguous when ``save_rotated`` and geometry
        is given, else empty ``(0,)`` tensors.
    """
    assert q.dtype in KERNEL_TOKEN_DTYPES and k.dtype == v.dtype == q.dtype, q.dtype
    B, S, H, D = q.shape
    _check_heads(H)
    if B > MAX_GRID_YZ:
        parts = [attention_forward(*_batch_slice(b, (q, k, v, rays, pose)), ray_freqs,
                                   pose_freqs, num_views, interleaved, softmax_scale,
                                   save_rotated, tiles, _groups_slice(b, groups))
                 for b in _batch_chunks(B)]
        return tuple(_cat_batch(p) for p in zip(*parts))
    has_rope = rays is not None
    keep = has_rope and save_rotated
    if _gluon_may(softmax_scale, tiles) and gluon_route.forward_reads(q, k, v):
        return _gluon_forward(q, k, v, rays, pose, ray_freqs, pose_freqs, num_views,
                              interleaved, softmax_scale, keep, groups)
    if tiles is None:
        tiles = attention_tiles(D, q.dtype, has_rope, target_of(q.device))
    if groups is not None:
        tiles = tiles.first_candidates()
    q, k, v = _unit_last(q), _unit_last(k), _unit_last(v)
    out = torch.empty((B, S, H, D), dtype=q.dtype, device=q.device)
    lse = torch.empty((B, H, S), dtype=torch.float32, device=q.device)
    if B * S * H == 0:
        def empty(x):
            return torch.empty(x.shape if keep else (0,), dtype=q.dtype, device=q.device)
        return out, lse, empty(q), empty(k)
    in_kernel_rope = has_rope and tiles.rope_in_kernel
    store_q_rot = keep and in_kernel_rope
    q_rot = torch.empty((B, S, H, D) if store_q_rot else (0,), dtype=q.dtype, device=q.device)
    d_pad = tile_width(D)
    with device_guard(q):
        q_in, k_in = _rotated_inputs(q, k, rays, pose, ray_freqs, pose_freqs, num_views,
                                     interleaved, not tiles.rope_in_kernel)
        if keep and not in_kernel_rope:
            q_rot = q_in
        tma = uses_tma(q_in, k_in, v, tiles)
        tokens, kernel, meta = _forward_tokens(q_in, k_in, v, out, q_rot, store_q_rot, tma,
                                               tiles, d_pad)
        geo = (rays, pose, ray_freqs, pose_freqs) if in_kernel_rope else (None,) * 4
        geo_ptrs, geo_strides = _geometry_args(*geo, q)
        mask_ptrs, mask_sizes, mask_strides, wide = _mask_args(groups, q, S, meta, "BLOCK_M",
                                                               "BLOCK_N")
        grid = lambda m: (cdiv(S, m["BLOCK_M"]), H, B)  # noqa: E731
        kernel[grid](
            *tokens, lse, *geo_ptrs, *mask_ptrs,
            S, S // num_views, *mask_sizes,
            q_in.stride(0), q_in.stride(1), q_in.stride(2),
            k_in.stride(0), k_in.stride(1), k_in.stride(2),
            v.stride(0), v.stride(1), v.stride(2),
            out.stride(0), out.stride(1), out.stride(2),
            *geo_strides, *mask_strides,
            abs(softmax_scale) * LOG2E, -1.0 if softmax_scale < 0 else 1.0,
            HEAD_DIM=D, D_PAD=d_pad, HAS_ROPE=in_kernel_rope, INTERLEAVED=interleaved,
            SAVE_Q_ROT=store_q_rot, DOT_PRECISION=_dot_precision(q.dtype), USE_TMA=tma,
            HAS_MASK=groups is not None, KV_GROUP=H // k.shape[2], WIDE_GROUPS=wide, **meta,
        )
    k_rot = k_in if keep else torch.empty((0,), dtype=q.dtype, device=q.device)
    return out, lse, q_rot, k_rot


def attention_backward(dout, dlse, q_rot, k_rot, v, out, lse, rays, pose, ray_freqs,
                       pose_freqs, num_views: int, interleaved: bool, softmax_scale: float,
                       tiles: AttentionTiles | None = None, groups=None):
    """Backward launches: delta, dK/dV, dQ.

    Args:
        dout: ``(B, S, H, D)`` gradient of out. dlse: ``(B, H, S)`` gradient of lse, or None.
        q_rot, k_rot: the rotated q and k (``attention_forward(save_rotated=True)``; q and k
            themselves for plain attention). v, out: as in the forward. lse: ``(B, H, S)``.
        rays, pose, ray_freqs, pose_freqs, num_views, interleaved, softmax_scale: as forward.
        tiles: default: the Gluon backward where it applies (module docstring), else as forward.
        groups: the forward's group mask, or None.

    Returns:
        ``(dq, dk, dv)``, contiguous, shapes of q, k, v, in the tokens' dtype (gradients with
        respect to the unrotated q and k).
    """
    B, S, H, D = q_rot.shape
    _check_heads(H)
    if B > MAX_GRID_YZ:
        parts = [attention_backward(*_batch_slice(b, (dout, dlse, q_rot, k_rot, v, out, lse,
                                                      rays, pose)),
                                    ray_freqs, pose_freqs, num_views, interleaved,
                                    softmax_scale, tiles, _groups_slice(b, groups))
                 for b in _batch_chunks(B)]
        return tuple(torch.cat(p) for p in zip(*parts))
    if _gluon_may(softmax_scale, tiles) and gluon_route.backward_reads(
            dout, q_rot, k_rot, v, out, masked=groups is not None):
        return _gluon_backward(dout, dlse, q_rot, k_rot, v, out, lse, rays, pose, ray_freqs,
                               pose_freqs, num_views, interleaved, softmax_scale, groups)
    H_kv = k_rot.shape[2]
    dq = torch.empty((B, S, H, D), dtype=q_rot.dtype, device=q_rot.device)
    dk = torch.empty((B, S, H_kv, D), dtype=q_rot.dtype, device=q_rot.device)
    dv = torch.empty_like(dk)
    if B * S * H == 0:
        return dq, dk, dv
    has_rope = rays is not None
    dout, q_rot, k_rot, v = _unit_last(dout), _unit_last(q_rot), _unit_last(k_rot), _unit_last(v)
    d_pad = tile_width(D)
    if tiles is None:
        tiles = attention_tiles(D, q_rot.dtype, has_rope, target_of(q_rot.device))
    if groups is not None:
        tiles = tiles.first_candidates()
    delta = torch.empty((B, H, S), dtype=torch.float32, device=q_rot.device)
    if dlse is not None:
        dlse = dlse.to(torch.float32).contiguous()
    geo_ptrs, geo_strides = _geometry_args(rays, pose, ray_freqs, pose_freqs, q_rot)
    common = dict(HEAD_DIM=D, D_PAD=d_pad, HAS_ROPE=has_rope, INTERLEAVED=interleaved,
                  DOT_PRECISION=_dot_precision(q_rot.dtype), HAS_MASK=groups is not None,
                  KV_GROUP=H // H_kv)
    strides = (q_rot.stride(0), q_rot.stride(1), q_rot.stride(2),
               k_rot.stride(0), k_rot.stride(1), k_rot.stride(2),
               v.stride(0), v.stride(1), v.stride(2),
               dout.stride(0), dout.stride(1), dout.stride(2))
    scales = (softmax_scale * LOG2E, softmax_scale)
    with device_guard(q_rot):
        attention_delta_kernel[(cdiv(S, tiles.delta_rows), H, B)](
            out, dout, dlse if dlse is not None else delta, delta, S,
            out.stride(0), out.stride(1), out.stride(2),
            dout.stride(0), dout.stride(1), dout.stride(2),
            HEAD_DIM=D, D_PAD=d_pad, BLOCK_M=tiles.delta_rows, HAS_DLSE=dlse is not None,
            num_warps=4,
        )
        kernel, meta = _launchable("dkdv", tiles.dkdv)
        mask_ptrs, mask_sizes, mask_strides, wide = _mask_args(groups, q_rot, S, meta, "BLOCK_N",
                                                         "BLOCK_M", rows_are_keys=True)
        kernel[lambda m: (cdiv(S, m["BLOCK_N"]), H_kv, B)](
            q_rot, k_rot, v, dout, lse, delta, dk, dv, *geo_ptrs, *mask_ptrs, S, S // num_views,
            *mask_sizes, *strides, dk.stride(0), dk.stride(1), dk.stride(2), *geo_strides,
            *mask_strides, *scales, WIDE_GROUPS=wide, **common, **meta,
        )
        kernel, meta = _launchable("dq", tiles.dq)
        mask_ptrs, mask_sizes, mask_strides, wide = _mask_args(groups, q_rot, S, meta, "BLOCK_M",
                                                         "BLOCK_N")
        kernel[lambda m: (cdiv(S, m["BLOCK_M"]), H, B)](
            q_rot, k_rot, v, dout, lse, delta, dq, *geo_ptrs, *mask_ptrs, S, S // num_views,
            *mask_sizes, *strides, dq.stride(0), dq.stride(1), dq.stride(2), *geo_strides,
            *mask_strides, *scales, WIDE_GROUPS=wide, **common, **meta,
        )
    return dq, dk, dv

