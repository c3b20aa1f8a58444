"""A vectorised ray caster in PyTorch: RGB and depth of ``Scenes`` for every view and frame.

Every pixel casts ``s x s`` rays (``SceneConfig.supersample``) through its sub-pixel centres
(``paiworld.camera_rays`` on the intrinsics scaled to the supersampled grid). A ray is
intersected analytically with every primitive of its frame at once (boxes: slab test in the
box's frame; spheres: the quadratic; upright cylinders: side quadratic plus caps) and with the
table plane ``z = 0``; the nearest hit wins. Shading is Lambertian with one directional light
plus ambient (view-independent, so a surface point has one colour in every view); the table is
a soft checkerboard (smooth enough to resample between views). Depth is the camera-frame
``z`` (OpenCV) of the centre ray's hit, exactly the depth that back-projects the pixel centre
``(u + 0.5, v + 0.5)`` through ``K``; rays that hit nothing get the sky colour and depth 0.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from paiworld.geometry import camera_rays, scale_intrinsics

from .scenes import BOX, CYLINDER, SPHERE, TABLE_HALF_EXTENT, SceneConfig, Scenes

__all__ = ["render"]

_LIGHT = F.normalize(torch.tensor([0.35, -0.45, 1.0]), dim=0)
_AMBIENT, _DIFFUSE = 0.38, 0.62
_SKY = (0.66, 0.78, 0.92)
_FLOOR = (0.42, 0.44, 0.47)
_CHECKER = ((0.84, 0.76, 0.62), (0.70, 0.60, 0.47))
_CHECKER_SIZE = 0.1
_CHECKER_SHARPNESS = 2.0
_FLOOR_HALF_EXTENT = 2.0  # the floor ends 2 m out; beyond is sky (depth 0)
_EPS = 1e-6
_TINY = 1e-12
# Rays x primitive slots per chunk, by device type. A chunk is a few hundred tensor ops over
# its elements. On the CPU small chunks stay in cache; on a GPU each op costs a launch of some
# microseconds whatever its size, so chunks there are as large as a few hundred MiB of
# temporaries allow. Chunks are whole frames: the pixels do not depend on their size.
_CHUNK_ELEMENTS = {"cpu": 1 << 19, "cuda": 1 << 23}


def _rotate_z(v: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate ``(..., 3)`` vectors about ``z`` by the angle with the given cos/sin ``(...)``."""
    x, y, z = v.unbind(-1)
    x_rot, y_rot = cos * x - sin * y, sin * x + cos * y
    return torch.stack([x_rot, y_rot, z.expand_as(x_rot)], dim=-1)


def _safe(d: torch.Tensor) -> torch.Tensor:
    """``d`` with exact zeros nudged to a tiny value (for slab divisions)."""
    return torch.where(d.abs() < _TINY, torch.full_like(d, _TINY), d)


def _local(o, d, centre, cos, sin):
    """Ray origin/direction components in each primitive's frame (translated, yaw undone).

    ``o (c, 3)``, ``d (c, N, 3)``, ``centre (c, M, 3)``, ``cos/sin (c, M)``. Returns
    ``(ox, oy, oz)`` each ``(c, 1, M)`` and ``(dx, dy, dz)`` each ``(c, N, M)``.
    """
    rel = (o[:, None] - centre).unsqueeze(1)
    cos, sin = cos[:, None], sin[:, None]
    ox = cos * rel[..., 0] + sin * rel[..., 1]
    oy = cos * rel[..., 1] - sin * rel[..., 0]
    dx_w, dy_w, dz_w = d[..., 0:1], d[..., 1:2], d[..., 2:3]
    dx = dx_w * cos + dy_w * sin
    dy = dy_w * cos - dx_w * sin
    return (ox, oy, rel[..., 2]), (dx, dy, dz_w.expand_as(dx))


def _hit_boxes(o, d, centre, cos, sin, size):
    """Slab test: nearest entry distance ``(c, N, M)`` (inf on a miss or from inside)."""
    (ox, oy, oz), (dx, dy, dz) = _local(o, d, centre, cos, sin)
    t_near = t_far = None
    for oa, da, ha in ((ox, dx, size[:, None, :, 0]), (oy, dy, size[:, None, :, 1]),
                       (oz, dz, size[:, None, :, 2])):
        inv = 1.0 / _safe(da)
        t1, t2 = (-ha - oa) * inv, (ha - oa) * inv
        near, far = torch.minimum(t1, t2), torch.maximum(t1, t2)
        t_near = near if t_near is None else torch.maximum(t_near, near)
        t_far = far if t_far is None else torch.minimum(t_far, far)
    return torch.where((t_far >= t_near) & (t_near > _EPS), t_near, torch.inf)


def _hit_spheres(o, d, centre, size):
    """``|o + t d - c|^2 = r^2`` for unit ``d``: nearest positive root ``(c, N, M)``."""
    rel = o[:, None] - centre
    b = d @ rel.transpose(1, 2)
    c = ((rel * rel).sum(-1) - size[..., 0] ** 2)[:, None]
    disc = b * b - c
    t = -b - disc.clamp_min(0).sqrt()
    return torch.where((disc >= 0) & (t > _EPS), t, torch.inf)


def _hit_cylinders(o, d, centre, cos, sin, size):
    """Upright capped cylinders: side quadratic in ``(x, y)`` and the cap facing the ray."""
    (ox, oy, oz), (dx, dy, dz) = _local(o, d, centre, cos, sin)
    r, half_h = size[:, None, :, 0], size[:, None, :, 2]
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    disc = b * b - a * (ox * ox + oy * oy - r * r)
    t_side = (-b - disc.clamp_min(0).sqrt()) / a.clamp_min(_TINY)
    side = (disc >= 0) & (a > _TINY) & ((oz + t_side * dz).abs() <= half_h) & (t_side > _EPS)
    t_cap = (torch.where(dz < 0, half_h, -half_h) - oz) / _safe(dz)
    px, py = ox + t_cap * dx, oy + t_cap * dy
    cap = (dz.abs() > _TINY) & (px * px + py * py <= r * r) & (t_cap > _EPS)
    return torch.minimum(torch.where(side, t_side, torch.inf), torch.where(cap, t_cap, torch.inf))


def _normals(q: torch.Tensor, kind: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """Outward unit normal at local hit points ``q (..., 3)`` of primitives ``kind (...)``."""
    u = q / size
    axis = u.abs().argmax(-1, keepdim=True)
    n_box = torch.zeros_like(q).scatter(-1, axis, torch.gather(q, -1, axis).sign())
    n_sph = F.normalize(q, dim=-1)
    radial = torch.linalg.vector_norm(q[..., :2], dim=-1) / size[..., 0]
    on_cap = (u[..., 2].abs() > radial).unsqueeze(-1)
    n_cap = torch.zeros_like(q)
    n_cap[..., 2] = q[..., 2].sign()
    n_side = F.normalize(q * torch.tensor([1.0, 1.0, 0.0], dtype=q.dtype, device=q.device),
                         dim=-1)
    n_cyl = torch.where(on_cap, n_cap, n_side)
    k = kind.unsqueeze(-1)
    return torch.where(k == BOX, n_box, torch.where(k == SPHERE, n_sph, n_cyl))


def _table_colour(p: torch.Tensor) -> torch.Tensor:
    """Albedo ``(..., 3)`` of the plane ``z = 0`` at world points ``p (..., 3)``."""
    hx, hy = TABLE_HALF_EXTENT
    on_table = (p[..., 0].abs() <= hx) & (p[..., 1].abs() <= hy)
    # A soft checkerboard: tanh-sharpened product of sines, smooth enough to resample.
    wave = torch.sin(torch.pi * p[..., 0] / _CHECKER_SIZE) * torch.sin(torch.pi * p[..., 1]
                                                                      / _CHECKER_SIZE)
    mix = (0.5 + 0.5 * torch.tanh(_CHECKER_SHARPNESS * wave)).unsqueeze(-1)
    c0, c1 = (torch.tensor(c, dtype=p.dtype, device=p.device) for c in _CHECKER)
    floor = torch.tensor(_FLOOR, dtype=p.dtype, device=p.device)
    return torch.where(on_table.unsqueeze(-1), c1 + (c0 - c1) * mix, floor)


def _kind_slots(kind: torch.Tensor):
    """Per primitive kind, the slots holding it: ``[(kind, slots (B, Mk), valid (B, Mk))]``
    with ``Mk`` the most primitives of that kind in any scene (padding slots invalid)."""
    groups = []
    for k in (BOX, SPHERE, CYLINDER):
        mask = kind == k
        count = int(mask.sum(1).max())
        if count == 0:
            continue
        order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)[:, :count]
        groups.append((k, order, torch.gather(mask, 1, order)))
    return groups


def _shade_chunk(o, d, z_axis, prims, groups):
    """Colour ``(c, N, 3)`` and camera depth ``(c, N)`` of rays ``d (c, N, 3)`` from ``o (c, 3)``.

    ``prims``: per-view-frame primitive tensors ``kind (c, M)``, ``centre (c, M, 3)``,
    ``cos/sin (c, M)``, ``size (c, M, 3)``, ``colour (c, M, 3)``; ``groups``: ``(kind,
    slots (c, Mk), valid (c, Mk))`` from ``_kind_slots``.
    """
    kind, centre, cos, sin, size, colour = prims
    hits, slots = [], []
    for k, slot, valid in groups:
        def sel(x):
            return torch.gather(x, 1, slot.reshape(*slot.shape, *([1] * (x.dim() - 2)))
                                .expand(*slot.shape, *x.shape[2:]))
        if k == BOX:
            t = _hit_boxes(o, d, sel(centre), sel(cos), sel(sin), sel(size))
        elif k == SPHERE:
            t = _hit_spheres(o, d, sel(centre), sel(size))
        else:
            t = _hit_cylinders(o, d, sel(centre), sel(cos), sel(sin), sel(size))
        hits.append(torch.where(valid[:, None], t, torch.inf))
        slots.append(slot)
    t_obj, j = torch.cat(hits, -1).min(-1)
    idx = torch.gather(torch.cat(slots, -1), 1, j)

    oz, dz = o[:, 2:3], d[..., 2]
    t_plane = -oz / _safe(dz)
    t_plane = torch.where((dz < -_TINY) & (oz > 0) & (t_plane > _EPS), t_plane, torch.inf)
    t_hit = torch.minimum(t_obj, t_plane)
    hit_obj = t_obj <= t_plane
    t_safe = torch.where(torch.isfinite(t_hit), t_hit, torch.zeros_like(t_hit))
    p = o[:, None] + t_safe.unsqueeze(-1) * d
    hit_any = torch.isfinite(t_hit) & (hit_obj | (p[..., :2].abs() <= _FLOOR_HALF_EXTENT)
                                       .all(-1))

    def pick(x):  # per-ray parameters of the primitive it hit: (c, M, ...) -> (c, N, ...)
        shape = idx.shape + x.shape[2:]
        return torch.gather(x, 1, idx.reshape(*idx.shape, *([1] * (x.dim() - 2))).expand(shape))

    c_sel, s_sel, cos_sel, sin_sel = pick(centre), pick(size), pick(cos), pick(sin)
    q = _rotate_z(p - c_sel, cos_sel, -sin_sel)
    n = _rotate_z(_normals(q, pick(kind), s_sel), cos_sel, sin_sel)
    light = _LIGHT.to(dtype=d.dtype, device=d.device)
    obj_rgb = pick(colour) * (_AMBIENT + _DIFFUSE * (n @ light).clamp_min(0)).unsqueeze(-1)
    plane_rgb = _table_colour(p) * (_AMBIENT + _DIFFUSE * light[2])
    sky = torch.tensor(_SKY, dtype=d.dtype, device=d.device)
    rgb = torch.where(hit_obj.unsqueeze(-1), obj_rgb, plane_rgb)
    rgb = torch.where(hit_any.unsqueeze(-1), rgb, sky)
    depth = torch.where(hit_any, t_safe * (d @ z_axis.unsqueeze(-1)).squeeze(-1),
                        torch.zeros_like(t_safe))
    return rgb, depth


def render(scenes: Scenes, config: SceneConfig, *, max_elements: int | None = None):
    """Render every view and frame of ``scenes``.

    Args:
        scenes: from ``sample_scenes`` (any device; computed there in float32).
        config: the ``SceneConfig`` the scenes were drawn with (image size, supersampling).
        max_elements: rays x primitive slots handled per chunk (bounds peak memory); default
            2^19 on the CPU, 2^23 on a GPU.

    Returns:
        ``(rgb, depth)``: ``rgb (B, V, 3, T, H, W)`` float32 in ``[0, 1]``; ``depth
        (B, V, T, H, W)`` float32 camera-frame ``z`` in metres at each pixel centre, 0 where
        the ray hits nothing.
    """
    if not isinstance(scenes, Scenes):
        raise TypeError(f"scenes must be Scenes, got {type(scenes).__name__}")
    if not isinstance(config, SceneConfig):
        raise TypeError(f"config must be a SceneConfig, got {type(config).__name__}")
    B, T, V = scenes.K.shape[:3]
    H, W = config.image_size
    s = config.supersample
    F_ = B * T * V
    K_ss = scale_intrinsics(scenes.K, (H, W), (H * s, W * s))
    dirs = camera_rays(K_ss, scenes.R, (H * s, W * s)).reshape(F_, H * s * W * s, 3)
    eye = -(scenes.t.unsqueeze(-2) @ scenes.R).squeeze(-2).reshape(F_, 3)
    z_axis = scenes.R[..., 2, :].reshape(F_, 3)

    def per_view(x: torch.Tensor) -> torch.Tensor:  # (B, T, ...) -> (B*T*V, ...)
        return x.unsqueeze(2).expand(B, T, V, *x.shape[2:]).reshape(F_, *x.shape[2:])

    def per_scene(x: torch.Tensor) -> torch.Tensor:  # (B, ...) -> (B*T*V, ...)
        return per_view(x[:, None].expand(B, T, *x.shape[1:]))

    prims = (per_scene(scenes.kind), per_view(scenes.centre), per_view(torch.cos(scenes.yaw)),
             per_view(torch.sin(scenes.yaw)), per_scene(scenes.size), per_scene(scenes.colour))
    groups = [(k, per_scene(slot), per_scene(valid)) for k, slot, valid in _kind_slots(scenes.kind)]
    slots_total = sum(slot.shape[1] for _, slot, _ in groups)

    N = dirs.shape[1]
    if max_elements is None:
        max_elements = _CHUNK_ELEMENTS.get(eye.device.type, _CHUNK_ELEMENTS["cpu"])
    chunk = max(1, max_elements // (N * max(slots_total, 1)))
    rgbs, depths = [], []
    for i in range(0, F_, chunk):
        sl = slice(i, i + chunk)
        rgb, depth = _shade_chunk(eye[sl], dirs[sl], z_axis[sl], [x[sl] for x in prims],
                                  [(k, slot[sl], valid[sl]) for k, slot, valid in groups])
        rgbs.append(rgb)
        depths.append(depth)
    rgb = torch.cat(rgbs).reshape(B, T, V, H * s, W * s, 3).permute(0, 2, 5, 1, 3, 4)
    if s > 1:
        rgb = F.avg_pool2d(rgb.reshape(B * V * 3, T, H * s, W * s), s).reshape(B, V, 3, T, H, W)
    depth = torch.cat(depths).reshape(B, T, V, H * s, W * s)[..., s // 2::s, s // 2::s]
    return rgb.clamp(0, 1).contiguous(), depth.permute(0, 2, 1, 3, 4).contiguous()
