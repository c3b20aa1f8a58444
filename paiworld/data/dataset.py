"""Clips of rendered multi-view scenes, batched or as a ``torch.utils.data.Dataset``.

A clip is a dict of tensors (a batch adds a leading ``B`` to each):

- ``rgb``: ``(V, 3, T, H, W)`` float32 in ``[0, 1]`` (the latent layout ``(V, C, T, h, w)``);
- ``depth``: ``(V, T, H, W)`` float32 camera-frame ``z`` (metres), 0 where nothing is hit;
- ``K``, ``R``: ``(T, V, 3, 3)``; ``t``: ``(T, V, 3)`` (OpenCV, world-to-camera, ``K`` in
  image pixels);
- ``points``: ``(T, P, 3)`` world trajectory points, ``gripper``: ``(T, P)`` closure in
  ``[0, 1]``, for action maps;
- ``caption``: ``(12 * max_objects,)`` the scene description vector (``Scenes.caption``).

Views are ``VIEW_NAMES = ("egocentric", "eye_to_hand", "wrist")``.
"""
from __future__ import annotations

import torch

from .render import render
from .scenes import SceneConfig, sample_scenes

__all__ = ["CLIP_KEYS", "generate_clips", "SceneDataset"]

CLIP_KEYS = ("rgb", "depth", "K", "R", "t", "points", "gripper", "caption")


def generate_clips(batch_size: int, config: SceneConfig, generator: torch.Generator,
                   *, device: torch.device | str | None = None) -> dict[str, torch.Tensor]:
    """Draw and render ``batch_size`` clips (keys ``CLIP_KEYS``, shapes in the module doc).

    Scenes are drawn on the CPU from ``generator``; rendering runs on ``device`` (default CPU)
    and the tensors are returned there.
    """
    scenes = sample_scenes(batch_size, config, generator)
    if device is not None:
        scenes = type(scenes)(**{k: v.to(device) for k, v in vars(scenes).items()})
    rgb, depth = render(scenes, config)
    return dict(rgb=rgb, depth=depth, K=scenes.K, R=scenes.R, t=scenes.t,
                points=scenes.points, gripper=scenes.gripper, caption=scenes.caption)


class SceneDataset(torch.utils.data.Dataset):
    """``length`` fixed clips: item ``i`` is drawn from its own generator seeded by
    ``seed`` and ``i``, so it is the same on every call, in every worker and process.

    Items are dicts of ``CLIP_KEYS`` without the batch dim; the default ``DataLoader``
    collate stacks them into batches.
    """

    def __init__(self, length: int, config: SceneConfig | None = None, *, seed: int = 0):
        if not isinstance(length, int) or isinstance(length, bool) or length < 1:
            raise ValueError(f"length must be a positive int, got {length!r}")
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")
        self.length = length
        self.config = config if config is not None else SceneConfig()
        self.seed = seed

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not -self.length <= index < self.length:
            raise IndexError(f"index {index} out of range for {self.length} clips")
        index %= self.length
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + index)
        clip = generate_clips(1, self.config, g)
        return {k: v[0] for k, v in clip.items()}
