"""Gluon attention forward for sm_90: ``forward`` (kernels), ``tiles`` (policy), ``launch``."""
