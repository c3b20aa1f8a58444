"""A vectorised ray caster in PyTorch: RGB and depth of ``Scenes`` for every view and frame.

Every pixel casts ``s x s`` rays (``SceneConfig.supersample``) through its sub-pixel centres
(``paiworld.camera_rays`` on the intrinsics scaled to the supersampled grid). A ray is
intersected analytically with every primitive of its frame at once (boxes: slab test in the
box's frame; spheres: the quadratic; upright cylinders: side quadratic plus caps) and with the
table plane ``z = 0``; the nearest hit wins. Shading is Lambertian with one directional light
plus ambient (view-independent, so a surface point has one colour in every view); the table is
a checkerboard. Depth is the camera-frame ``z`` (OpenCV) of the centre ray's hit, exactly the
depth that back-projects the pixel centre ``(u + 0.5, v + 0.5)`` through ``K``; rays that hit
nothing get the sky colour and depth 0.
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
_EPS = 1e-6
_TINY = 1e-12


def _rotate_z(v: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate ``(..., 3)`` vectors about ``z`` by the angle with the given cos/sin ``(...)``."""
    x, y, z = v.unbind(-1)
    return torch.stack([cos * x - sin * y, sin * x + cos * y, z], dim=-1)


def _safe(d: torch.Tensor) -> torch.Tensor:
    """``d`` with exact zeros nudged to a tiny value of the same sign (for slab divisions)."""
    return torch.where(d.abs() < _TINY, torch.full_like(d, _TINY), d)


def _primitive_hits(o, d, kind, centre, cos, sin, size):
    """Nearest positive hit distance of each ray with each primitive (``inf`` on a miss).

    ``o (c, 1, 1, 3)``, ``d (c, N, 1, 3)`` unit world rays; primitives ``kind (c, 1, M)``,
    ``centre (c, 1, M, 3)``, ``cos/sin (c, 1, M)`` of the yaw, ``size (c, 1, M, 3)``.
    Returns ``(c, N, M)``.
    """
    lo = _rotate_z(o - centre, cos, -sin)
    ld = _rotate_z(d, cos, -sin)
    inf = torch.full((), float("inf"), dtype=d.dtype, device=d.device)

    inv = 1.0 / _safe(ld)
    t1, t2 = (-size - lo) * inv, (size - lo) * inv
    t_near = torch.minimum(t1, t2).amax(-1)
    t_far = torch.maximum(t1, t2).amin(-1)
    t_box = torch.where((t_far >= t_near) & (t_near > _EPS), t_near, inf)

    r = size[..., 0]
    b = (lo * ld).sum(-1)
    disc = b * b - ((lo * lo).sum(-1) - r * r)
    t_sph = -b - disc.clamp_min(0).sqrt()
    t_sph = torch.where((disc >= 0) & (t_sph > _EPS), t_sph, inf)

    half_h = size[..., 2]
    a = ld[..., 0] ** 2 + ld[..., 1] ** 2
    bc = lo[..., 0] * ld[..., 0] + lo[..., 1] * ld[..., 1]
    disc = bc * bc - a * (lo[..., 0] ** 2 + lo[..., 1] ** 2 - r * r)
    t_side = (-bc - disc.clamp_min(0).sqrt()) / a.clamp_min(_TINY)
    z_side = lo[..., 2] + t_side * ld[..., 2]
    side = (disc >= 0) & (a > _TINY) & (z_side.abs() <= half_h) & (t_side > _EPS)
    cap_z = torch.where(ld[..., 2] < 0, half_h, -half_h)
    t_cap = (cap_z - lo[..., 2]) / _safe(ld[..., 2])
    px = lo[..., 0] + t_cap * ld[..., 0]
    py = lo[..., 1] + t_cap * ld[..., 1]
    cap = (ld[..., 2].abs() > _TINY) & (px * px + py * py <= r * r) & (t_cap > _EPS)
    t_cyl = torch.minimum(torch.where(side, t_side, inf), torch.where(cap, t_cap, inf))

    return torch.where(kind == BOX, t_box,
                       torch.where(kind == SPHERE, t_sph,
                                   torch.where(kind == CYLINDER, t_cyl, inf)))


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
    cell = torch.floor(p[..., 0] / _CHECKER_SIZE) + torch.floor(p[..., 1] / _CHECKER_SIZE)
    even = (cell.remainder(2) < 0.5).unsqueeze(-1)
    c0, c1 = (torch.tensor(c, dtype=p.dtype, device=p.device) for c in _CHECKER)
    floor = torch.tensor(_FLOOR, dtype=p.dtype, device=p.device)
    return torch.where(on_table.unsqueeze(-1), torch.where(even, c0, c1), floor)


def _shade_chunk(o, d, z_axis, kind, centre, cos, sin, size, colour):
    """Colour ``(c, N, 3)`` and camera depth ``(c, N)`` of rays ``d (c, N, 3)`` from ``o (c, 3)``."""
    t_prim = _primitive_hits(o[:, None, None], d[:, :, None], kind[:, None], centre[:, None],
                             cos[:, None], sin[:, None], size[:, None])
    t_obj, idx = t_prim.min(-1)
    oz, dz = o[:, 2:3], d[..., 2]
    t_plane = -oz / _safe(dz)
    t_plane = torch.where((dz < -_TINY) & (oz > 0) & (t_plane > _EPS), t_plane,
                          torch.full_like(t_plane, float("inf")))
    t_hit = torch.minimum(t_obj, t_plane)
    hit_obj = t_obj <= t_plane
    hit_any = torch.isfinite(t_hit)
    t_safe = torch.where(hit_any, t_hit, torch.zeros_like(t_hit))
    p = o[:, None] + t_safe.unsqueeze(-1) * d

    def pick(x):  # gather per-ray parameters of the primitive it hit: (c, M, ...) -> (c, N, ...)
        shape = idx.shape + x.shape[2:]
        flat = idx.reshape(idx.shape[0], -1, *([1] * (x.dim() - 2))).expand(shape)
        return torch.gather(x, 1, flat)

    c_sel, s_sel = pick(centre), pick(size)
    cos_sel, sin_sel, k_sel = pick(cos), pick(sin), pick(kind)
    q = _rotate_z(p - c_sel, cos_sel, -sin_sel)
    n = _rotate_z(_normals(q, k_sel, s_sel), cos_sel, sin_sel)
    light = _LIGHT.to(dtype=d.dtype, device=d.device)
    obj_rgb = pick(colour) * (_AMBIENT + _DIFFUSE * (n @ light).clamp_min(0)).unsqueeze(-1)
    plane_rgb = _table_colour(p) * (_AMBIENT + _DIFFUSE * light[2])
    sky = torch.tensor(_SKY, dtype=d.dtype, device=d.device)
    rgb = torch.where(hit_obj.unsqueeze(-1), obj_rgb, plane_rgb)
    rgb = torch.where(hit_any.unsqueeze(-1), rgb, sky)
    depth = torch.where(hit_any, t_safe * (d @ z_axis.unsqueeze(-1)).squeeze(-1),
                        torch.zeros_like(t_safe))
    return rgb, depth


def render(scenes: Scenes, config: SceneConfig, *, max_elements: int = 1 << 21):
    """Render every view and frame of ``scenes``.

    Args:
        scenes: from ``sample_scenes`` (any device; computed there in float32).
        config: the ``SceneConfig`` the scenes were drawn with (image size, supersampling).
        max_elements: rays x primitives handled per chunk (bounds peak memory).

    Returns:
        ``(rgb, depth)``: ``rgb (B, V, 3, T, H, W)`` float32 in ``[0, 1]``; ``depth
        (B, V, T, H, W)`` float32 camera-frame ``z`` in metres at each pixel centre, 0 where
        the ray hits nothing.
    """
    if not isinstance(scenes, Scenes):
        raise TypeError(f"scenes must be Scenes, got {type(scenes).__name__}")
    B, T, V = scenes.K.shape[:3]
    H, W = config.image_size
    s = config.supersample
    M = scenes.kind.shape[1]
    K_ss = scale_intrinsics(scenes.K, (H, W), (H * s, W * s))
    dirs = camera_rays(K_ss, scenes.R, (H * s, W * s)).reshape(B * T * V, H * s * W * s, 3)
    eye = -(scenes.t.unsqueeze(-2) @ scenes.R).squeeze(-2).reshape(B * T * V, 3)
    z_axis = scenes.R[..., 2, :].reshape(B * T * V, 3)

    def per_view(x: torch.Tensor) -> torch.Tensor:  # (B, T, M, ...) -> (B*T*V, M, ...)
        return x.unsqueeze(2).expand(B, T, V, *x.shape[2:]).reshape(B * T * V, *x.shape[2:])

    kind = per_view(scenes.kind[:, None].expand(B, T, M))
    centre = per_view(scenes.centre)
    cos, sin = per_view(torch.cos(scenes.yaw)), per_view(torch.sin(scenes.yaw))
    size = per_view(scenes.size[:, None].expand(B, T, M, 3))
    colour = per_view(scenes.colour[:, None].expand(B, T, M, 3))

    N = dirs.shape[1]
    chunk = max(1, max_elements // (N * M))
    rgbs, depths = [], []
    for i in range(0, B * T * V, chunk):
        sl = slice(i, i + chunk)
        rgb, depth = _shade_chunk(eye[sl], dirs[sl], z_axis[sl], kind[sl], centre[sl], cos[sl],
                                  sin[sl], size[sl], colour[sl])
        rgbs.append(rgb)
        depths.append(depth)
    rgb = torch.cat(rgbs).reshape(B, T, V, H * s, W * s, 3).permute(0, 2, 5, 1, 3, 4)
    if s > 1:
        rgb = F.avg_pool2d(rgb.reshape(B * V * 3, T, H * s, W * s), s).reshape(B, V, 3, T, H, W)
    depth = torch.cat(depths).reshape(B, T, V, H * s, W * s)[..., s // 2::s, s // 2::s]
    return rgb.clamp(0, 1).contiguous(), depth.permute(0, 2, 1, 3, 4).contiguous()
