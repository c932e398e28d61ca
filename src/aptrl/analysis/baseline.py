"""Figures of a sinusoidal-baseline folder (``aptrl baseline``): heatmaps of total thrust
and efficiency over (epsilon0, phi), the map of phase regions relative to the unactuated
ray, and the best cases' time series. The search (:mod:`aptrl.baselines.sinusoid`) calls
these after each summary; they read only the rows and files it wrote.

Needs matplotlib (the ``plots`` extra).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from aptrl.analysis.plotting import fit_ylim_after, pyplot, save_figure
from aptrl.baselines.cases import REGIONS, Case


def best_series(out: Path, best: dict[str, Any]) -> list[Path]:
    """Thrust coefficient and running efficiency per control step of the best cases and the
    unactuated ray, from their trajectories, into ``out/figures/best_series.png``."""
    picks = [(k, best[k]) for k in ("thrust", "efficiency", "unactuated") if k in best]
    if not picks:
        return []
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for key, r in picks:
        path = out / "trajectories" / f"{Case(r['epsilon0'], r['phi_deg']).name}.npz"
        if not path.exists():
            continue
        with np.load(path) as d:
            label = f"{key}: eps0 {r['epsilon0']:.4f}, phi {r['phi_deg']:.0f}"
            axes[0].plot(d["thrust"], label=label)
            axes[1].plot(d["efficiency"], label=label)
    axes[0].set_ylabel("C_T,i")
    axes[1].set_ylabel("running efficiency eta_i")
    fit_ylim_after(axes[1])  # past the impulsive start
    for ax in axes:
        ax.set_xlabel("control step i")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    fig.suptitle("sinusoidal baseline: best cases and the unactuated ray")
    return [save_figure(fig, out / "figures" / "best_series.png")]


def _axes(rows: list[dict[str, Any]]) -> tuple[list[float], list[float], tuple[float, float, float, float]]:
    eps = sorted({r["epsilon0"] for r in rows})
    phis = sorted({r["phi_deg"] for r in rows})
    de = (eps[1] - eps[0]) / 2 if len(eps) > 1 else 2e-4
    dp = (phis[1] - phis[0]) / 2 if len(phis) > 1 else 22.5
    return eps, phis, (eps[0] - de, eps[-1] + de, phis[0] - dp, phis[-1] + dp)


def _mark_failed(ax: Any, points: list[tuple[float, float]]) -> None:
    """Cross the (epsilon0, phi) of diverged cases."""
    if points:
        e, p = zip(*points, strict=True)
        ax.plot(e, p, "kx", ms=8, label="diverged")


def region_map(labelled: list[dict[str, Any]], path: Path) -> Path:
    """Categorical map of the phase regions (:func:`aptrl.baselines.sinusoid.regions`) over
    (epsilon0, phi)."""
    plt = pyplot()
    from matplotlib.colors import ListedColormap

    eps, phis, extent = _axes(labelled)
    grid = np.full((len(phis), len(eps)), np.nan)
    for r in labelled:
        grid[phis.index(r["phi_deg"]), eps.index(r["epsilon0"])] = REGIONS.index(r["region"])
    colours = ["tab:orange", "tab:blue", "tab:green", "lightgrey", "white"]
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.imshow(grid, origin="lower", aspect="auto", cmap=ListedColormap(colours), vmin=-0.5,
              vmax=len(REGIONS) - 0.5, extent=extent, interpolation="nearest")
    for name, colour in zip(REGIONS[:4], colours, strict=False):
        ax.plot([], [], "s", color=colour, ms=10, label=f"{name} ({int(np.sum(grid == REGIONS.index(name)))})")
    _mark_failed(ax, [(r["epsilon0"], r["phi_deg"]) for r in labelled if r["region"] == "failed"])
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), title="better than unactuated")
    ax.set_xlabel("epsilon0")
    ax.set_ylabel("phi [deg]")
    ax.set_title("sinusoidal baseline: phase regions")
    return save_figure(fig, path)


def heatmaps(rows: list[dict[str, Any]], fig_dir: Path) -> list[Path]:
    """Total thrust and efficiency over (epsilon0, phi); diverged cases crossed. Efficiency is
    shown only where the total thrust is positive: a ray with net drag has no propulsive
    efficiency (its ratio goes to minus infinity as the thrust falls through zero)."""
    plt = pyplot()
    eps, phis, extent = _axes(rows)
    written = []
    for key, label in (("total_thrust", "total thrust coefficient sum_i C_T,i"), ("efficiency", "efficiency eta")):
        grid = np.full((len(phis), len(eps)), np.nan)
        for r in rows:
            if not r["failed"] and (key != "efficiency" or r["total_thrust"] > 0):
                grid[phis.index(r["phi_deg"]), eps.index(r["epsilon0"])] = r[key]
        fig, ax = plt.subplots(figsize=(8, 4))
        ax.set_facecolor("lightgrey")
        im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis", extent=extent, interpolation="nearest")
        fig.colorbar(im, ax=ax, label=label)
        ax.set_xlabel("epsilon0")
        ax.set_ylabel("phi [deg]")
        if np.isfinite(grid).any():
            j, i = np.unravel_index(np.nanargmax(grid), grid.shape)
            ax.plot(eps[i], phis[j], "r*", ms=14, label="best")
        _mark_failed(ax, [(r["epsilon0"], r["phi_deg"]) for r in rows if r["failed"]])
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper right")
        note = "; grey: net drag" if key == "efficiency" else ""
        ax.set_title(f"sinusoidal baseline: {label}{note}")
        written.append(save_figure(fig, fig_dir / f"{key}.png"))
    return written
