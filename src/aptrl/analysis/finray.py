"""The paper's fin-ray figures, from a run folder (and a baseline folder) alone.

- :func:`control_figure`: the learned control over one test episode (paper figures 5 and 9):
  actions a_i, root offset epsilon_i and accumulated thrust; thrust per control step and
  running efficiency against the sinusoidal baseline's best cases.
- :func:`reward_figure`: GSLF (paper figure 12 a-b): the normalised returns of r_GS, r_LF
  and the efficiency eta of the test episodes during training, solid where that reward
  was trained on, dashed where it only evaluates.
- :func:`trajectory_figure`: the test trajectories in state-action space (paper figure
  12 c-h): weights of the leading principal components per reward stage, the trajectories
  projected on the first two, and the paper's t-SNE map (scikit-learn, the ``tsne`` extra)
  coloured by reward stage and by the order the agent chose them over contours of r_GS,
  r_LF and eta.

Everything here reads ``eval.csv``, ``episodes/eval_*.npz`` and ``config.json`` of a run
and ``best.json`` and ``trajectories/`` of a baseline (``aptrl baseline``).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from aptrl.analysis.plotting import fit_ylim_after, pyplot, save_figure
from aptrl.analysis.runs import Run, load_episodes, reward_stages

#: the baseline's cases that a figure can compare with (keys of its best.json)
BASELINE_CASES = ("thrust", "efficiency", "unactuated")


def is_finray(run: Run) -> bool:
    """A run whose test episodes carry the fin ray's thrust, power and offset."""
    return {"test_thrust_sum", "test_power_sum", "test_efficiency_final", "test_epsilon_final"} <= set(run.evals)


_EPISODE_FILE = re.compile(r"eval_(\d+)\.npz")


def episode_files(run: Run) -> dict[int, Path]:
    """The evaluations' episode files by index (``episodes/eval_NNNNN.npz``; the evaluator's
    half-written ``*.tmp.npz`` are not among them)."""
    found = {}
    for f in (run.path / "episodes").glob("eval_*.npz"):
        m = _EPISODE_FILE.fullmatch(f.name)
        if m:
            found[int(m.group(1))] = f
    return dict(sorted(found.items()))


@dataclass
class Baseline:
    """A baseline folder's best cases (``thrust``, ``efficiency``, ``unactuated``: the
    best.json entries, each with ``series`` — ``thrust``, ``power``, ``efficiency``,
    ``epsilon`` per control step — from its trajectory), and how it was made."""

    path: Path
    cases: dict[str, dict[str, Any]]
    env_kwargs: dict[str, Any]
    git_commit: str

    def case(self, key: str) -> dict[str, Any]:
        if key not in self.cases:
            raise ValueError(f"{self.path} has no best {key!r} case (it has {sorted(self.cases)})")
        entry = self.cases[key]
        if "series" not in entry:
            raise FileNotFoundError(f"{self.path}: the best {key!r} case has no trajectory ({entry['trajectory']})")
        return entry


#: env arguments that change the reward, not the flow: a baseline serves runs of any reward
_REWARD_KWARGS = ("reward", "reward_constants")
_CONTROL_KWARGS = ("observation", "action_filter")
"""Env arguments that change what the policy sees or how its action becomes the offset, not
the flow: the baseline prescribes the offset at every numerical step, so its cases are the same."""


def read_baseline(path: str | Path) -> Baseline:
    """A baseline folder (``aptrl baseline``): its best cases with their per-step series."""
    from aptrl.baselines.cases import Case

    path = Path(path)
    best_file = path / "best.json"
    if not best_file.exists():
        raise FileNotFoundError(f"{path} is not a baseline folder (no best.json)")
    best = json.loads(best_file.read_text())
    meta_file = path / "config.json"
    meta = json.loads(meta_file.read_text()) if meta_file.exists() else {}
    cases = {}
    for key in BASELINE_CASES:
        if key not in best:
            continue
        entry = dict(best[key])
        traj = path / "trajectories" / f"{Case(entry['epsilon0'], entry['phi_deg']).name}.npz"
        entry["trajectory"] = str(traj)
        if traj.exists():
            with np.load(traj) as d:
                entry["series"] = {k: d[k] for k in ("thrust", "power", "efficiency", "epsilon")}
                entry["ray"] = d["ray"]
        cases[key] = entry
    return Baseline(path, cases, dict(meta.get("config", {}).get("env_kwargs", {})), str(meta.get("git_commit", "?")))


def check_baseline(run: Run, baseline: Baseline) -> None:
    """Refuse a baseline made in another environment setup than the run's (other episode
    length, grid, start, ...; the reward arguments, the observation and the action filter may
    differ). Equal arguments made by
    different commits can still mean different solver defaults: ``aptrl replay --baseline``
    re-runs the compared case and checks it against the stored series."""
    skip = _REWARD_KWARGS + _CONTROL_KWARGS
    mine = {k: v for k, v in run.config.get("env_kwargs", {}).items() if k not in skip}
    theirs = {k: v for k, v in baseline.env_kwargs.items() if k not in skip}
    if mine != theirs:
        keys = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
        raise ValueError(
            f"the baseline {baseline.path} was made with other env arguments than the run {run.path} "
            f"(differing: {', '.join(keys)}; baseline {theirs}, run {mine})")


def comparison_case(run: Run) -> str:
    """Which best sinusoid a run is compared with: the most efficient one for efficiency
    rewards (r_GS, r_LF, GSLF, efficiency increments), the strongest for thrust."""
    reward = str(run.config.get("reward") or run.config.get("env_kwargs", {}).get("reward", "thrust"))
    return "thrust" if reward == "thrust" else "efficiency"


def pick_episode(run: Run, eval_index: int | None = None, episode: int = 0) -> tuple[dict[str, Any], int]:
    """Test episode ``episode`` of evaluation ``eval_index`` (default: the last one)."""
    by_index = episode_files(run)
    if not by_index:
        raise FileNotFoundError(f"{run.path} has no test episodes (episodes/eval_*.npz)")
    index = max(by_index) if eval_index is None else eval_index
    if index not in by_index:
        raise FileNotFoundError(f"{run.path} has no evaluation {index}; it has {sorted(by_index)}")
    episodes = load_episodes(by_index[index])
    if not 0 <= episode < len(episodes):
        raise ValueError(f"evaluation {index} has {len(episodes)} test episodes, not episode {episode}")
    return episodes[episode], index


def _interactions_of(run: Run, index: int) -> int | None:
    ev = run.evals
    if "eval_index" in ev:
        hit = np.flatnonzero(ev["eval_index"] == index)
        if hit.size:
            return int(ev["interactions"][hit[0]])
    return None


def control_figure(
    run: Run,
    out: Path,
    baseline: Baseline | None = None,
    eval_index: int | None = None,
    case: str | None = None,
) -> Path:
    """Paper figures 5 and 9: one test episode of the learned policy.

    Left: actions a_i (dots, increments of the offset per control step), the offset
    epsilon_i (line) and the accumulated thrust sum_{j<=i} C_T,j (right axis). Middle:
    thrust per control step C_T,i; right: running efficiency eta_i = sum C_T / sum C_P;
    both against the baseline's ``case`` (default: :func:`comparison_case`) and the
    unactuated ray when a baseline is given.
    """
    plt = pyplot()
    ep, index = pick_episode(run, eval_index)
    phys = ep["physics"]
    steps = np.arange(1, len(ep["rewards"]) + 1)
    eps = phys["epsilon"]
    increments = np.diff(np.concatenate([[0.0], eps]))  # a_i = epsilon_i - epsilon_{i-1} (epsilon_0 = 0)
    case = case or comparison_case(run)

    fig, axes = plt.subplots(1, 3, figsize=(16, 4.2))
    ax = axes[0]
    ax.plot(steps, increments, ".", color="C0", label="action a_i = epsilon_i - epsilon_{i-1}")
    ax.plot(steps, eps, "-", color="C1", label="root offset epsilon_i")
    ax.set_xlabel("control step i")
    ax.set_ylabel("offset / increment (epsilon = dx / L)")
    twin = ax.twinx()
    twin.plot(steps, phys["thrust_cum"], "-", color="C2", label="accumulated thrust sum C_T")
    twin.set_ylabel("accumulated thrust sum_j<=i C_T,j", color="C2")
    handles = ax.get_legend_handles_labels()[0] + twin.get_legend_handles_labels()[0]
    ax.legend(handles, [str(h.get_label()) for h in handles], fontsize=8, loc="upper left")

    axes[1].plot(steps, phys["thrust"], color="C2", label="RL")
    axes[2].plot(steps, phys["efficiency"], color="C2", label="RL")
    if baseline is not None:
        check_baseline(run, baseline)
        for key, colour in ((case, "C3"), ("unactuated", "0.5")):
            entry = baseline.case(key)  # names a missing case or trajectory
            s = entry["series"]
            label = "unactuated" if key == "unactuated" else (
                f"best {key} sinusoid (eps0 {entry['epsilon0']:.4f}, phi {entry['phi_deg']:.0f})")
            n = np.arange(1, len(s["thrust"]) + 1)
            axes[1].plot(n, s["thrust"], color=colour, label=label)
            axes[2].plot(n, s["efficiency"], color=colour, label=label)
    axes[1].set_ylabel("thrust per control step C_T,i")
    axes[2].set_ylabel("running efficiency eta_i")
    fit_ylim_after(axes[2])
    for a in axes:
        a.grid(alpha=0.3)
    for a in axes[1:]:
        a.set_xlabel("control step i")
        a.legend(fontsize=8)
    at = _interactions_of(run, index)
    eta = phys["efficiency"][-1] if len(steps) else math.nan
    fig.suptitle(f"{run.label}: test episode of evaluation {index}"
                 + (f" ({at:,} interactions)" if at is not None else "")
                 + f", sum C_T = {phys['thrust'].sum():.1f}, eta = {eta:.3f}"
                 + (f", failed: {ep['failed']}" if ep["failed"] else ""))
    return save_figure(fig, out)


def eval_stages(run: Run) -> dict[int, str]:
    """The reward stage in force at each evaluation (``eval.csv``'s ``stage``), by index."""
    ev = run.evals
    if "stage" not in ev or "eval_index" not in ev:
        return {}
    return {int(i): str(s) for i, s in zip(ev["eval_index"], ev["stage"], strict=True)}


def _normalise(y: np.ndarray) -> np.ndarray:
    finite = y[np.isfinite(y)]
    if finite.size == 0:
        return y
    lo, hi = float(finite.min()), float(finite.max())
    return (y - lo) / (hi - lo) if hi > lo else np.zeros_like(y)


def reward_figure(run: Run, out: Path) -> Path:
    """Paper figure 12a (12b for a run trained on r_LF alone): returns of r_GS and r_LF and
    the efficiency eta of the test episodes, each min-max normalised over the run; solid
    where the run trained on that reward, dashed where it only evaluates (eta is never
    trained on: dotted). The right panel (eta itself) is not in the paper. Evaluations
    whose test episode diverged are left out and marked."""
    plt = pyplot()
    ev = run.evals
    order = np.argsort(ev["interactions"], kind="stable")
    x = ev["interactions"][order]
    failed = (ev["test_failed"][order] > 0) if "test_failed" in ev else np.zeros(len(x), dtype=bool)
    eta = np.where(failed, np.nan, ev["test_efficiency_final"][order])  # mean over the test episodes
    curves = {"gs": ("r_GS", "C4"), "lf": ("r_LF", "C1"), "dinkelbach": ("r_GS, Dinkelbach's lambda", "C2")}
    spans = reward_stages(run)
    stage = np.asarray([str(v) for v in ev["stage"]])[order] if "stage" in ev else np.full(len(x), "")
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    ax = axes[0]
    for name, (label, colour) in curves.items():
        col = f"test_return_{name}"
        if col not in ev:
            continue
        y = _normalise(np.where(failed, np.nan, ev[col][order]))
        ax.plot(x, y, "--", color=colour, lw=1, alpha=0.7)  # the whole run: evaluation only
        trained = stage == name
        if trained.any():
            ax.plot(np.where(trained, x, np.nan), np.where(trained, y, np.nan), "-", color=colour,
                    lw=2, marker=".")
        ax.plot([], [], "-", color=colour, lw=2, label=f"{label} (solid: trained on)")
    ax.plot(x, _normalise(eta), ":", color="C3", lw=2, marker=".", label="efficiency eta")
    for k, xf in enumerate(x[failed]):
        for a in axes:
            a.axvline(xf, color="C3", ls=":", lw=1, label="test episode diverged" if k == 0 else None)
    for name, start in spans[1:]:
        ax.axvline(start, color="0.4", ls="--", lw=0.8)
        ax.annotate(f" -> {name}", (start, 0.98), xycoords=("data", "axes fraction"), va="top", fontsize=9)
    ax.set_xlabel("interactions")
    ax.set_ylabel("normalised return (min-max over the run)")
    ax.legend(fontsize=8)
    axes[1].plot(x, eta, "-", color="C3", marker=".", label="eta = sum C_T / sum C_P (mean over test episodes)")
    axes[1].set_xlabel("interactions")
    axes[1].set_ylabel("test-episode efficiency eta")
    axes[1].legend(fontsize=8)
    for a in axes:
        a.grid(alpha=0.3)
    fig.suptitle(f"{run.label}: reward stages {str(run.config.get('reward'))!r}")
    return save_figure(fig, out)


def trajectory_matrix(run: Run, episode: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One row per evaluation: its test episode's observations and actions, flattened
    (the paper's 'state & action space of the testing trajectories'); with the index and
    the efficiency of each row's evaluation. Failed (diverged) episodes are left out."""
    rows, index, eta = [], [], []
    for i, f in episode_files(run).items():
        eps = load_episodes(f)
        if episode >= len(eps) or eps[episode]["failed"]:
            continue
        ep = eps[episode]
        rows.append(np.concatenate([ep["obs"][:-1].ravel(), ep["actions"].ravel()]))
        index.append(i)
        eta.append(float(ep["physics"]["efficiency"][-1]) if len(ep["rewards"]) else math.nan)
    if not rows:
        return np.zeros((0, 0)), np.zeros(0, dtype=int), np.zeros(0)
    n = max(len(r) for r in rows)
    keep = [k for k, r in enumerate(rows) if len(r) == n]
    return (np.stack([rows[k] for k in keep]), np.array([index[k] for k in keep], dtype=int),
            np.array([eta[k] for k in keep]))


def principal_components(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Explained-variance fractions and the projection of the rows of ``x`` on the principal
    axes. The features are used as they are, centred only: FinRay-v0's observations are
    dimensionless (u / v, y / L) and its actions lie in [-1, 1], while scaling each feature
    to unit variance would blow up probes that barely change into noise."""
    if x.shape[0] < 2:
        raise ValueError(f"need at least two trajectories for principal components, got {x.shape[0]}")
    centred = np.asarray(x, dtype=np.float64) - np.asarray(x, dtype=np.float64).mean(axis=0)
    u, s, _ = np.linalg.svd(centred, full_matrices=False)
    k = x.shape[0] - 1  # centred, k + 1 trajectories span at most k directions
    var = s[:k] ** 2
    if not var.sum() > 0:
        raise ValueError("the trajectories are all the same: no principal components")
    return var / var.sum(), (u * s)[:, :k]


def tsne_embedding(x: np.ndarray, seed: int = 0) -> np.ndarray:
    """The paper's 2-D t-SNE map of the trajectory rows of ``x`` (its figure 12d-h), with
    scikit-learn (the ``tsne`` extra). The features are centred like the principal
    components' (:func:`principal_components`); the perplexity is the usual 30 where there
    are enough trajectories and a third of them otherwise (it must stay below their number);
    the PCA start and a fixed seed make the map reproducible."""
    try:
        from sklearn.manifold import TSNE
    except ImportError as exc:
        raise RuntimeError("the t-SNE map needs scikit-learn: pip install 'aptrl[tsne]'") from exc
    n = x.shape[0]
    if n < 3:
        raise ValueError(f"need at least three trajectories for a t-SNE map, got {n}")
    centred = np.asarray(x, dtype=np.float64) - np.asarray(x, dtype=np.float64).mean(axis=0)
    perplexity = float(min(30.0, max(1.0, (n - 1) / 3.0)))
    tsne = TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=seed)
    return np.asarray(tsne.fit_transform(centred))


def eval_column(run: Run, column: str, index: np.ndarray) -> np.ndarray:
    """``eval.csv``'s ``column`` at the evaluations ``index`` (NaN where it has no row)."""
    ev = run.evals
    if column not in ev or "eval_index" not in ev:
        return np.full(len(index), np.nan)
    lookup = {int(i): float(v) for i, v in zip(ev["eval_index"], ev[column], strict=True)}
    return np.array([lookup.get(int(i), np.nan) for i in index])


def tsne_contours(run: Run, index: np.ndarray, eta: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """The quantities the t-SNE panels are contoured by, normalised to [0, 1] over the run:
    the returns of r_GS and r_LF of each trajectory's evaluation where ``eval.csv`` has them
    (else the run's own test return) and the trajectory's efficiency eta."""
    out = [(label, _normalise(eval_column(run, col, index)))
           for col, label in (("test_return_gs", "r_GS"), ("test_return_lf", "r_LF")) if col in run.evals]
    if not out:
        out.append(("test return", _normalise(eval_column(run, "test_return", index))))
    out.append(("efficiency eta", _normalise(np.asarray(eta, dtype=float))))
    return out


def _contour_panel(ax: Any, fig: Any, xy: np.ndarray, value: np.ndarray, order: np.ndarray, title: str) -> Any:
    """Filled contour of ``value`` over the embedded points (linear on their Delaunay
    triangles; truncated to the upper half of the range, the paper's 'high reward regions')
    and the points coloured by the order in which the agent chose them."""
    import matplotlib.tri as mtri

    ok = np.isfinite(value)
    if ok.sum() >= 3 and np.ptp(xy[ok], axis=0).min() > 0:
        try:
            tri = mtri.Triangulation(xy[ok, 0], xy[ok, 1])
            cs = ax.tricontourf(tri, value[ok], levels=np.linspace(0.5, 1.0, 11), cmap="YlOrRd", extend="neither")
            fig.colorbar(cs, ax=ax, label=f"normalised {title}")
        except (ValueError, RuntimeError):  # collinear points: no triangles to contour
            pass
    points = ax.scatter(xy[:, 0], xy[:, 1], c=order, cmap="viridis", s=36, edgecolors="k", zorder=3)
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    pad = 0.08 * np.maximum(hi - lo, 1e-9)  # the outermost points sit on the contour's hull: keep them inside
    ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
    ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
    ax.set_title(f"t-SNE, contour: {title} (upper half of its range)", fontsize=9)
    ax.set_xlabel("t-SNE 1")
    ax.set_ylabel("t-SNE 2")
    return points


def trajectory_figure(run: Run, out: Path, n_components: int = 45,
                      data: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> Path:
    """Paper figure 12 (c-h). Top: weights of the leading principal components of the test
    trajectories of each reward stage (log scale, as the paper's), all trajectories
    projected on the first two principal axes (coloured by eta; a linear map, kept beside
    the t-SNE one), and the t-SNE map coloured by reward stage over a contour of eta
    (12d). Bottom: the t-SNE map with the trajectories coloured by the order in which the
    agent chose them, over contours of r_GS, r_LF and eta (12e-g). k trajectories of a
    stage span at most k - 1 directions, so the weights say something only with many
    evaluations per stage (the paper's 45 components need 46); stages with fewer than three
    are left out of the weights panel. Without scikit-learn (or with fewer than three
    trajectories) the t-SNE panels say so. ``data``: :func:`trajectory_matrix` of the run,
    when the caller has it already."""
    plt = pyplot()
    x, index, eta = data if data is not None else trajectory_matrix(run)
    weights, proj = principal_components(x)
    stages = eval_stages(run)
    # no stage column: one group; otherwise an episode file without its eval.csv row (an
    # interrupted run) belongs to no group
    labels = np.array([stages.get(int(i), "") if stages else "all" for i in index])
    contours = tsne_contours(run, index, eta)
    fig, axes = plt.subplots(2, 3, figsize=(17, 10), layout="constrained")  # room for the colour bars
    top, bottom = axes[0], axes[1]
    for stage in dict.fromkeys(labels):  # in order of appearance
        mask = labels == stage
        if stage and mask.sum() >= 3:
            w, _ = principal_components(x[mask])
            m = min(n_components, len(w))
            top[0].plot(np.arange(1, m + 1), w[:m], marker=".", label=f"{stage} ({int(mask.sum())} trajectories)")
    top[0].set_yscale("log")
    if not top[0].lines:
        top[0].text(0.5, 0.5, "fewer than 3 test trajectories per stage", ha="center", va="center",
                    transform=top[0].transAxes)
    from matplotlib.ticker import MaxNLocator

    top[0].xaxis.set_major_locator(MaxNLocator(integer=True))
    top[0].set_xlabel("principal component")
    top[0].set_ylabel("fraction of variance")
    top[0].set_title("principal components per reward stage (12c)", fontsize=9)
    if top[0].lines:
        top[0].legend(fontsize=8)
    py = proj[:, 1] if proj.shape[1] > 1 else np.zeros(len(proj))
    points = top[1].scatter(proj[:, 0], py, c=eta, cmap="viridis", s=40, edgecolors="k")
    for j in range(len(index)):
        top[1].annotate(str(index[j]), (proj[j, 0], py[j]), fontsize=7, xytext=(3, 3), textcoords="offset points")
    fig.colorbar(points, ax=top[1], label="efficiency eta")
    top[1].set_xlabel(f"PC 1 ({weights[0]:.0%})")
    top[1].set_ylabel(f"PC 2 ({weights[1]:.0%})" if len(weights) > 1 else "PC 2")
    top[1].set_title("PCA projection (numbers: evaluation index)", fontsize=9)
    try:
        xy: np.ndarray | None = tsne_embedding(x)
        why = ""
    except (RuntimeError, ValueError) as exc:
        xy, why = None, str(exc)
    if xy is None:
        for ax in [top[2], *bottom]:
            ax.text(0.5, 0.5, why, ha="center", va="center", wrap=True, transform=ax.transAxes, fontsize=9)
            ax.set_axis_off()
    else:
        eta_norm = contours[-1][1]
        _contour_panel(top[2], fig, xy, eta_norm, np.arange(len(index)), "efficiency eta")
        top[2].collections[-1].remove()  # 12d colours the points by stage instead of by order
        for k, stage in enumerate(dict.fromkeys(labels)):
            mask = labels == stage
            top[2].scatter(xy[mask, 0], xy[mask, 1], color=f"C{k}", s=40, edgecolors="k", zorder=3,
                           label=stage or "(no eval.csv row)")
        top[2].legend(fontsize=8, title="reward stage")
        top[2].set_title("t-SNE map by reward stage, contour: eta (12d)", fontsize=9)
        order = None
        for ax, (name, value) in zip(bottom, contours, strict=False):
            order = _contour_panel(ax, fig, xy, value, np.arange(len(index)), name)
        for ax in bottom[len(contours):]:
            ax.set_axis_off()
        if order is not None:
            bar = fig.colorbar(order, ax=list(bottom), label="order chosen (k-th test trajectory)",
                               location="bottom", fraction=0.04, aspect=60)
            bar.ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    for a in [top[0], top[1]]:
        a.grid(alpha=0.3)
    few = "; with so few, the t-SNE map shows little beyond their order" if len(index) < 10 else ""
    fig.suptitle(f"{run.label}: test trajectories in state-action space ({len(index)} trajectories{few})")
    return save_figure(fig, out, tight=False)


def finray_figures(run: Run, baseline: Baseline | None = None) -> list[Path]:
    """Every fin-ray figure the run folder has the data for, into its ``figures/``."""
    written: list[Path] = []
    if not is_finray(run):
        return written
    fig_dir = run.path / "figures"
    if len(run.evals.get("interactions", ())) and {"test_return_gs", "test_return_lf"} & set(run.evals):
        written.append(reward_figure(run, fig_dir / "rewards.png"))
    if episode_files(run):
        written.append(control_figure(run, fig_dir / "control.png", baseline))
        data = trajectory_matrix(run)
        if data[0].shape[0] >= 2 and np.ptp(data[0], axis=0).max() > 0:
            written.append(trajectory_figure(run, fig_dir / "trajectories.png", data=data))
    return written
