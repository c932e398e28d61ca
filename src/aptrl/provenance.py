"""Where a result came from: package version, git commit, library versions, host, time.

Every run folder and every baseline case records this, so a copied folder still says which
code made it."""

from __future__ import annotations

import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import aptrl
from aptrl.machine import cpu_summary
from aptrl.solvers import revisions


def git_commit() -> str:
    """The commit of the aptrl source tree, or ``unknown`` outside a git checkout."""
    src = Path(aptrl.__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=src, capture_output=True, text=True, timeout=5, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=src, capture_output=True, text=True, timeout=5
        ).stdout.strip()
        return out + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def provenance() -> dict[str, Any]:
    import numpy
    import torch

    return {
        "aptrl_version": aptrl.__version__,
        "git_commit": git_commit(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": numpy.__version__,
        "host": platform.node(),
        "cpu": cpu_summary(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "argv": list(sys.argv),  # the command that made the result (``aptrl report`` shows it)
        # the numerics that made it (aptrl.solvers.revisions)
        "solver_revisions": {"fsi": revisions.FSI},
    }
