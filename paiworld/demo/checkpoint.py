"""A run's ``checkpoint.pt``: where it is (``checkpoint_path``: a run directory or the file),
reading it (``read_checkpoint``) and putting its training state back (``_restore_weights``,
``_restore_training``: the optimizer from ``torch.distributed.checkpoint``'s name-keyed
layout, the step and index generators, the loss history).

A checkpoint holds ``model``, ``repa`` (None without REPA), ``optimizer``, ``scheduler``,
``model_config``, ``scene_config``, ``codec``, ``args`` (the run's resolved flags), ``step``
(the steps trained), ``history`` (per-step losses and learning rates) and ``rng`` (the
``step`` and ``index`` generators' states after the last step).
"""
from __future__ import annotations

import os

import torch
from torch import nn
from torch.distributed.checkpoint.state_dict import StateDictOptions, set_optimizer_state_dict

from .cache import _brief

__all__ = ["CHECKPOINT", "checkpoint_path", "read_checkpoint", "_restore_training",
           "_restore_weights"]

CHECKPOINT = "checkpoint.pt"
# What resuming needs beyond the weights; a checkpoint without them cannot continue exactly.
_RESUME_KEYS = ("model", "optimizer", "args", "step", "history", "rng", "model_config")


def checkpoint_path(path: str) -> str:
    """``path`` if it is a file, ``path/checkpoint.pt`` if it is a directory; raises
    ``FileNotFoundError`` when neither exists."""
    candidate = os.path.join(path, CHECKPOINT) if os.path.isdir(path) else path
    if not os.path.isfile(candidate):
        raise FileNotFoundError(f"no checkpoint at {candidate}")
    return candidate


def read_checkpoint(path: str, *, for_resume: bool = False, mmap: bool = False) -> dict:
    """The checkpoint dict at ``path`` (a run directory or the file), tensors on the CPU.

    ``mmap`` maps the file instead of reading it (cheap when only its flags are needed).
    Raises ``FileNotFoundError`` when absent and ``ValueError`` when it cannot be read or
    lacks what a run (``for_resume``: what resuming) needs.
    """
    path = checkpoint_path(path)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except Exception as exc:   # whatever torch raises for a damaged file
        raise ValueError(f"cannot read {path}: {_brief(exc)}") from None
    needed = _RESUME_KEYS if for_resume else ("model", "model_config", "scene_config",
                                               "codec", "args")
    missing = [k for k in needed if not isinstance(ckpt, dict) or k not in ckpt]
    if missing:
        raise ValueError(f"{path} is not a paiworld demo checkpoint with training state "
                         f"(missing {', '.join(missing)})")
    return ckpt


def _restore_weights(checkpoint: dict, model: nn.Module, repa: nn.Module | None) -> None:
    """Load the checkpoint's DiT and REPA weights into the (unsharded) modules."""
    model.load_state_dict(checkpoint["model"])
    if repa is not None:
        repa.load_state_dict(checkpoint["repa"])


def _restore_training(checkpoint: dict, model: nn.Module, repa: nn.Module | None,
                      optimizer: torch.optim.Optimizer, generators: dict[str, torch.Generator],
                      history: dict[str, list]) -> int:
    """Put the checkpoint's optimizer state, generator states and loss history back.

    Args:
        checkpoint: a ``read_checkpoint(..., for_resume=True)`` dict.
        model, repa: the modules whose parameters ``optimizer`` holds (names ``dit.*`` and
            ``repa.*``, the layout ``training._checkpoint_state`` saves).
        optimizer: built over the same parameters (its groups' hyper-parameters, ``lr`` and
            ``initial_lr`` included, become the saved ones).
        generators: ``{"step": ..., "index": ...}``, set to the saved states.
        history: the run's (empty) history lists, extended in place with the saved ones.

    Returns:
        the step the checkpoint reached.
    """
    modules = nn.ModuleDict({"dit": model} if repa is None else {"dit": model, "repa": repa})
    for group in optimizer.param_groups:
        group.setdefault("initial_lr", group["lr"])   # the loader matches the groups' keys
    set_optimizer_state_dict(modules, optimizer, checkpoint["optimizer"],
                             options=StateDictOptions(full_state_dict=True))
    for name, generator in generators.items():
        generator.set_state(checkpoint["rng"][name])
    if set(history) != set(checkpoint["history"]):
        raise ValueError(f"the checkpoint's history has {sorted(checkpoint['history'])}, this "
                         f"run records {sorted(history)}")
    for key, values in checkpoint["history"].items():
        history[key].extend(values)
    return int(checkpoint["step"])
