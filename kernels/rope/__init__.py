"""Rotary embedding from precomputed angles in Triton: ``kernel``, ``tiles`` (tile policy),
``launch`` (launcher) and ``op`` (custom ops, autograd and the backend's ``rope`` /
``rope_qk``)."""
