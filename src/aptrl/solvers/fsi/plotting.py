"""Figures of the fin-ray flow (needs the ``plots`` extra, matplotlib).

``docs/finray_vorticity.png`` is made by::

    python -m aptrl.solvers.fsi.plotting docs/finray_vorticity.png --cycles 2
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from .simulation import FinRayConfig, FinRaySimulation, FlowFields

#: the default view, ``(x_min, x_max, y_min, y_max)`` in ray lengths from the mean root
WINDOW = (-1.0, 5.0, -2.0, 2.0)


def draw_vorticity(ax: Any, fields: FlowFields, ray: np.ndarray, config: FinRayConfig,
                   limit: float | None = None, window: tuple[float, float, float, float] = WINDOW) -> Any:
    """Vorticity (1/s) of ``fields`` with the ray ``(n, 2)`` (m) overlaid on ``ax``; returns the
    image (for a colour bar). ``limit`` defaults to the 99.5th percentile of |omega| in view."""
    L = config.length
    x0, y0 = config.motion.root
    x, y = (fields.x - x0) / L, (fields.y - y0) / L
    omega = fields.vorticity
    limit = limit or vorticity_limit(fields, config, window)
    image = ax.pcolormesh(x, y, omega.T, cmap="RdBu_r", vmin=-limit, vmax=limit, shading="nearest")
    ax.plot((ray[:, 0] - x0) / L, (ray[:, 1] - y0) / L, color="limegreen", lw=2.5)
    ax.set_xlim(window[0], window[1])
    ax.set_ylim(window[2], window[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x / L")
    ax.set_ylabel("y / L")
    return image


def vorticity_limit(fields: FlowFields, config: FinRayConfig,
                    window: tuple[float, float, float, float] = WINDOW) -> float:
    """The 99.5th percentile of |vorticity| inside ``window``: a colour range that one
    shed vortex core does not wash out."""
    L = config.length
    x0, y0 = config.motion.root
    x, y = (fields.x - x0) / L, (fields.y - y0) / L
    inside = np.ix_((x >= window[0]) & (x <= window[1]), (y >= window[2]) & (y <= window[3]))
    return float(np.percentile(np.abs(fields.vorticity[inside]), 99.5))


def plot_vorticity(sim: FinRaySimulation, path: str, limit: float | None = None,
                   window: tuple[float, float, float, float] = WINDOW) -> None:
    """Vorticity (1/s) with the ray overlaid, saved to ``path``.

    ``window`` is ``(x_min, x_max, y_min, y_max)`` in ray lengths from the mean root
    position; the grid cells are drawn as they are (stretched ones look coarse).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    aspect = (window[3] - window[2]) / (window[1] - window[0])
    fig, ax = plt.subplots(figsize=(9, 9 * aspect + 0.6), dpi=120)
    image = draw_vorticity(ax, sim.fields(), sim.ray.positions, sim.config, limit, window)
    ax.set_title(f"vorticity, t = {sim.time:.3f} s ({sim.time * sim.config.motion.frequency:.2f}"
                 f" cycles), Re = {sim.config.reynolds:.0f}, epsilon = {round(sim.epsilon, 4) + 0.0:.4f}")
    fig.colorbar(image, ax=ax, label="vorticity (1/s)", shrink=0.8)
    fig.tight_layout()
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("path")
    parser.add_argument("--cycles", type=float, default=2.0)
    parser.add_argument("--epsilon0", type=float, default=0.0,
                        help="amplitude of a sinusoidal root offset in phase with the pitch")
    args = parser.parse_args()
    sim = FinRaySimulation()
    f, dt = sim.config.motion.frequency, sim.config.dt
    for k in range(round(args.cycles / (f * dt))):
        sim.step(args.epsilon0 * np.sin(2 * np.pi * f * (k + 1) * dt))
    plot_vorticity(sim, args.path)


if __name__ == "__main__":
    main()
