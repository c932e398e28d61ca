"""Figures from run folders: learning curves (the paper's strategy comparison) and telemetry.

Needs matplotlib (the ``plots`` extra). Each function returns the written paths.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from aptrl.analysis.plotting import pyplot, save_figure
from aptrl.analysis.runs import Run, load_run, reward_stages


def compare_learning_curves(
    runs: Sequence[Run], out: Path, title: str = "", labels: Sequence[str] | None = None
) -> Path:
    """The paper's strategy-comparison figure: test return vs interactions, vs wall time
    (linear), and vs wall time (log), one line per run (labelled ``APT-4`` etc. by default)."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    spans = []
    for k, run in enumerate(runs):
        label = labels[k] if labels else run.label
        ev = run.evals
        if not ev:
            continue
        order = np.argsort(ev["interactions"], kind="stable")
        x, t, y = ev["interactions"][order], ev["wall_time"][order], ev["test_return"][order]
        lines = axes[0].plot(np.maximum(x, 1), y, marker=".", label=label)
        axes[1].plot(t, y, marker=".", label=label)
        axes[2].plot(np.maximum(t, 1e-3), y, marker=".", label=label)
        spans.append(float(x.max()))
        _mark_stages(axes, run, lines[0].get_color())
    log_x = len(spans) > 1 and max(spans) > 20 * max(min(spans), 1.0)
    if log_x:  # budgets far apart (e.g. an equal-wall-time APT run): a linear axis hides the short runs
        axes[0].set_xscale("log")
    axes[0].set_xlabel("interactions (log)" if log_x else "interactions")
    axes[1].set_xlabel("wall time [s]")
    axes[2].set_xlabel("wall time [s] (log)")
    axes[2].set_xscale("log")
    from matplotlib.ticker import NullFormatter

    axes[2].xaxis.set_minor_formatter(NullFormatter())  # minor labels overlap on short spans
    for ax in axes:
        ax.set_ylabel("test return")
        ax.grid(alpha=0.3)
    axes[0].legend()
    if title:
        fig.suptitle(title)
    return save_figure(fig, out)


def _mark_stages(axes: Any, run: Run, colour: str) -> None:
    """Dashed lines where a reward schedule switches stage (``test_return`` changes reward there)."""
    m = run.metrics
    for name, start in reward_stages(run)[1:]:
        axes[0].axvline(max(start, 1), color=colour, ls="--", lw=0.8)
        axes[0].annotate(f" -> {name}", (max(start, 1), 0.98), xycoords=("data", "axes fraction"), va="top",
                         fontsize=9, color=colour)
        if m and "interactions" in m and len(m["interactions"]) > 1 and start <= m["interactions"].max():
            t = float(np.interp(start, m["interactions"], m["wall_time"]))
            for ax in axes[1:]:
                ax.axvline(max(t, 1e-3), color=colour, ls="--", lw=0.8)


def telemetry(run: Run, out: Path) -> Path:
    """Interactions and updates over time, learner/worker busy fractions, policy lag."""
    plt = pyplot()
    m = run.metrics
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    t = m.get("wall_time", np.zeros(0))
    if t.size:
        axes[0].plot(t, m["interactions"], label="interactions")
        axes[0].plot(t, m["updates"], label="updates")
        axes[0].set_xlabel("wall time [s]")
        axes[0].legend()
        axes[1].plot(t, m["learner_busy"], label="learner busy")
        axes[1].plot(t, m["worker_busy_mean"], label="worker busy (mean)")
        axes[1].plot(t, m["worker_busy_min"], label="worker busy (min)")
        axes[1].set_ylim(-0.05, 1.05)
        axes[1].set_xlabel("wall time [s]")
        axes[1].legend()
        axes[2].plot(t, m["policy_lag_mean"], marker=".", label="mean")
        axes[2].plot(t, m["policy_lag_max"], marker=".", label="max")
        axes[2].set_xlabel("wall time [s]")
        axes[2].set_ylabel("policy lag [updates]")
        axes[2].legend()
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle(f"{run.label}: {run.path.name}")
    return save_figure(fig, out)


def report(paths: Sequence[str | Path], out: Path | None = None, baseline: str | Path | None = None) -> list[Path]:
    """Figures of each run into its ``figures/``; with several runs, a comparison into ``out``
    (default: the first run's ``figures/compare.png``). Fin-ray runs also get the paper's
    control, reward-stage and trajectory figures (:mod:`aptrl.analysis.finray`), compared
    with the best sinusoids of the ``baseline`` folder when one is given; KS runs with
    stored test episodes the space-time figure (:mod:`aptrl.analysis.ks`)."""
    from aptrl.analysis.finray import finray_figures, read_baseline
    from aptrl.analysis.ks import ks_figures

    best = read_baseline(baseline) if baseline is not None else None
    runs = [load_run(p) for p in paths]
    written = []
    for run in runs:
        fig_dir = run.path / "figures"
        written.append(compare_learning_curves([run], fig_dir / "learning_curve.png", title=run.label))
        written.append(telemetry(run, fig_dir / "telemetry.png"))
        written.extend(finray_figures(run, best))
        written.extend(ks_figures(run))
    if len(runs) > 1:
        target = out or runs[0].path / "figures" / "compare.png"
        names = [r.label for r in runs]
        if len(set(names)) < len(names):  # APT-2 five times says nothing: name the folders
            names = [r.path.name for r in runs]
        written.append(compare_learning_curves(runs, target, labels=names))
    return written
