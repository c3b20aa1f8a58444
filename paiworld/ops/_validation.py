"""Input checks shared by the public ops: clear ``TypeError``/``ValueError`` naming the argument."""
from __future__ import annotations

import functools
import math

import torch

from paiworld._dtypes import GEOMETRY_DTYPES, TOKEN_DTYPES, dtype_names
from paiworld.geometry import geo_rope_frequencies

__all__ = ["MAX_HEAD_DIM", "check_tensor", "check_same_device", "check_int", "check_bool",
           "check_tokens", "check_num_views", "check_like", "check_kv", "check_groups",
           "check_geometry", "resolve_geometry",
           "check_no_geometry_given", "check_anchor_range", "check_features", "check_beta"]

MAX_HEAD_DIM = 256


def check_tensor(name: str, x, ndim: int, dtypes, layout: str) -> None:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() != ndim:
        raise ValueError(f"{name} must have shape {layout} ({ndim} dims), got {tuple(x.shape)}")
    if x.dtype not in dtypes:
        raise TypeError(f"{name} must have dtype in ({dtype_names(dtypes)}), got {x.dtype}")


def check_same_device(ref_name: str, ref: torch.Tensor, **others) -> None:
    for name, t in others.items():
        if t is not None and t.device != ref.device:
            raise ValueError(f"{name} is on {t.device} but {ref_name} is on {ref.device}")


def check_int(name: str, value, minimum: int) -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return value


def check_bool(name: str, value) -> None:
    if not isinstance(value, bool):
        raise TypeError(f"{name} must be a bool, got {type(value).__name__}")


def check_tokens(name: str, x) -> None:
    """``x`` is ``(B, S, H, D)`` of a token dtype with ``0 < D <= 256`` and ``D % 4 == 0``."""
    check_tensor(name, x, 4, TOKEN_DTYPES, "(B, S, H, D)")
    D = x.shape[-1]
    if D % 4 != 0 or D == 0:
        raise ValueError(f"{name}: head dim D must be a positive multiple of 4, got D={D}")
    if D > MAX_HEAD_DIM:
        raise ValueError(f"{name}: head dim D must be <= {MAX_HEAD_DIM}, got D={D}")


def check_num_views(num_views, S: int) -> None:
    check_int("num_views", num_views, 1)
    if S % num_views != 0:
        raise ValueError(f"S={S} tokens must be a multiple of num_views={num_views} (S = V * L)")


def check_like(name: str, x, ref_name: str, ref: torch.Tensor) -> None:
    """``x`` is a token tensor with the shape, dtype and device of ``ref`` (checked already)."""
    check_tensor(name, x, 4, TOKEN_DTYPES, "(B, S, H, D)")
    if x.shape != ref.shape:
        raise ValueError(f"{name} must have the shape of {ref_name} {tuple(ref.shape)}, "
                         f"got {tuple(x.shape)}")
    if x.dtype != ref.dtype:
        raise TypeError(f"{name} must have the dtype of {ref_name} ({ref.dtype}), got {x.dtype}")
    check_same_device(ref_name, ref, **{name: x})


def check_kv(k, v, q: torch.Tensor) -> None:
    """k and v are ``(B, S, H_kv, D)`` token tensors of one shape, q's dtype and device, with
    ``H_kv`` dividing q's ``H`` (GQA/MQA; ``H_kv = H`` is plain multi-head)."""
    B, S, H, D = q.shape
    for name, x in (("k", k), ("v", v)):
        check_tensor(name, x, 4, TOKEN_DTYPES, "(B, S, H_kv, D)")
        if (x.shape[0], x.shape[1], x.shape[3]) != (B, S, D) or x.shape[2] == 0 \
                or H % x.shape[2] != 0:
            raise ValueError(f"{name} must have shape (B, S, H_kv, D) with B, S, D of q "
                             f"{tuple(q.shape)} and H_kv dividing H={H}, got {tuple(x.shape)}")
        if x.dtype != q.dtype:
            raise TypeError(f"{name} must have the dtype of q ({q.dtype}), got {x.dtype}")
        check_same_device("q", q, **{name: x})
    if v.shape != k.shape:
        raise ValueError(f"v must have the shape of k {tuple(k.shape)}, got {tuple(v.shape)}")


def check_groups(group_size, group_mask, causal_groups, q: torch.Tensor) -> bool:
    """The group mask of attention over ``q (B, S, H, D)``: ``group_size`` None or an int
    dividing S (needed by ``group_mask`` and ``causal_groups``), ``group_mask`` None or bool
    ``(G, G)`` / ``(B, G, G)`` on q's device, ``causal_groups`` a bool. True when anything is
    masked."""
    check_bool("causal_groups", causal_groups)
    masked = group_mask is not None or causal_groups
    if group_size is None:
        if masked:
            raise ValueError("group_mask and causal_groups need group_size (tokens per group)")
        return False
    B, S = q.shape[:2]
    check_int("group_size", group_size, 1)
    if S % group_size != 0:
        raise ValueError(f"group_size={group_size} must divide S={S}")
    if group_mask is None:
        return masked
    G = S // group_size
    if not isinstance(group_mask, torch.Tensor):
        raise TypeError(f"group_mask must be a torch.Tensor, got {type(group_mask).__name__}")
    if group_mask.dtype != torch.bool:
        raise TypeError(f"group_mask must have dtype torch.bool, got {group_mask.dtype}")
    if tuple(group_mask.shape) not in ((G, G), (B, G, G)):
        raise ValueError(f"group_mask must have shape (G, G) = {(G, G)} or (B, G, G) = "
                         f"{(B, G, G)} for S={S} and group_size={group_size}, got "
                         f"{tuple(group_mask.shape)}")
    check_same_device("q", q, group_mask=group_mask)
    return True


def check_geometry(x_name: str, x: torch.Tensor, rays, pose, ray_freqs, pose_freqs,
                   num_views: int) -> None:
    """Geo-RoPE geometry for tokens ``x (B, S, H, D)``: rays ``(B or 1, S, 3)``, pose
    ``(B or 1, V, 12)``, frequencies ``(D/4,)``, float32/float64, on ``x``'s device."""
    B, S, _, D = x.shape
    check_tensor("rays", rays, 3, GEOMETRY_DTYPES, "(B, S, 3)")
    if rays.shape[0] not in (1, B) or tuple(rays.shape[1:]) != (S, 3):
        raise ValueError(f"rays must have shape (B, S, 3) = {(B, S, 3)} or {(1, S, 3)} to match "
                         f"{x_name}, got {tuple(rays.shape)}")
    check_tensor("pose", pose, 3, GEOMETRY_DTYPES, "(B, V, 12)")
    if pose.shape[0] not in (1, B) or tuple(pose.shape[1:]) != (num_views, 12):
        raise ValueError(f"pose must have shape (B, num_views, 12) = {(B, num_views, 12)} or "
                         f"{(1, num_views, 12)}, got {tuple(pose.shape)}")
    for name, f in (("ray_freqs", ray_freqs), ("pose_freqs", pose_freqs)):
        check_tensor(name, f, 1, GEOMETRY_DTYPES, "(D/4,)")
        if f.shape[0] != D // 4:
            raise ValueError(f"{name} must have shape (D/4,) = ({D // 4},) for D={D}, "
                             f"got {tuple(f.shape)}")
    check_same_device(x_name, x, rays=rays, pose=pose, ray_freqs=ray_freqs,
                      pose_freqs=pose_freqs)


def resolve_geometry(x_name: str, x: torch.Tensor, rays, pose, ray_freqs, pose_freqs,
                     num_views: int):
    """The geometry of a Geo-RoPE op on ``x (B, S, H, D)``, validated: None when all four are
    None, else ``(rays (B, S, 3), pose (B, V, 12), ray_freqs, pose_freqs)`` with a batch of 1
    broadcast to ``B`` (a stride-0 view, no copy) and, when both frequency tensors are None,
    ``paiworld.geo_rope_frequencies(D)`` on ``x``'s device."""
    if rays is None and pose is None:
        check_no_geometry_given(ray_freqs=ray_freqs, pose_freqs=pose_freqs)
        return None
    if rays is None or pose is None:
        raise ValueError("rays and pose must be given together (or both left None)")
    if ray_freqs is None and pose_freqs is None:
        ray_freqs, pose_freqs = (geo_rope_frequencies(x.shape[-1], device=x.device)
                                 if torch.compiler.is_compiling()
                                 else _default_frequencies(x.shape[-1], x.device))
    elif ray_freqs is None or pose_freqs is None:
        raise ValueError("ray_freqs and pose_freqs must be given together (or both None for "
                         "the defaults)")
    check_geometry(x_name, x, rays, pose, ray_freqs, pose_freqs, num_views)
    B = x.shape[0]
    return rays.expand(B, -1, -1), pose.expand(B, -1, -1), ray_freqs, pose_freqs


@functools.lru_cache(maxsize=64)
def _default_frequencies(head_dim: int, device: torch.device) -> tuple[torch.Tensor, ...]:
    """``geo_rope_frequencies(head_dim)`` on ``device``, built once per head dim and device:
    building them copies from the host, which waits for the device's queued work, so each
    call would leave the GPU idle until the host caught up. Built as ordinary tensors (outside
    inference mode and autograd) so any later call may save them for its backward; nothing
    writes to them (the ops only read their frequencies)."""
    with torch.inference_mode(False), torch.no_grad():
        return geo_rope_frequencies(head_dim, device=device)


def check_no_geometry_given(**given) -> None:
    extra = [name for name, value in given.items() if value is not None]
    if extra:
        raise ValueError(f"{', '.join(extra)} given without rays and pose: pass rays and pose "
                         "for Geo-RoPE, or leave all geometry None for plain attention")


def check_anchor_range(anchors: torch.Tensor, M: int) -> None:
    """``0 <= anchors < M``; a sync in eager mode, an async device assert under compile."""
    if anchors.numel() == 0:
        return
    ok = (anchors.min() >= 0) & (anchors.max() < M)
    if torch.compiler.is_compiling():
        torch._assert_async(ok, f"anchors must lie in [0, M={M})")
    elif not bool(ok):
        raise ValueError(f"anchors must lie in [0, M={M}), got values in "
                         f"[{int(anchors.min())}, {int(anchors.max())}]")


def check_features(f_model, f_teacher, ndim: int, layout: str) -> None:
    """Relation-loss features: ``f_model`` and ``f_teacher`` of ``layout`` (``ndim`` dims), one
    shape but the channel dim, one device; the teacher a constant (no grad)."""
    check_tensor("f_model", f_model, ndim, TOKEN_DTYPES, layout)
    check_tensor("f_teacher", f_teacher, ndim, TOKEN_DTYPES, layout)
    if f_teacher.shape[:-1] != f_model.shape[:-1]:
        raise ValueError(f"f_teacher must match f_model in all but the channel dim: "
                         f"{tuple(f_teacher.shape)} vs {tuple(f_model.shape)}")
    check_same_device("f_model", f_model, f_teacher=f_teacher)
    if f_teacher.requires_grad:
        raise ValueError("f_teacher requires grad: the teacher is a constant (frozen); pass "
                         "f_teacher.detach() or compute it under torch.no_grad()")


def check_beta(beta) -> None:
    """The SmoothL1 threshold: a finite real ``>= 0``."""
    if not isinstance(beta, (int, float)) or isinstance(beta, bool):
        raise TypeError(f"beta must be a float, got {type(beta).__name__}")
    # Comparisons, not math.isfinite: torch.compile folds them for constants and guards them
    # for symbolic floats (dynamic=True); NaN fails both.
    if not (-math.inf < beta < math.inf and beta >= 0):
        raise ValueError(f"beta must be finite and >= 0, got {beta}")
