"""The cost model (``aptrl.analysis.cost_model``) against short KS runs on this machine.

Three regimes, each run as ST, SPT-2 and APT-2 for ``--seconds`` of wall time (the env
regime 1.5 times that: its 50 ms steps take a while to fill the first batch):

- ``learner``: plain KS (a ~0.3 ms CPU-bound step), SAC 2 x 64 at batch 64, one update
  per interaction: the learner binds every strategy (a small network, so that APT-2's
  learner makes up within seconds for what its free workers collected before auto
  measured them and paused them);
- ``balanced``: KS with a sleeping step cost of ``--balanced-cost`` seconds, SAC 2 x 256 at
  batch 256, and the U that makes ``t_env / 2 = U t_upd`` for the ``t_upd`` measured before
  the runs, where APT-2's advantage is largest;
- ``env``: KS with a 50 ms, sigma 0.5 sleeping step cost and a tenth of that U: the
  workers bind.

Every run uses 1 learner thread (so that ``t_upd`` is the same in all three strategies)
and no periodic evaluation. From each regime's ST run the script takes the primitives
(``measure_run``: the worker's wall and CPU seconds per step, the learner's wall seconds per
update, as the loaded machine gave them: ST runs one of its processes at a time, so only
other jobs are in them), and predicts the
seconds per interaction of all three strategies at the U each run achieved, with the
machine's cores shared by workers and learner; it compares them with each run's measured
seconds per interaction (after start-up). A hit is within ``--tolerance`` (20 %). What the
ST run took beyond the model's steps and updates is the lock-step hand-over per iteration
(``st_handover_s``); SPT-2 is also predicted with it (``from_st_with_handover``).
``--reuse`` keeps the finished runs of an earlier call in ``--runs`` and makes the rest.

    python benchmarks/cost_model_check.py [--seconds 60] [--runs /work/runs/cost_model_check]

Writes results/cost_model_check.json, naming the CPU and the load average around each run.
The machine may be shared: the figures carry its noise.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from aptrl.analysis.cost_model import Measured, measure_run, predict
from aptrl.machine import usable_cores
from harness import RESULTS, machine, run, sac_on_ks_sized_data

STRATEGIES = (("st", 1), ("spt", 2), ("apt", 2))
HIDDEN, BATCH = (256, 256), 256
SMALL, SMALL_BATCH = (64, 64), 64
SKIP_S = 10.0  # seconds after the first update left out of the measurement (start-up, catch-up)


def time_updates(hidden: tuple[int, ...] = HIDDEN, batch: int = BATCH, threads: int = 1, rounds: int = 3,
                 n: int = 10) -> float:
    """Median seconds per SAC update (KS-sized transitions) on this machine now."""
    from aptrl.replay.prefetch import batch_source

    agent, buf = sac_on_ks_sized_data(hidden, batch, threads)
    times = []
    with batch_source(buf, batch, agent.device, 0) as src:
        for _ in range(3):
            agent.step(src.next())
        for _ in range(rounds):
            t0 = time.perf_counter()
            for _ in range(n):
                agent.step(src.next())
            agent.metrics()
            times.append((time.perf_counter() - t0) / n)
    return float(np.median(times))


def regimes(t_upd: float, balanced_cost: float) -> dict[str, dict[str, Any]]:
    u_bal = float(f"{min(4.0, max(0.02, balanced_cost / (2 * t_upd))):.3g}")
    u_env = float(f"{u_bal / 10:.3g}")
    # the env regime's 50 ms steps need more time to fill a batch before the first update
    big = {"hidden": HIDDEN, "batch_size": BATCH}
    return {
        "learner": {"max_utd": "1", "time_factor": 1.0, "agent": {"hidden": SMALL, "batch_size": SMALL_BATCH}},
        "balanced": {"max_utd": str(u_bal), "step_cost": balanced_cost, "time_factor": 1.0, "agent": big},
        "env": {"max_utd": str(u_env), "step_cost": 0.05, "step_cost_sigma": 0.5, "time_factor": 1.5,
                "agent": big},
    }


def config_of(regime: dict[str, Any], strategy: str, workers: int, seconds: float) -> dict[str, Any]:
    return {
        "env": "ks",
        "strategy": strategy,
        "workers": workers,
        "interactions": 10**7,
        "time_limit": seconds * regime["time_factor"],
        "learner_threads": 1,
        "metrics_interval": 2.0,
        "agent": regime["agent"],
        "step_cost": regime.get("step_cost", 0.0),
        "step_cost_sigma": regime.get("step_cost_sigma", 0.0),
        "schedule": {"max_utd": regime["max_utd"], "learning_starts": regime["agent"]["batch_size"],
                     "random_steps": regime["agent"]["batch_size"]},
    }


def compare(ref: Measured, m: Measured, cores: float, tolerance: float, t_sync: float) -> dict[str, Any]:
    """The run ``m`` against the model fed with ``ref``'s primitives at ``m``'s achieved U,
    with its own, and (lock-step runs) with ``ref``'s primitives and the hand-over ``t_sync``
    left over in the ST run."""
    out: dict[str, Any] = {"measured_s_per_interaction": m.seconds_per_interaction, "utd": m.utd,
                           "updates_per_s": m.updates_per_s}
    if not (math.isfinite(m.seconds_per_interaction) and math.isfinite(m.utd)):
        out["error"] = "no interactions in the measured span (the workers paused throughout)"
        return out
    sources: list[tuple[str, Measured, float]] = [("from_st", ref, 0.0), ("from_own", m, 0.0)]
    if m.strategy == "spt":
        sources.append(("from_st_with_handover", ref, t_sync))
    for name, source, sync in sources:
        p = source.primitives(cores=cores, utd=m.utd, t_sync=sync)
        predicted = predict(p, m.strategy, m.workers)
        error = predicted / m.seconds_per_interaction - 1.0
        out[name] = {"predicted_s_per_interaction": predicted, "error": error, "hit": abs(error) <= tolerance,
                     "t_env": p.t_env, "c_env": p.c_env, "t_upd": p.t_upd, "sigma": p.sigma}
    out["primitives"] = {k: getattr(m, k) for k in ("t_env", "t_env_idle", "c_env", "t_upd", "t_upd_idle", "sigma",
                                                    "rows", "span_s")}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=60.0, help="wall time of each run")
    p.add_argument("--balanced-cost", type=float, default=0.02, help="step cost of the balanced regime (s)")
    p.add_argument("--tolerance", type=float, default=0.2)
    p.add_argument("--regimes", default="learner,balanced,env")
    p.add_argument("--runs", default="/work/runs/cost_model_check")
    p.add_argument("--name", default="cost_model_check", help="results/NAME.json")
    p.add_argument("--reuse", action="store_true", help="keep the finished runs in --runs; make the rest")
    args = p.parse_args()
    runs = Path(args.runs)
    cores = float(usable_cores())
    load0 = os.getloadavg()
    t_upd = time_updates()
    print(f"calibration: {1e3 * t_upd:.1f} ms per update (2 x 256, batch 256, 1 thread), load {load0[0]:.1f}",
          flush=True)
    plan = regimes(t_upd, args.balanced_cost)
    results: dict[str, Any] = {}
    hits = misses = 0
    for name in args.regimes.split(","):
        regime = plan[name]
        measured: dict[str, Measured] = {}
        loads: dict[str, list[float]] = {}
        for strategy, workers in STRATEGIES:
            label = f"{strategy}{workers if strategy != 'st' else ''}"
            folder = runs / f"{name}-{label}"
            before = list(os.getloadavg())
            status = folder / "status.json"
            if args.reuse and status.exists() and '"finished"' in status.read_text():
                print(f"  {folder.name}: reused", flush=True)
            else:
                run(config_of(regime, strategy, workers, args.seconds), folder)
            loads[label] = before + list(os.getloadavg())
            try:
                measured[label] = measure_run(runs / f"{name}-{label}", skip_s=SKIP_S)
            except ValueError as exc:  # too short to measure: a miss, said so
                print(f"{name:9s} {label:5s} not measured: {exc}", flush=True)
        if "st" not in measured:
            results[name] = {"config": regime, "error": "the ST run could not be measured"}
            misses += len(STRATEGIES)
            continue
        misses += len(STRATEGIES) - len(measured)
        ref = measured["st"]
        # what the ST run took beyond its steps and updates: the lock-step hand-over per iteration
        st_model = predict(ref.primitives(cores=cores), "st")
        t_sync = max(0.0, ref.seconds_per_interaction - st_model)
        rows = {label: {**compare(ref, m, cores, args.tolerance, t_sync), "load_average_before_after": loads[label]}
                for label, m in measured.items()}
        for label, row in rows.items():
            if "error" in row:
                misses += 1
                print(f"{name:9s} {label:5s} {row['error']}", flush=True)
                continue
            hit = row["from_st"]["hit"]
            hits, misses = hits + hit, misses + (not hit)
            print(f"{name:9s} {label:5s} measured {1e3 * row['measured_s_per_interaction']:8.2f} ms/interaction, "
                  f"predicted {1e3 * row['from_st']['predicted_s_per_interaction']:8.2f} "
                  f"({100 * row['from_st']['error']:+.0f} %; from its own primitives "
                  f"{100 * row['from_own']['error']:+.0f} %), U {row['utd']:.3g}", flush=True)
        results[name] = {"config": regime, "st_handover_s": t_sync, "runs": rows}
    summary = {
        "machine": machine(),
        "cores_shared": cores,
        "calibration_t_upd_s": t_upd,
        "setup": {**vars(args), "learner_threads": 1, "skip_s": SKIP_S},
        "tolerance": args.tolerance,
        "hits": int(hits),
        "misses": int(misses),
        "regimes": results,
        "note": "a shared machine: other jobs' load changes the rates between runs (load averages per run)",
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{args.name}.json").write_text(json.dumps(summary, indent=2, default=_json) + "\n")
    print(f"{hits} hits, {misses} misses within {100 * args.tolerance:.0f} %; results/{args.name}.json")


def _json(x: Any) -> Any:
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    raise TypeError(type(x))


if __name__ == "__main__":
    main()
