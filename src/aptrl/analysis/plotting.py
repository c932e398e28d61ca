"""Plotting helpers every figure of the package uses: the matplotlib import, saving, and
the settled y range of running ratios. A leaf: it imports nothing of aptrl, so the run
figures, the fin-ray figures and the baseline's figures can all use it without importing
each other.

Needs matplotlib (the ``plots`` extra).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def have_matplotlib() -> bool:
    """Whether the ``plots`` extra is installed (callers whose figures are optional ask)."""
    import importlib.util

    return importlib.util.find_spec("matplotlib") is not None


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the non-interactive Agg backend (figures are files, made on
    machines without a display), or a clear error naming the extra to install."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover
        raise RuntimeError("figures need matplotlib: pip install 'aptrl[plots]'") from exc
    return plt


def save_figure(fig: Any, out: Path, dpi: int = 120, tight: bool = True) -> Path:
    """Lay ``fig`` out, write it to ``out`` (making its folder) and close it. ``tight=False``
    crops at saving instead (for figures whose colour bar spans several axes)."""
    plt = pyplot()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if tight:
        fig.tight_layout()
        fig.savefig(out, dpi=dpi)
    else:
        fig.savefig(out, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return out


def fit_ylim_after(ax: Any, skip: int = 10) -> None:
    """Limit the y axis to the finite values of ``ax``'s lines past their first ``skip``
    points (running ratios swing wildly over the impulsive start), padded by 10 %."""
    settled = [np.asarray(line.get_ydata()[skip:], dtype=float) for line in ax.get_lines()]
    settled = [y[np.isfinite(y)] for y in settled]
    settled = [y for y in settled if y.size]
    if settled:
        lo, hi = min(float(y.min()) for y in settled), max(float(y.max()) for y in settled)
        pad = 0.1 * max(hi - lo, 1e-3)
        ax.set_ylim(lo - pad, hi + pad)
