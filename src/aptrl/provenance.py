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

#: Outputs the project itself writes into its tree (benchmark figures, published runs): a change
#: there does not make the code that produced the next result differ from its commit.
OUTPUT_PATHS = ("benchmarks/results", "docs/results")


def git_commit(where: Path | None = None) -> str:
    """The commit of the aptrl source tree (or of the checkout holding ``where``), with
    ``-dirty`` if a tracked file differs from it outside :data:`OUTPUT_PATHS`, or ``unknown``
    outside a git checkout."""
    src = Path(aptrl.__file__).resolve().parent if where is None else Path(where)
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=src, capture_output=True, text=True, timeout=5, check=True
        ).stdout.strip()
        excluded = [f":(top,exclude){path}" for path in OUTPUT_PATHS]
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", *excluded], cwd=src,
            capture_output=True, text=True, timeout=5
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
