"""The package version (a leaf module: the C++ build cache keys on it, and setup reads it)."""
__version__ = "0.1.0"
