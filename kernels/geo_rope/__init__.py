"""Geo-RoPE in Triton: ``rotation`` (``@triton.jit`` angle and rotation helpers, shared with
the attention kernels), ``kernel``, ``tiles`` (tile policy), ``launch`` (launcher) and ``op``
(custom ops, autograd and the backend's ``geo_rope`` / ``geo_rope_qk``)."""
