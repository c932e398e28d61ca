"""Shared helpers of the training benchmarks: run one configuration, read steady-state rates.

Benchmarks train through the library (``Trainer``), so what they measure is what
``aptrl train`` does; every run leaves a normal run folder behind.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from aptrl.analysis.runs import Run, load_run
from aptrl.config import from_dict, merge
from aptrl.training.config import TrainConfig
from aptrl.training.trainer import Trainer

RESULTS = Path(__file__).resolve().parent / "results"


def run(config: dict[str, Any], out: Path) -> Run:
    """Train with ``config`` (TrainConfig fields) into ``out`` (replaced if present)."""
    import shutil

    if out.exists():
        shutil.rmtree(out)
    base = {"progress": False, "metrics_interval": 1.0, "eval": {"every": 0, "episodes": 1, "save_episodes": False}}
    cfg = from_dict(TrainConfig, merge(base, {**config, "out": str(out)}))
    t0 = time.perf_counter()
    Trainer(cfg).run()
    print(f"  {out.name}: {time.perf_counter() - t0:.1f} s", flush=True)
    return load_run(out)


def steady(run: Run, after_interactions: int = 0, skip_rows: int = 1) -> dict[str, float]:
    """Rates over the steady part of a run: rows after ``after_interactions`` interactions in
    which every worker was stepping (start-up of many processes is staggered), without the
    first ``skip_rows`` of those and the last row (shutdown)."""
    m = run.metrics
    ok = (m["interactions"] >= after_interactions) & (m["worker_busy_min"] > 0.01)
    keep = np.flatnonzero(ok)[skip_rows:-1]
    if keep.size < 2:
        raise RuntimeError(f"{run.path}: too few steady metrics rows ({keep.size}); run longer")
    t = m["wall_time"][keep]
    n = m["interactions"][keep]
    u = m["updates"][keep]
    span = t[-1] - t[0]

    def mean(col: str) -> float:
        return float(np.nanmean(m[col][keep[1:]]))

    return {
        "transitions_per_s": float((n[-1] - n[0]) / span),
        "updates_per_s": float((u[-1] - u[0]) / span),
        "seconds_per_1000": float(1000.0 * span / max(n[-1] - n[0], 1)),
        "learner_busy": mean("learner_busy"),
        "worker_busy_mean": mean("worker_busy_mean"),
        "worker_busy_min": mean("worker_busy_min"),
        "policy_lag_mean": mean("policy_lag_mean"),
        "utd": float((u[-1] - u[0]) / max(n[-1] - n[0], 1)),
    }


def write(name: str, rows: list[dict[str, Any]], summary: dict[str, Any]) -> None:
    """``results/NAME.csv`` (one row per configuration) and ``results/NAME.json`` (summary)."""
    import csv

    RESULTS.mkdir(parents=True, exist_ok=True)
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    with (RESULTS / f"{name}.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    (RESULTS / f"{name}.json").write_text(json.dumps(summary, indent=2) + "\n")


def machine() -> dict[str, Any]:
    import os
    import platform

    import torch

    from aptrl.machine import cpu_summary

    return {
        "cpu": cpu_summary(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "cuda": torch.cuda.is_available(),
        "date": time.strftime("%Y-%m-%d %H:%M"),
    }


def sac_on_ks_sized_data(hidden: tuple[int, ...], batch: int, threads: int = 1) -> tuple[Any, Any]:
    """A CPU SAC learner of ``hidden`` widths and a replay buffer of 5,000 random KS-sized
    transitions (64 observations, 4 actions), for timing updates: ``(agent, buffer)``."""
    import torch

    from aptrl.agents import SACConfig, make_agent
    from aptrl.replay.buffer import ReplayBuffer, transition_dtype

    torch.set_num_threads(threads)
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(5000, 64, 4, seed=0)
    rec = np.zeros(5000, dtype=transition_dtype(64, 4, 0))
    rec["obs"], rec["next_obs"] = rng.standard_normal((2, 5000, 64))
    rec["action"] = rng.uniform(-1, 1, (5000, 4))
    buf.add(rec)
    agent = make_agent("sac", 64, 4, SACConfig(hidden=hidden, batch_size=batch, device="cpu"), seed=0)
    return agent, buf
