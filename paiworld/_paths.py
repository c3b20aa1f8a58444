"""Where paiworld keeps its caches (a leaf module: no paiworld imports)."""
from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_root"]


def cache_root() -> Path:
    """``$PAIWORLD_CACHE_DIR``, else ``$XDG_CACHE_HOME/paiworld``, else ``~/.cache/paiworld``;
    each cache (the C++ builds, the demo's data) is a folder of it."""
    root = os.environ.get("PAIWORLD_CACHE_DIR")
    if root:
        return Path(root).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "paiworld"
