"""How the sub-step split changes results (``FinRayConfig.substep_split``; docs/fsi.md "Fractional sub-steps").

    python benchmarks/fsi_split.py                      # the sinusoids below, three ways (~3 min on 2 cores)
    python benchmarks/fsi_split.py --grid-a DIR --grid-b DIR   # also: compare two baseline grid folders
    python benchmarks/fsi_split.py --violent --ways whole,fractional,half_dt,quarter_dt \
        --policy-run '' --out fsi_split_quarter_dt.json   # is dt / 2 converged? (~5 min on 2 cores)

Each sinusoid of ``CASES`` runs as a whole FinRay-v0 episode (``aptrl.baselines.sinusoid.run_case``)
with ``FinRayConfig.substep_split = "whole"`` (the default), ``"fractional"`` (the option)
and, as the time-step reference, ``"whole"`` at dt / 2 (100 numerical steps per control
step, half the action scale): four-cycle sum C_T and sum C_P of each, and the distance of the
two splits from the half step. The cases are baseline sinusoids whose flow passes the sub-step
bound (epsilon0 >= 0.0042 at phases 135-315 deg) and the best-thrust one of the grid.

``--policy-run``: the same three ways for a learned policy, the last test episode from rest
of a run folder (default ``docs/results/p13-thrust-s0``), with its sub-steps.

``--ways``: which of ``WAYS`` to run (``half_dt`` always: the distances are measured from it);
``quarter_dt`` (dt / 4, 200 steps per control step) checks the reference itself, and then
every way's distance from it is given too. ``--violent``: only the sinusoids with epsilon0 >=
0.0062, where the splits differ most.

``--grid-a/--grid-b``: per case of two ``aptrl baseline`` folders (e.g. the committed grid
and one rerun with ``--env-kwargs '{"solver": {"substep_split": "fractional"}}'``), the change
of sum C_T (also relative to the case's sum C_P, the force scale) and of sum C_P, for the
cases that differ by more than 1e-5.

Writes ``benchmarks/results/fsi_split.json`` (``--out`` another name).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"  # one core per episode, as an env worker runs

import argparse  # noqa: E402
import json  # noqa: E402
import shlex  # noqa: E402
import sys  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
from pathlib import Path  # noqa: E402

from aptrl.machine import cpu_summary  # noqa: E402
from aptrl.provenance import git_commit  # noqa: E402

RESULTS = Path(__file__).parent / "results"
REPO = Path(__file__).resolve().parent.parent
CASES = [(0.0042, 225.0), (0.0046, 180.0), (0.005, 135.0), (0.005, 180.0), (0.005, 225.0), (0.0062, 180.0),
         (0.0062, 225.0), (0.007, 135.0), (0.007, 180.0), (0.0038, 270.0)]
WAYS = {
    "whole": {"solver": {"substep_split": "whole"}},
    "fractional": {"solver": {"substep_split": "fractional"}},
    "half_dt": {"steps_per_control": 100, "action_scale": 1.57e-5, "solver": {"dt": 2.5e-4, "substep_split": "whole"}},
    "quarter_dt": {"steps_per_control": 200, "action_scale": 7.85e-6,
                   "solver": {"dt": 1.25e-4, "substep_split": "whole"}},
}
DEFAULT_WAYS = "whole,fractional,half_dt"
VIOLENT = 0.0062  # epsilon0 from which the splits differ most (docs/fsi.md)


def policy(job: tuple[str, str]) -> dict:
    """The last evaluation's test episode from rest of run folder ``run_dir``, its actions
    replayed the way ``way`` says (at dt / 2 each action spread over 100 steps)."""
    import numpy as np

    from aptrl.envs.finray import FinRayEnv
    from fsi_step import last_evaluation

    run_dir, way = job
    last = last_evaluation(Path(run_dir))
    if last is None:
        raise FileNotFoundError(f"{run_dir} has no evaluation episodes")
    run, index, episodes = last
    ep = next((e for e in episodes if not e.get("options")), episodes[0])
    env = FinRayEnv(**{**run.config.get("env_kwargs", {}), **WAYS[way]})
    env.reset(options=ep.get("options") or None)
    substeps = thrust = power = 0.0
    inner = env.sim.advance

    def counted(epsilons):
        nonlocal substeps
        r = inner(epsilons)
        substeps += r.substeps
        return r

    env.sim.advance = counted
    for a in ep["actions"]:
        _, _, _, _, info = env.step(np.asarray(a))
        thrust, power = thrust + info.get("thrust", 0.0), power + info.get("power", 0.0)
    return {"run": run_dir, "evaluation": index, "way": way, "total_thrust": thrust, "total_power": power,
            "sub_steps": int(substeps)}


def one(job: tuple[tuple[float, float], str]) -> dict:
    from aptrl.baselines.sinusoid import Case, run_case

    case, way = job
    r = run_case(Case(*case), WAYS[way])
    return {"epsilon0": case[0], "phi_deg": case[1], "way": way, "total_thrust": r["total_thrust"],
            "total_power": r["total_power"], "failed": r["failed"], "seconds": r["seconds"]}


def compare_grids(a: Path, b: Path) -> dict:
    rows, same = [], 0
    for fa in sorted((a / "cases").glob("*.json")):
        fb = b / "cases" / fa.name
        if not fb.exists():
            continue
        ra, rb = json.loads(fa.read_text()), json.loads(fb.read_text())
        power = abs(ra["total_power"]) or 1.0
        d_thrust = rb["total_thrust"] - ra["total_thrust"]
        d_power = (rb["total_power"] - ra["total_power"]) / power
        if abs(d_thrust) / power < 1e-5 and abs(d_power) < 1e-5:
            same += 1
            continue
        rows.append({"case": fa.stem, "thrust_a": ra["total_thrust"], "thrust_b": rb["total_thrust"],
                     "thrust_change_of_power": d_thrust / power, "power_change": d_power,
                     "efficiency_a": ra["efficiency"], "efficiency_b": rb["efficiency"]})
    rows.sort(key=lambda r: -abs(r["thrust_change_of_power"]))
    return {"a": str(a), "b": str(b), "within_1e-5": same, "moved": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--grid-a", default="", help="a baseline folder (e.g. docs/results/baseline-finray)")
    parser.add_argument("--grid-b", default="", help="another baseline folder to compare with it")
    parser.add_argument("--policy-run", default=str(REPO / "docs" / "results" / "p13-thrust-s0"),
                        help="a FinRay-v0 run folder whose last test episode from rest is replayed "
                             "the same ways ('' skips it)")
    parser.add_argument("--ways", default=DEFAULT_WAYS, help=f"comma-separated, of {', '.join(WAYS)}")
    parser.add_argument("--violent", action="store_true", help=f"only the sinusoids with epsilon0 >= {VIOLENT}")
    parser.add_argument("--out", default="fsi_split.json", help="file name under benchmarks/results")
    args = parser.parse_args()
    ways = [w.strip() for w in args.ways.split(",") if w.strip()]
    unknown = [w for w in ways if w not in WAYS]
    if unknown:
        parser.error(f"--ways: unknown {unknown}; choose from {list(WAYS)}")
    if "half_dt" not in ways:
        ways.append("half_dt")  # the reference of every distance below
    cases_run = [c for c in CASES if c[0] >= VIOLENT] if args.violent else CASES
    jobs = [(case, way) for case in cases_run for way in ways]
    with ProcessPoolExecutor(args.workers) as pool:
        policy_runs = pool.map(policy, [(args.policy_run, way) for way in ways]) if args.policy_run else []
        runs = list(pool.map(one, jobs))
        learned = {r["way"]: r for r in policy_runs}
    cases = []
    for case in cases_run:
        by = {r["way"]: r for r in runs if (r["epsilon0"], r["phi_deg"]) == case}
        row = {"epsilon0": case[0], "phi_deg": case[1]}
        for way, r in by.items():
            row[way] = {"total_thrust": r["total_thrust"], "total_power": r["total_power"], "failed": r["failed"]}
            for name in ("half_dt", "quarter_dt"):
                if name in by and way != name:
                    base = by[name]
                    row[way][f"thrust_from_{name}"] = r["total_thrust"] - base["total_thrust"]
                    row[way][f"power_from_{name}"] = (r["total_power"] - base["total_power"]) / base["total_power"]
        cases.append(row)
        print(json.dumps(row), flush=True)
    result: dict = {"meta": {"cpu": cpu_summary(), "git_commit": git_commit(),
                             "command": shlex.join(["python", "benchmarks/fsi_split.py", *sys.argv[1:]])},
                    "learned_policy": learned, "cases": cases}
    for name in ("half_dt", "quarter_dt"):
        for way in (w for w in ways if w != name and name in ways):
            d = [abs(c[way][f"thrust_from_{name}"]) for c in cases]
            p = [abs(c[way][f"power_from_{name}"]) for c in cases]
            result[f"{way}_mean_abs_thrust_from_{name}"] = sum(d) / len(d)
            result[f"{way}_mean_abs_power_from_{name}"] = sum(p) / len(p)
    if args.grid_a and args.grid_b:
        result["grids"] = compare_grids(Path(args.grid_a), Path(args.grid_b))
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k.endswith("_dt")}, indent=1))


if __name__ == "__main__":
    main()
