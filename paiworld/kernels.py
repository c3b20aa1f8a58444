"""``paiworld.kernels``: the Triton kernels, one subpackage per op.

- ``geo_rope``: Geo-RoPE of q (and k), forward and transposed rotation; its ``rotation``
  module holds the ``@triton.jit`` angle and rotation helpers the attention kernels reuse.
- ``attention``: flash-style cross-view attention with Geo-RoPE folded in, forward and
  backward.
- ``attention_gluon``: the attention forward for sm_90 in Gluon (TMA, mbarrier rings,
  warpgroup MMA, warp specialisation), which ``attention``'s launcher runs where it applies.
- ``rope``, ``qk_norm_rope``: rotary embedding from precomputed angles, and the per-head
  RMSNorm fused with either rotation.
- ``relation_loss``: the anchor-sampled relation loss with its gradient.

Each subpackage reads top-down in layers, one file each: ``kernel``/``forward``/``backward``
(the ``@triton.jit`` code), ``tiles`` (the tile policy: a frozen dataclass built by one
function from the shape and the target, passed explicitly to the launchers), ``launch`` (the
launchers: no autograd, inputs validated by ``paiworld.ops``) and ``op`` (the
``torch.library`` custom ops with their fake and autograd, and the backend's entry points
with the signatures of ``paiworld.reference``). Importing this package imports no Triton;
``paiworld.ops`` imports a subpackage on its first call.

The modules live in the project's top-level ``kernels/`` directory, which has no
``__init__.py``; this module is the package (a module with a ``__path__`` is a package) and
names that directory as its path: ``paiworld/kernels/`` beside this file in an installed
wheel, the top-level ``kernels/`` in a source tree.
"""
from __future__ import annotations

from pathlib import Path

__all__: list[str] = []


def _kernel_dir() -> str:
    here = Path(__file__).resolve().parent
    for candidate in (here / "kernels", here.parent / "kernels"):
        if (candidate / "geo_rope" / "rotation.py").is_file():
            return str(candidate)
    raise ImportError(f"paiworld.kernels: the Triton kernel modules are missing (looked in "
                      f"{here / 'kernels'} and {here.parent / 'kernels'})")


__path__ = [_kernel_dir()]
