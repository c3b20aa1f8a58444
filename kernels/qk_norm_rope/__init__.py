"""Fused per-head RMSNorm + rotary embedding of q and k in Triton: ``kernel``, ``tiles`` (tile
policy), ``launch`` (launchers) and ``op`` (custom op, autograd and the backend's
``qk_norm_rope``)."""
