"""Flash-style cross-view attention in Triton, Geo-RoPE folded in: ``tile_ops``
(``@triton.jit`` tile loads, stores and rotation), ``forward`` and ``backward`` (the kernels),
``tiles`` (tile policy), ``launch`` (launchers) and ``op`` (custom ops, autograd and the
backend's ``cross_view_attention``)."""
