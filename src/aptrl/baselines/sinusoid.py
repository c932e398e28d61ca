"""The sinusoidal baseline (paper section 3.2): a grid search over prescribed root offsets

    epsilon(t) = epsilon0 sin(2 pi f t + phi),

epsilon0 from 0.0002 to 0.007 in steps of 0.0004 (18 values) and phi from 0 to 315 degrees
in steps of 45 (8 values): 144 episodes of the same environment the agent trains on, with
the offset prescribed at every numerical step instead of chosen by a policy.

One more episode with epsilon0 = 0 (the unactuated ray) is the reference of the phase
regions of Bodaghi et al.: each case has more thrust only, higher efficiency only, both,
or neither (``DIR/regions.json``, ``figures/regions.png``).

The search is resumable: each finished case is a small JSON file in ``DIR/cases/``
(written atomically), and a rerun skips it. ``DIR/baseline.csv`` collects all cases,
``DIR/best.json`` the best case for each objective (total thrust, efficiency) and the
unactuated reference, and ``DIR/figures/`` heatmaps over (epsilon0, phi) and the best
cases' time series (``best_series.png``).
"""

from __future__ import annotations

import csv
import json
import math
import multiprocessing as mp
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

EPSILON0 = tuple(round(0.0002 + 0.0004 * k, 6) for k in range(18))  # [paper]
PHI_DEG = tuple(range(0, 360, 45))  # [paper]


@dataclass(frozen=True)
class Case:
    epsilon0: float
    phi_deg: float

    @property
    def name(self) -> str:
        return f"eps{self.epsilon0:.4f}_phi{int(round(self.phi_deg)):03d}"

    def offset(self, env: Any, i: int) -> np.ndarray:
        """epsilon(t) = epsilon0 sin(2 pi f t + phi) at the ends of the numerical steps of
        control step ``i`` (1-based) of a FinRay-v0 ``env``; ``i = 0``: the offset at t = 0."""
        c = env.config
        omega, phi = 2 * math.pi * c.motion.frequency, math.radians(self.phi_deg)
        if i == 0:
            return np.array([self.epsilon0 * math.sin(phi)])
        t = ((i - 1) * env.n + np.arange(1, env.n + 1)) * c.dt
        return self.epsilon0 * np.sin(omega * t + phi)


#: the unactuated ray, the reference of the phase regions
REFERENCE = Case(0.0, 0.0)


def run_case(case: Case, env_kwargs: dict[str, Any], trajectory_dir: str | None = None) -> dict[str, Any]:
    """One episode with the sinusoidal offset; totals and efficiency (or the failure)."""
    import aptrl  # noqa: F401  (registers the env ids in a worker process)
    from aptrl.envs.finray import FinRayEnv
    from aptrl.provenance import git_commit

    env = FinRayEnv(**env_kwargs)
    env.reset(options={"epsilon": case.offset(env, 0)[0]})
    t0 = time.perf_counter()
    rows = []
    failed = ""
    for i in range(env.n_control):
        _, _, _, truncated, info = env.step_prescribed(case.offset(env, i + 1))
        if info.get("aborted"):
            failed = str(info["aborted"])
            break
        rows.append(
            [info[k] for k in ("thrust", "power", "efficiency", "epsilon", "thrust_physical", "power_physical")]
        )
        if truncated:
            break
    data = np.array(rows, dtype=np.float64).reshape(-1, 6)
    if trajectory_dir:
        np.savez_compressed(
            Path(trajectory_dir) / f"{case.name}.npz",
            thrust=data[:, 0],
            power=data[:, 1],
            efficiency=data[:, 2],
            epsilon=data[:, 3],
            ray=env.ray_positions(),
        )
    return {
        "epsilon0": case.epsilon0,
        "phi_deg": case.phi_deg,
        "total_thrust": float(data[:, 0].sum()),
        "total_power": float(data[:, 1].sum()),
        "efficiency": float(data[-1, 2]) if len(data) else math.nan,
        "total_thrust_physical": float(data[:, 4].sum()),
        "total_power_physical": float(data[:, 5].sum()),
        "control_steps": len(data),
        "failed": failed,
        "seconds": time.perf_counter() - t0,
        "git_commit": git_commit(),
    }


def _worker(args: tuple[Case, dict[str, Any], str]) -> tuple[Case, dict[str, Any]]:
    case, env_kwargs, out = args
    import torch

    torch.set_num_threads(1)
    result = run_case(case, env_kwargs, str(Path(out) / "trajectories"))
    path = Path(out) / "cases" / f"{case.name}.json"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(path)
    return case, result


def grid_search(
    out: str | Path,
    env_kwargs: dict[str, Any] | None = None,
    epsilon0: tuple[float, ...] = EPSILON0,
    phi_deg: tuple[float, ...] = PHI_DEG,
    workers: int = 1,
    progress: bool = True,
    retry_failed: bool = False,
) -> list[dict[str, Any]]:
    """Run every case not yet in ``out/cases`` (in parallel), then write the summary files.

    ``retry_failed`` also reruns the cases whose simulation diverged (after a solver fix);
    each case records the git commit that computed it.
    """
    out = Path(out)
    env_kwargs = dict(env_kwargs or {})
    for sub in ("cases", "trajectories", "figures"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    meta = out / "config.json"
    setup = {"env_kwargs": env_kwargs, "epsilon0": list(epsilon0), "phi_deg": list(phi_deg)}
    if meta.exists():
        previous = json.loads(meta.read_text()).get("config", {})
        if previous.get("env_kwargs") != env_kwargs:
            raise ValueError(
                f"{out} holds a baseline with other env_kwargs ({previous.get('env_kwargs')}); "
                "use another --out to run a different setup"
            )
    from aptrl.provenance import provenance

    meta.write_text(json.dumps({"kind": "baseline", "config": setup, **provenance()}, indent=2))
    cases = [Case(e, p) for e in epsilon0 for p in phi_deg]
    def needed(c: Case) -> bool:
        path = out / "cases" / f"{c.name}.json"
        return not path.exists() or (retry_failed and bool(json.loads(path.read_text())["failed"]))

    todo = [c for c in [*cases, REFERENCE] if needed(c)]
    done = len(cases) + 1 - len(todo)
    if progress:
        retry = " (failed ones rerun)" if retry_failed else ""
        print(f"baseline: {len(cases)} cases and the unactuated reference, {done} done{retry}, "
              f"{len(todo)} to run on {workers} worker(s)")
    if todo:
        from aptrl.processes import single_threaded_children

        args = [(c, env_kwargs, str(out)) for c in todo]
        if workers == 1:
            results = map(_worker, args)
            _consume(results, len(todo), progress)
        else:
            with single_threaded_children():
                pool = mp.get_context("spawn").Pool(workers)
            with pool:
                _consume(pool.imap_unordered(_worker, args), len(todo), progress)
    return summarize(out, cases)


def _consume(results: Any, total: int, progress: bool) -> None:
    from tqdm.auto import tqdm

    with tqdm(total=total, disable=not progress, unit="case") as bar:
        for case, r in results:
            bar.set_postfix(case=case.name, thrust=f"{r['total_thrust']:.3g}", eta=f"{r['efficiency']:.3g}")
            bar.update()


def summarize(out: Path, cases: list[Case], reference: Case | None = REFERENCE) -> list[dict[str, Any]]:
    """``baseline.csv``, ``best.json``, ``regions.json`` and the figures from the finished cases.

    ``reference`` (the unactuated ray, epsilon0 = 0) is kept out of the grid's rows; with it
    each case is put in a phase region by comparing it with the unactuated ray
    (:func:`regions`).
    """
    rows = []
    for c in cases:
        path = out / "cases" / f"{c.name}.json"
        if path.exists():
            rows.append(json.loads(path.read_text()))
    if not rows:
        return rows
    cols = list(rows[0])
    with (out / "baseline.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    ok = [r for r in rows if not r["failed"]]
    best: dict[str, Any] = {}
    if ok:
        best = {
            "thrust": max(ok, key=lambda r: r["total_thrust"]),
            "efficiency": max(ok, key=lambda r: r["efficiency"]),
            "cases": len(rows),
            "failed": len(rows) - len(ok),
        }
    ref_path = out / "cases" / f"{reference.name}.json" if reference is not None else None
    ref = json.loads(ref_path.read_text()) if ref_path is not None and ref_path.exists() else None
    if ref is not None and not ref["failed"]:
        best["unactuated"] = ref
        labelled = regions(rows, ref)
        counts = {name: sum(1 for r in labelled if r["region"] == name) for name in REGIONS}
        (out / "regions.json").write_text(
            json.dumps({"reference": {k: ref[k] for k in ("total_thrust", "efficiency")}, "counts": counts,
                        "cases": labelled}, indent=1)
        )
        region_map(labelled, out / "figures" / "regions.png")
    (out / "best.json").write_text(json.dumps(best, indent=2))
    heatmaps(rows, out / "figures")
    best_series(out, best)
    return rows


def best_series(out: Path, best: dict[str, Any]) -> None:
    """Thrust coefficient and running efficiency per control step of the best cases and the
    unactuated ray, from their trajectories."""
    plt = _plt()
    picks = [(k, best[k]) for k in ("thrust", "efficiency", "unactuated") if k in best]
    if plt is None or not picks:  # pragma: no cover
        return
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
    from aptrl.analysis.figures import fit_ylim_after

    fit_ylim_after(axes[1])  # past the impulsive start
    for ax in axes:
        ax.set_xlabel("control step i")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    fig.suptitle("sinusoidal baseline: best cases and the unactuated ray")
    fig.tight_layout()
    fig.savefig(out / "figures" / "best_series.png", dpi=120)
    plt.close(fig)


#: phase regions relative to the unactuated ray (Bodaghi et al.): more thrust only, higher
#: efficiency only, both, or neither
REGIONS = ("thrust", "efficiency", "both", "neither", "failed")


def regions(rows: list[dict[str, Any]], reference: dict[str, Any]) -> list[dict[str, Any]]:
    """Each case with its region: total thrust and/or efficiency above the unactuated ray's."""
    out = []
    for r in rows:
        if r["failed"]:
            region = "failed"
        else:
            more_thrust = r["total_thrust"] > reference["total_thrust"]
            more_eff = r["efficiency"] > reference["efficiency"]
            region = ("both" if more_eff else "thrust") if more_thrust else ("efficiency" if more_eff else "neither")
        out.append({"epsilon0": r["epsilon0"], "phi_deg": r["phi_deg"], "region": region,
                    "thrust_gain": r["total_thrust"] / reference["total_thrust"] - 1.0,
                    "efficiency_gain": r["efficiency"] / reference["efficiency"] - 1.0})
    return out


def _plt() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover
        return None
    return plt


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


def region_map(labelled: list[dict[str, Any]], path: Path) -> None:
    """Categorical map of :func:`regions` over (epsilon0, phi)."""
    plt = _plt()
    if plt is None:  # pragma: no cover
        return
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
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def heatmaps(rows: list[dict[str, Any]], fig_dir: Path) -> None:
    """Total thrust and efficiency over (epsilon0, phi); diverged cases crossed. Efficiency is
    shown only where the total thrust is positive: a ray with net drag has no propulsive
    efficiency (its ratio goes to minus infinity as the thrust falls through zero)."""
    plt = _plt()
    if plt is None:  # pragma: no cover
        return
    eps, phis, extent = _axes(rows)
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
        fig.tight_layout()
        fig.savefig(fig_dir / f"{key}.png", dpi=120)
        plt.close(fig)


def calibrate(baseline_dir: str | Path) -> dict[str, float]:
    """Constants of r_GS from a finished baseline [derived, REFERENCE.md section 1].

    The derivation of r_GS (paper section 4.2.1) treats c1 as a typical episode total power
    and c2 as a typical episode total thrust; we take them from the most efficient
    sinusoid, the region GSLF's first stage should lead to. c3 makes one control step's
    relative change of thrust move r_GS by about one: c3 = N c1 / c2; c4 = 1 as the paper.
    """
    out = Path(baseline_dir)
    best_file = out / "best.json"
    if not best_file.exists():
        raise FileNotFoundError(f"{out} has no best.json: run `aptrl baseline finray --out {out}` first")
    best = json.loads(best_file.read_text())
    if not best:
        raise ValueError(f"{out}: no successful baseline case to calibrate from")
    e = best["efficiency"]
    c1, c2 = float(e["total_power"]), float(e["total_thrust"])
    if not (c1 > 0 and c2 > 0):
        raise ValueError(f"{out}: the most efficient case has total power {c1} and thrust {c2}; need both > 0")
    constants = {"c1": c1, "c2": c2, "c3": e["control_steps"] * c1 / c2, "c4": 1.0}
    (out / "calibration.json").write_text(json.dumps(constants, indent=2))
    return constants
