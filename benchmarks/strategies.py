"""The paper's strategy comparison on KS (Discussion, "Benchmarking results"):
test return vs interactions and vs wall time (linear and log) for ST, SPT-4, SPT-8,
APT-4 and APT-8 with the same agent and hyper-parameters, on the plain KS env and with a
simulated step cost that puts it in the paper's regime (env step much slower than an update).

    python benchmarks/strategies.py [--interactions 20000] [--cost 0.2] [--sigma 0.5]
                                    [--configs st,spt4,spt8,apt4,apt8] [--regimes plain,cost]
                                    [--apt-interactions N] [--apt-time-limit S|st]
                                    [--runs runs/strategies] [--reuse]

``--apt-interactions`` gives the APT runs their own budget (e.g. one that fills the wall
time SPT needs: on a CPU learner APT makes fewer updates per interaction);
``--apt-time-limit`` instead gives them a wall-clock budget (``st``: the wall time of this
regime's ST run, which must be among --configs and come first) and no interaction limit,
the equal-wall-time comparison; ``--reuse`` loads run folders that already finished
instead of training them again.

Run folders go to --runs (they hold checkpoints); the comparison figures and a CSV of
the final and best test returns go to results/strategies_{plain,cost}.{png,csv,json}.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from aptrl.analysis.figures import compare_learning_curves
from aptrl.analysis.runs import Run, load_run
from harness import RESULTS, machine, run, write

CONFIGS = {"st": ("st", 1), "spt4": ("spt", 4), "spt8": ("spt", 8), "apt4": ("apt", 4), "apt8": ("apt", 8)}


def load_finished(folder: Path) -> Run | None:
    """A run folder that finished, or ``None`` (then it is trained)."""
    try:
        r = load_run(folder)
    except FileNotFoundError:
        return None
    return r if r.status.get("state") == "finished" else None


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--interactions", type=int, default=20000)
    p.add_argument("--eval-every", type=int, default=0, help="default: interactions / 10")
    p.add_argument("--cost", type=float, default=0.2)
    p.add_argument("--sigma", type=float, default=0.5)
    p.add_argument("--configs", default=",".join(CONFIGS))
    p.add_argument("--regimes", default="plain,cost")
    p.add_argument("--runs", default="runs/strategies")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--apt-interactions", type=int, default=0, help="APT budget (default: --interactions)")
    p.add_argument("--apt-time-limit", default="", help="APT wall-clock budget in s, or 'st' (ST's wall time)")
    p.add_argument("--reuse", action="store_true", help="load finished run folders instead of rerunning")
    args = p.parse_args()
    every = args.eval_every or max(args.interactions // 10, 1)
    for regime in args.regimes.split(","):
        cost = {"plain": 0.0, "cost": args.cost}[regime]
        loaded, rows, labels = [], [], []
        for key in args.configs.split(","):
            strategy, workers = CONFIGS[key]
            budget = args.apt_interactions if strategy == "apt" and args.apt_interactions else args.interactions
            time_limit = 0.0
            if strategy == "apt" and args.apt_time_limit:
                if args.apt_time_limit == "st":
                    st = [r for r in rows if r["config"].startswith("ST")]
                    if not st:
                        raise SystemExit("--apt-time-limit st needs the st config first in --configs")
                    time_limit = st[0]["wall_time"]
                else:
                    time_limit = float(args.apt_time_limit)
                budget = 10**9  # the clock decides
            cfg = {
                "env": "ks",
                "strategy": strategy,
                "workers": workers,
                "interactions": budget,
                "seed": args.seed,
                "step_cost": cost,
                "step_cost_sigma": args.sigma if cost else 0.0,
                "time_limit": time_limit,
                "eval": {"every": every, "episodes": 4, "save_episodes": False},
            }
            suffix = f"-{time_limit:.0f}s" if time_limit else ("" if budget == args.interactions else f"-{budget}")
            folder = Path(args.runs) / f"{regime}-{key}{suffix}"
            r = load_finished(folder) if args.reuse else None
            r = r or run(cfg, folder)
            loaded.append(r)
            labels.append(r.label + (f" ({time_limit:.0f} s)" if time_limit else f" ({budget} int.)" if suffix else ""))
            ev = r.evals
            rows.append(
                {
                    "regime": regime,
                    "config": r.label,
                    "interactions": int(r.status.get("interactions", budget)),
                    "final_test_return": float(ev["test_return"][-1]),
                    "best_test_return": float(np.nanmax(ev["test_return"])),
                    "wall_time": float(r.status.get("wall_time", np.nan)),
                    "updates": int(r.status.get("updates", 0)),
                }
            )
            print(rows[-1], flush=True)
        title = f"KS, {args.interactions} interactions" + (f", step cost {cost} s (sigma {args.sigma})" if cost else "")
        if args.apt_time_limit:
            title += "; APT runs: " + ("ST's wall time" if args.apt_time_limit == "st" else f"{args.apt_time_limit} s")
        compare_learning_curves(loaded, RESULTS / f"strategies_{regime}.png", title=title, labels=labels)
        write(f"strategies_{regime}", rows, {"machine": machine(), "setup": vars(args), "rows": rows})


if __name__ == "__main__":
    main()
