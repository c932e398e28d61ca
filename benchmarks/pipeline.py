"""Pipeline benchmark: transport overhead and throughput scaling of APT vs SPT.

1. Transport: a zero-cost env (``aptrl/Null-v0``: KS-sized records, 64 observations and
   4 actions), random actions, learner idle: transitions/s per worker through the
   shared-memory rings (target >= 20,000/s).
2. Scaling: a sleep-cost env (lognormal latency, mean 50 ms, sigma 0.5) with 1..32
   workers acting with the paper's 2x512 SAC actor; env throughput as a fraction of the
   ideal sum of worker rates N / 50 ms, for APT (target >= 0.9) and SPT (which waits
   for the slowest of N each step). The learner does no updates here: this isolates
   transport and scheduling; `overlap.py` measures them together with learning.

    python benchmarks/pipeline.py [--workers 1,2,4,8,16,32] [--seconds 25]

    python benchmarks/pipeline.py --parts transport   # or --parts scaling

    python benchmarks/pipeline.py --backend ray --workers 1,2,4,8,16   # workers as Ray actors

Writes results/pipeline_transport.{csv,json} and results/pipeline_scaling.{csv,json,png}
(``_ray`` appended to the names for ``--backend ray``).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from harness import RESULTS, machine, run, steady, write

NEVER = 10**12


def transport(tmp: Path, workers: int, interactions: int, backend: str = "local") -> dict:
    r = run(
        {
            "backend": backend,
            "env": "aptrl/Null-v0",
            "strategy": "apt",
            "workers": workers,
            "interactions": interactions,
            "schedule": {"random_steps": NEVER, "learning_starts": NEVER},
        },
        tmp / f"transport-{workers}",
    )
    s = steady(r, skip_rows=1)
    return {
        "part": "transport",
        "strategy": "apt",
        "workers": workers,
        "per_worker_per_s": s["transitions_per_s"] / workers,
        **s,
    }


def scaling(tmp: Path, strategy: str, workers: int, seconds: float, cost: float, sigma: float,
            backend: str = "local") -> dict:
    ideal = workers / cost
    r = run(
        {
            "backend": backend,
            "env": "target",
            "env_kwargs": {"dim": 4},
            "strategy": strategy,
            "workers": workers,
            "interactions": int(ideal * seconds),
            "step_cost": cost,
            "step_cost_sigma": sigma,
            "schedule": {"random_steps": 0, "learning_starts": NEVER},
        },
        tmp / f"scaling-{strategy}-{workers}",
    )
    s = steady(r, skip_rows=2)
    return {
        "part": "scaling",
        "strategy": strategy,
        "workers": workers,
        "ideal_per_s": ideal,
        "fraction_of_ideal": s["transitions_per_s"] / ideal,
        **s,
    }


def plot(rows: list[dict], path: Path, backend: str = "local") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for strategy in ("apt", "spt"):
        pts = [r for r in rows if r["part"] == "scaling" and r["strategy"] == strategy]
        ax[0].plot([p["workers"] for p in pts], [p["transitions_per_s"] for p in pts], "o-", label=strategy.upper())
        ax[1].plot([p["workers"] for p in pts], [p["fraction_of_ideal"] for p in pts], "o-", label=strategy.upper())
    pts = [r for r in rows if r["part"] == "scaling" and r["strategy"] == "apt"]
    ax[0].plot([p["workers"] for p in pts], [p["ideal_per_s"] for p in pts], "k--", label="ideal N / mean cost")
    ax[1].axhline(0.9, color="k", ls=":", label="target 0.9")
    for a in ax:
        a.set_xscale("log", base=2)
        a.set_xlabel("workers")
        a.grid(alpha=0.3)
        a.legend()
    ax[0].set_ylabel("env transitions / s")
    ax[1].set_ylabel("fraction of ideal throughput")
    ax[1].set_ylim(0, 1.05)
    where = "" if backend == "local" else f", workers as {backend} actors"
    fig.suptitle(f"sleep-cost env: lognormal step latency, mean 50 ms, sigma 0.5{where}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workers", default="1,2,4,8,16,32")
    p.add_argument("--seconds", type=float, default=25.0, help="ideal duration of each scaling run")
    p.add_argument("--transport-interactions", type=int, default=300_000)
    p.add_argument("--parts", default="transport,scaling")
    p.add_argument("--backend", default="local", choices=["local", "ray"], help="where the workers run")
    args = p.parse_args()
    suffix = "" if args.backend == "local" else f"_{args.backend}"
    counts = [int(w) for w in args.workers.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for w in (1, 2) if "transport" in args.parts else ():
            rows.append(transport(tmp, w, args.transport_interactions * w, args.backend))
            print(f"transport x{w}: {rows[-1]['per_worker_per_s']:.0f} transitions/s per worker", flush=True)
        for w in counts if "scaling" in args.parts else ():
            for strategy in ("apt", "spt"):
                rows.append(scaling(tmp, strategy, w, args.seconds, 0.05, 0.5, args.backend))
                print(f"scaling {strategy} x{w}: {rows[-1]['fraction_of_ideal']:.3f} of ideal", flush=True)
    by_part = {part: [r for r in rows if r["part"] == part] for part in ("transport", "scaling")}
    if by_part["transport"]:
        write(
            "pipeline_transport" + suffix,
            by_part["transport"],
            {
                "machine": machine(),
                "per_worker_per_s": {r["workers"]: r["per_worker_per_s"] for r in by_part["transport"]},
            },
        )
    if by_part["scaling"]:
        write(
            "pipeline_scaling" + suffix,
            by_part["scaling"],
            {
                "machine": machine(),
                **{
                    f"{s}_fraction_of_ideal": {
                        r["workers"]: r["fraction_of_ideal"] for r in by_part["scaling"] if r["strategy"] == s
                    }
                    for s in ("apt", "spt")
                },
            },
        )
        plot(rows, RESULTS / f"pipeline_scaling{suffix}.png", args.backend)


if __name__ == "__main__":
    main()
