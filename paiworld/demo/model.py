"""The demo's networks: the ``MultiViewDiT`` configuration derived from the flags (cross-view
layers and spatial-concat blocks for ``--cross-view``, a REPA layer for ``--repa``), the DiT
and ``Latent3DREPA`` modules on the device, and, under ``torchrun``, their frame-parallel,
FSDP2-sharded form (``_distribute``).
"""
from __future__ import annotations

import torch
import torch.distributed as dist

from paiworld import distributed as pdist
from paiworld.data import VIEW_NAMES, caption_dim
from paiworld.nn import Latent3DREPA, MultiViewDiT, MultiViewDiTConfig

__all__ = ["REPA_WEIGHT", "_build_model", "_distribute", "_model_config"]

REPA_WEIGHT = 0.5  # L = L_flow + 0.5 (L_spatial + L_temporal)


def _model_config(args, latent_channels: int, text_dim: int, action_channels: int,
                  dit_patch: int) -> MultiViewDiTConfig:
    depth = args.depth
    return MultiViewDiTConfig(
        latent_channels=latent_channels,
        patch_size=dit_patch,
        dim=args.dim,
        depth=depth,
        num_heads=args.heads,
        cross_view_layers=tuple(range(1, depth, 2)) if args.cross_view else (),
        spatial_concat_period=4 if args.cross_view and depth >= 4 else 0,
        text_dim=text_dim,
        action_channels=action_channels,
        repa_layer=max(depth // 2 - 1, 0) if args.repa else None,
        flat_views=args.backbone == "flat",
        mlp_ratio=4.0,
        attention_backend="auto",
        time_embed_dim=128,
    )


def _build_model(args, data, device):
    """The DiT and (with ``--repa``) the Latent 3D-REPA module on ``device``."""
    config = _model_config(args, data["codec"].latent_channels(),
                           caption_dim(data["scene_cfg"]), data["train"]["cond"].shape[2],
                           data["dit_patch"])
    model = MultiViewDiT(config).to(device)
    repa = None
    if args.repa:
        gh, gw = data["token_grid"]
        tokens_per_frame = len(VIEW_NAMES) * gh * gw
        repa = Latent3DREPA(config.dim, data["teacher"].feature_dim,
                            spatial_anchors=min(64, tokens_per_frame),
                            temporal_anchors=min(256, tokens_per_frame * args.frames),
                            weight=REPA_WEIGHT).to(device)
    return config, model, repa


def _distribute(model, repa, device: torch.device) -> None:
    """Under torchrun: the DiT frame-parallel over all ranks and both modules' parameters
    sharded with FSDP2, in place (mixed precision on CUDA). The ranks share one clip, so
    their per-frame gradient parts are summed (``gradient_divide_factor=1``), not averaged.
    One process: nothing to do."""
    if pdist.group_size() == 1:
        return
    pdist.make_frame_parallel(model)
    for module in (model, repa):
        if module is not None:
            pdist.shard_model(module, dist.group.WORLD, mixed_precision=device.type == "cuda",
                              gradient_divide_factor=1.0)
