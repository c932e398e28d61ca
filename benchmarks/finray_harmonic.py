"""How far a learned fin-ray policy is from the sinusoid it contains: the first harmonic of
each test episode's offset, played alone.

For the last ``--last`` complete evaluations of each run folder, and every test episode in
them, the offset after each control step, epsilon(t_i), is fitted by least squares with
``c0 + A sin(2 pi f t_i + phi)`` over control steps 21-80 (past the start), f the flapping
frequency and t_i the time since the episode's start (a periodic start begins after whole
cycles, so its phase is the same). That sinusoid (A, phi; the mean c0 left out, as the
baseline has none) is then played from the same start through ``FinRayEnv.step`` by the
tracking law of ``finray_clone.py`` (each control step's action takes the offset to the
sinusoid at the step's end), and its episode efficiency is put beside the policy's own.

A policy whose clean first harmonic is more efficient than itself loses efficiency to what is
not that harmonic (jitter, drift); one whose harmonic is far from the best sinusoid
(0.0014, 45 deg) has not found it.

    python benchmarks/finray_harmonic.py docs/results/p13-dinkel-s1 [RUN ...] [--last 3] \\
        [--name finray_harmonic]

Writes ``benchmarks/results/NAME.json`` (one row per episode) and prints a Markdown table
(per run and evaluation: the policy's efficiency from rest and the mean over the starts, and
the same for the played harmonics). One process, one thread; about 8 s of CPU per episode.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from aptrl.analysis.finray import episode_files  # noqa: E402
from aptrl.analysis.runs import load_episodes, load_run  # noqa: E402
from aptrl.machine import cpu_summary  # noqa: E402
from finray_clone import Sinusoid, play  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
SKIP = 20
"""Control steps at the start of an episode left out of the fit."""


def first_harmonic(epsilon: np.ndarray, tau: float, frequency: float, skip: int = SKIP) -> dict[str, float]:
    """Least-squares ``c0 + A sin(omega t + phi)`` of the offsets after control steps
    ``skip+1 ..`` (``t_i = i tau``, i from 1); A, phi in degrees (0-360), c0, and the rms of
    the residual."""
    eps = np.asarray(epsilon, dtype=np.float64)
    t = tau * np.arange(1, eps.size + 1)
    keep = slice(skip if eps.size > skip + 3 else 0, None)
    omega = 2 * math.pi * frequency
    design = np.column_stack([np.ones_like(t), np.sin(omega * t), np.cos(omega * t)])[keep]
    coef, *_ = np.linalg.lstsq(design, eps[keep], rcond=None)
    c0, a, b = (float(x) for x in coef)  # a sin + b cos = A sin(omega t + phi): A cos phi = a, A sin phi = b
    residual = eps[keep] - design @ coef
    return {"amplitude": math.hypot(a, b), "phi_deg": math.degrees(math.atan2(b, a)) % 360.0, "mean": c0,
            "residual_rms": float(np.sqrt(np.mean(residual**2)))}


def study(run_dir: Path, last: int) -> list[dict[str, Any]]:
    from aptrl.envs.finray import FinRayEnv

    run = load_run(run_dir)
    env_kwargs = dict(run.config.get("env_kwargs") or {})
    env = FinRayEnv(**{k: v for k, v in env_kwargs.items() if k not in ("observation", "action_filter")})
    frequency = env.config.motion.frequency
    files = episode_files(run)
    at = dict(zip((int(i) for i in run.evals["eval_index"]), (int(n) for n in run.evals["interactions"])))
    rows = []
    for index in sorted(files)[-last:]:
        episodes = load_episodes(files[index])
        interactions = at.get(index, -1)
        for k, ep in enumerate(episodes):
            phys = ep["physics"]
            fit = first_harmonic(phys["epsilon"], env.tau, frequency)
            options = dict(ep.get("options") or {})
            clean = play(env, None, Sinusoid(fit["amplitude"], fit["phi_deg"]), options)
            row = {"run": run_dir.name, "evaluation": int(index), "interactions": interactions,
                   "episode": k, "options": options, "policy_efficiency": float(phys["efficiency"][-1]),
                   "policy_total_thrust": float(np.sum(phys["thrust"])), **fit,
                   "harmonic_efficiency": clean.efficiency, "harmonic_total_thrust": clean.total_thrust,
                   "harmonic_aborted": clean.aborted}
            rows.append(row)
            print(f"{run_dir.name} eval {index} ep {k}: policy {100 * row['policy_efficiency']:.2f} %, "
                  f"harmonic {fit['amplitude']:.2e} at {fit['phi_deg']:.0f} deg -> "
                  f"{100 * clean.efficiency:.2f} %", flush=True)
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| run | evaluation | policy, from rest | policy, mean of starts | first harmonic from rest "
             "(amplitude, phase) | harmonic played, from rest | harmonic played, mean of starts |",
             "|---|---|---|---|---|---|---|"]
    keys = sorted({(r["run"], r["evaluation"]) for r in rows})
    for run, ev in keys:
        these = [r for r in rows if (r["run"], r["evaluation"]) == (run, ev)]
        rest = next((r for r in these if not r["options"]), these[0])
        lines.append(
            f"| {run} | {ev} | {100 * rest['policy_efficiency']:.2f} % | "
            f"{100 * np.mean([r['policy_efficiency'] for r in these]):.2f} % | "
            f"{rest['amplitude']:.2e}, {rest['phi_deg']:.0f} deg | {100 * rest['harmonic_efficiency']:.2f} % | "
            f"{100 * np.mean([r['harmonic_efficiency'] for r in these]):.2f} % |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path, help="fin-ray run folders")
    p.add_argument("--last", type=int, default=3, help="complete evaluations at each run's end")
    p.add_argument("--name", default="finray_harmonic", help="results/NAME.json")
    args = p.parse_args()
    import torch

    torch.set_num_threads(1)
    rows = [row for run in args.runs for row in study(run, args.last)]
    out = {"meta": {"cpu": cpu_summary(), "command": " ".join(sys.argv), "skip_control_steps": SKIP}, "rows": rows}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{args.name}.json").write_text(json.dumps(out, indent=1) + "\n")
    print(table(rows))


if __name__ == "__main__":
    main()
