"""Random tabletop scenes, a three-camera robot rig and an end-effector trajectory.

World frame: metres, ``z`` up, the table top is the plane ``z = 0`` (a checkered square of
``TABLE_HALF_EXTENT``, with a grey floor around it at the same height). Each scene holds a
few coloured primitives resting on the table (boxes turned about ``z``, spheres, upright
cylinders) and a two-finger gripper (a palm and two finger boxes) that moves along a
reach-and-close trajectory over ``T`` frames. Three pinhole cameras see it:

- view 0, ``egocentric``: fixed, behind the robot base, looking over the table;
- view 1, ``eye_to_hand``: fixed, beside the table;
- view 2, ``wrist``: mounted behind and above the gripper, moving with it.

Cameras follow ``docs/conventions.md``: OpenCV axes (x right, y down, z forward),
world-to-camera ``x_cam = R @ x_world + t``, ``K`` in pixels of the image. Every random draw
comes from a ``torch.Generator`` (on the CPU), so a seed reproduces a scene exactly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = [
    "VIEW_NAMES",
    "BOX",
    "SPHERE",
    "CYLINDER",
    "EMPTY",
    "TABLE_HALF_EXTENT",
    "TRAJECTORY_POINTS",
    "SceneConfig",
    "Scenes",
    "sample_scenes",
    "look_at",
    "pinhole_intrinsics",
    "caption_dim",
]

VIEW_NAMES = ("egocentric", "eye_to_hand", "wrist")

# Primitive kinds; EMPTY pads scenes with fewer objects than the batch's maximum.
EMPTY, BOX, SPHERE, CYLINDER = -1, 0, 1, 2

TABLE_HALF_EXTENT = (0.55, 0.45)

# Trajectory points tracked for action maps: gripper centre, left and right fingertip.
TRAJECTORY_POINTS = 3

_PALETTE = torch.tensor([
    [0.86, 0.18, 0.16], [0.16, 0.55, 0.86], [0.20, 0.72, 0.30], [0.95, 0.76, 0.12],
    [0.62, 0.28, 0.80], [0.95, 0.48, 0.10], [0.10, 0.75, 0.72], [0.90, 0.35, 0.62],
])
_GRIPPER_COLOUR = (0.22, 0.23, 0.26)
# Gripper geometry (metres): finger half extents along (forward, lateral, up), palm half
# extents, the finger gap at fully open and fully closed, and the palm-to-fingertip drop.
_FINGER_HALF = (0.010, 0.006, 0.028)
_PALM_HALF = (0.012, 0.032, 0.006)
_GAP_OPEN, _GAP_CLOSED = 0.040, 0.010


@dataclass(frozen=True)
class SceneConfig:
    """What a generated clip looks like.

    Attributes:
        image_size: ``(H, W)`` in pixels (an int means square).
        frames: ``T``, frames per clip.
        min_objects, max_objects: number of primitives on the table, drawn uniformly.
        supersample: odd ``s >= 1``; each pixel averages ``s x s`` rays (anti-aliasing), and
            its depth is that of the centre ray, which passes through the pixel centre.
        camera_jitter: std (metres) of the random offset of the fixed cameras' positions and
            look-at targets, per scene.
    """

    image_size: int | tuple[int, int] = 32
    frames: int = 8
    min_objects: int = 2
    max_objects: int = 4
    supersample: int = 3
    camera_jitter: float = 0.03

    def __post_init__(self):
        hw = self.image_size
        if isinstance(hw, int) and not isinstance(hw, bool):
            hw = (hw, hw)
        if (not isinstance(hw, (tuple, list)) or len(hw) != 2
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in hw)):
            raise TypeError(f"image_size must be an int or a pair of ints, got {self.image_size!r}")
        if min(hw) < 4:
            raise ValueError(f"image_size must be at least 4 pixels per side, got {tuple(hw)}")
        object.__setattr__(self, "image_size", (int(hw[0]), int(hw[1])))
        for name in ("frames", "min_objects", "max_objects", "supersample"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if self.min_objects > self.max_objects:
            raise ValueError(f"min_objects ({self.min_objects}) must not exceed max_objects "
                             f"({self.max_objects})")
        if self.max_objects > len(_PALETTE):
            raise ValueError(f"max_objects must be <= {len(_PALETTE)}, got {self.max_objects}")
        if self.supersample % 2 != 1:
            raise ValueError(f"supersample must be odd (the centre ray gives the depth), got "
                             f"{self.supersample}")
        if not (math.isfinite(self.camera_jitter) and self.camera_jitter >= 0):
            raise ValueError(f"camera_jitter must be finite and >= 0, got {self.camera_jitter}")


def caption_dim(config: SceneConfig) -> int:
    """Width of the scene caption vector: 12 numbers per object slot (see ``Scenes.caption``)."""
    return 12 * config.max_objects


@dataclass
class Scenes:
    """A batch of ``B`` scenes over ``T`` frames with ``M`` primitive slots (objects, then the
    three gripper parts: palm, left finger, right finger).

    Attributes (float32 unless noted):
        kind: ``(B, M)`` int64, ``BOX``/``SPHERE``/``CYLINDER`` or ``EMPTY``.
        centre: ``(B, T, M, 3)`` world position of each primitive's centre.
        yaw: ``(B, T, M)`` rotation about world ``z`` (radians).
        size: ``(B, M, 3)``: box half extents; sphere ``(r, r, r)``; cylinder ``(r, r, h/2)``.
        colour: ``(B, M, 3)`` albedo in ``[0, 1]``.
        K, R, t: ``(B, T, V, 3, 3)``, ``(B, T, V, 3, 3)``, ``(B, T, V, 3)`` cameras.
        points: ``(B, T, P, 3)`` world trajectory points (gripper centre, left and right
            fingertip), ``P = TRAJECTORY_POINTS``.
        gripper: ``(B, T, P)`` gripper closure in ``[0, 1]`` (0 open, 1 closed), the same for
            every point of a frame.
        caption: ``(B, 12 * max_objects)`` a fixed-size description of the objects (per slot:
            presence, kind one-hot (3), colour (3), x, y, size (3)), zeros for empty slots; the
            demo's stand-in for a text embedding.
    """

    kind: torch.Tensor
    centre: torch.Tensor
    yaw: torch.Tensor
    size: torch.Tensor
    colour: torch.Tensor
    K: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    points: torch.Tensor
    gripper: torch.Tensor
    caption: torch.Tensor


def look_at(eye: torch.Tensor, target: torch.Tensor, up: torch.Tensor | None = None):
    """World-to-camera ``(R, t)`` of a camera at ``eye`` looking at ``target`` (OpenCV axes).

    Args:
        eye, target: ``(..., 3)`` float world points.
        up: ``(..., 3)`` world up (default ``+z``); the image's ``y`` axis points away from it.

    Returns:
        ``R (..., 3, 3)`` with rows = camera x, y, z axes in world coordinates, ``t (..., 3)``.
    """
    if up is None:
        up = torch.tensor([0.0, 0.0, 1.0], dtype=eye.dtype, device=eye.device).expand_as(eye)
    z = torch.nn.functional.normalize(target - eye, dim=-1)
    x = torch.linalg.cross(z, up, dim=-1)
    if bool((torch.linalg.vector_norm(x, dim=-1) < 1e-6).any()):
        raise ValueError("look_at: viewing direction is parallel to up")
    x = torch.nn.functional.normalize(x, dim=-1)
    y = torch.linalg.cross(z, x, dim=-1)
    R = torch.stack([x, y, z], dim=-2)
    t = -(R @ eye.unsqueeze(-1)).squeeze(-1)
    return R, t


def pinhole_intrinsics(fov_x_deg: float, image_hw: tuple[int, int]) -> torch.Tensor:
    """``(3, 3)`` float32 ``K`` of a centred pinhole with square pixels and horizontal FOV."""
    H, W = image_hw
    f = 0.5 * W / math.tan(math.radians(fov_x_deg) / 2)
    return torch.tensor([[f, 0.0, W / 2], [0.0, f, H / 2], [0.0, 0.0, 1.0]])


def _uniform(g: torch.Generator, lo: float, hi: float, *shape) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(*shape, generator=g)


def _place_objects(g: torch.Generator, n: int):
    """``n`` non-overlapping objects (rejection sampling on footprint circles)."""
    kinds, xy, yaws, sizes, radii = [], [], [], [], []
    for _ in range(n):
        for _attempt in range(200):
            kind = int(torch.randint(0, 3, (), generator=g))
            if kind == BOX:
                size = _uniform(g, 0.025, 0.06, 3)
                foot = float(torch.linalg.vector_norm(size[:2]))
            elif kind == SPHERE:
                size = _uniform(g, 0.025, 0.05, 1).expand(3).clone()
                foot = float(size[0])
            else:
                r, hh = _uniform(g, 0.02, 0.045, 1), _uniform(g, 0.03, 0.07, 1)
                size = torch.cat([r, r, hh])
                foot = float(r)
            pos = torch.stack([_uniform(g, -0.28, 0.28, ()), _uniform(g, -0.22, 0.22, ())])
            if all(float(torch.linalg.vector_norm(pos - q)) > foot + rq + 0.015
                   for q, rq in zip(xy, radii)):
                break
        else:
            raise RuntimeError("could not place non-overlapping objects; use fewer objects")
        kinds.append(kind)
        xy.append(pos)
        yaws.append(_uniform(g, -math.pi, math.pi, ()))
        sizes.append(size)
        radii.append(foot)
    return kinds, xy, yaws, sizes


def _gripper_parts(ee: torch.Tensor, yaw: torch.Tensor, closure: torch.Tensor):
    """Centres ``(T, 3, 3)`` of palm / left / right finger and fingertip points ``(T, 2, 3)``."""
    lateral = torch.stack([-torch.sin(yaw), torch.cos(yaw), torch.zeros_like(yaw)], dim=-1)
    gap = _GAP_OPEN + (_GAP_CLOSED - _GAP_OPEN) * closure
    offset = (gap / 2 + _FINGER_HALF[1]).unsqueeze(-1) * lateral
    down = torch.tensor([0.0, 0.0, _FINGER_HALF[2]])
    palm = ee + torch.tensor([0.0, 0.0, _PALM_HALF[2]])
    left, right = ee + offset - down, ee - offset - down
    tips = torch.stack([left - down, right - down], dim=1)
    return torch.stack([palm, left, right], dim=1), tips


def _one_scene(g: torch.Generator, config: SceneConfig):
    T, (H, W) = config.frames, config.image_size
    n = int(torch.randint(config.min_objects, config.max_objects + 1, (), generator=g))
    kinds, xy, yaws, sizes = _place_objects(g, n)
    colour_idx = torch.randperm(len(_PALETTE), generator=g)[:n]
    colours = (_PALETTE[colour_idx] + 0.05 * torch.randn(n, 3, generator=g)).clamp(0, 1)
    heights = torch.stack([s[2] for s in sizes])
    obj_centre = torch.cat([torch.stack(xy), heights.unsqueeze(-1)], dim=-1)

    # Reach from a random start to hover over a random object, closing the gripper at the end.
    target = int(torch.randint(0, n, (), generator=g))
    start = torch.stack([_uniform(g, -0.22, 0.05, ()), _uniform(g, -0.2, 0.2, ()),
                         _uniform(g, 0.22, 0.30, ())])
    goal = obj_centre[target].clone()
    goal[2] = 2 * heights[target] + 2 * _FINGER_HALF[2] + 0.02  # fingertips 2 cm above the top
    s = torch.linspace(0.0, 1.0, T) if T > 1 else torch.ones(1)
    ease = s * s * (3 - 2 * s)
    ee = start + (goal - start) * ease.unsqueeze(-1)
    ee_yaw = _uniform(g, -0.6, 0.6, ()).expand(T)
    closure = ((s - 0.55) / 0.4).clamp(0.0, 1.0)
    parts, tips = _gripper_parts(ee, ee_yaw, closure)

    M = config.max_objects + 3
    kind = torch.full((M,), EMPTY, dtype=torch.int64)
    kind[:n] = torch.tensor(kinds)
    kind[-3:] = BOX
    centre = torch.zeros(T, M, 3)
    centre[:, :n] = obj_centre
    centre[:, -3:] = parts
    yaw = torch.zeros(T, M)
    yaw[:, :n] = torch.stack(yaws)
    yaw[:, -3:] = ee_yaw.unsqueeze(-1)
    size = torch.ones(M, 3) * 1e-3
    size[:n] = torch.stack(sizes)
    size[-3] = torch.tensor(_PALM_HALF)
    size[-2:] = torch.tensor(_FINGER_HALF)
    colour = torch.zeros(M, 3)
    colour[:n] = colours
    colour[-3:] = torch.tensor(_GRIPPER_COLOUR)

    # Cameras: two fixed (jittered per scene), the wrist one rides behind/above the gripper.
    j = config.camera_jitter
    ego_eye = torch.tensor([-0.40, 0.0, 0.48]) + j * torch.randn(3, generator=g)
    ego_at = torch.tensor([0.06, 0.0, 0.0]) + j * torch.randn(3, generator=g)
    side = 1.0 if float(torch.rand((), generator=g)) < 0.5 else -1.0
    e2h_eye = torch.tensor([0.16, -0.40 * side, 0.40]) + j * torch.randn(3, generator=g)
    e2h_at = torch.tensor([0.0, 0.0, 0.03]) + j * torch.randn(3, generator=g)
    forward = torch.stack([torch.cos(ee_yaw), torch.sin(ee_yaw), torch.zeros(T)], dim=-1)
    wrist_eye = ee - 0.04 * forward + torch.tensor([0.0, 0.0, 0.09])
    wrist_at = ee + 0.10 * forward - torch.tensor([0.0, 0.0, 0.10])
    R_ego, t_ego = look_at(ego_eye, ego_at)
    R_e2h, t_e2h = look_at(e2h_eye, e2h_at)
    R_wr, t_wr = look_at(wrist_eye, wrist_at)
    R = torch.stack([R_ego.expand(T, 3, 3), R_e2h.expand(T, 3, 3), R_wr], dim=1)
    t = torch.stack([t_ego.expand(T, 3), t_e2h.expand(T, 3), t_wr], dim=1)
    K = torch.stack([pinhole_intrinsics(55.0, (H, W)), pinhole_intrinsics(55.0, (H, W)),
                     pinhole_intrinsics(75.0, (H, W))]).expand(T, 3, 3, 3)

    points = torch.cat([ee.unsqueeze(1), tips], dim=1)
    gripper = closure.unsqueeze(-1).expand(T, TRAJECTORY_POINTS)

    caption = torch.zeros(config.max_objects, 12)
    caption[:n, 0] = 1.0
    caption[torch.arange(n), 1 + torch.tensor(kinds)] = 1.0
    caption[:n, 4:7] = colours
    caption[:n, 7:9] = obj_centre[:, :2]
    caption[:n, 9:12] = torch.stack(sizes)
    return dict(kind=kind, centre=centre, yaw=yaw, size=size, colour=colour, K=K.clone(),
                R=R, t=t, points=points, gripper=gripper.clone(), caption=caption.flatten())


def sample_scenes(batch_size: int, config: SceneConfig, generator: torch.Generator) -> Scenes:
    """Draw ``batch_size`` random scenes (CPU float32 tensors; see ``Scenes``).

    Args:
        batch_size: ``B >= 1``.
        config: a ``SceneConfig``.
        generator: a CPU ``torch.Generator``; the only source of randomness.
    """
    if not isinstance(batch_size, int) or isinstance(batch_size, bool) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
    if not isinstance(config, SceneConfig):
        raise TypeError(f"config must be a SceneConfig, got {type(config).__name__}")
    if not isinstance(generator, torch.Generator) or generator.device.type != "cpu":
        raise TypeError("generator must be a CPU torch.Generator")
    items = [_one_scene(generator, config) for _ in range(batch_size)]
    return Scenes(**{k: torch.stack([it[k] for it in items]) for k in items[0]})
