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
from pathlib import Path
from typing import Any

import numpy as np

from aptrl.analysis.baseline import best_series, heatmaps, region_map
from aptrl.analysis.plotting import have_matplotlib
from aptrl.baselines.cases import EPSILON0, PHI_DEG, REFERENCE, REGIONS, Case

__all__ = ["EPSILON0", "PHI_DEG", "REFERENCE", "REGIONS", "Case", "calibrate", "grid_search", "regions", "run_case",
           "summarize"]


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
    (out / "best.json").write_text(json.dumps(best, indent=2))
    if have_matplotlib():  # the figures are the plots extra; the numbers above are complete without
        if ref is not None and not ref["failed"]:
            region_map(labelled, out / "figures" / "regions.png")
        heatmaps(rows, out / "figures")
        best_series(out, best)
    return rows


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


def calibrate(baseline_dir: str | Path) -> dict[str, float]:
    """Constants of r_GS from a finished baseline [derived, docs/physics.md, "GSLF reward constants"].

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
