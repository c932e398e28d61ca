"""Where the package caches what is expensive to compute and the same every time (the KS
start-state bank, FinRay-v0's periodic start): ``$APTRL_CACHE_DIR``, else
``~/.cache/aptrl``. The keys of the cached files hash everything that changes them, so a
stale file is never reused; deleting the folder only costs the recomputation."""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    """The cache folder (not created here: writers make it when they first write)."""
    env = os.environ.get("APTRL_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "aptrl"
