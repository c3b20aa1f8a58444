"""Experiments built on the demo's training run (``paiworld.demo``).

- ``ablation``: the PAIWorld ablation, a 2 x 2 grid over geometry-aware cross-view attention
  and Latent 3D-REPA on a flat multi-view backbone, over several seeds
  (``python -m paiworld.experiments.ablation``);
- ``ablation_report``: its table, bar chart and side-by-side sample grids.
"""
__all__: list[str] = []
