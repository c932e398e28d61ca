"""Ray actors against local worker processes on one machine, at equal wall time.

The same KS APT-2 run (``aptrl train ks --strategy apt --workers 2 ...``) is made once per
variant and round, interleaved (variant A, B, ..., then A, B, ... again) so that a change of the
machine's load falls on every variant alike. Each variant is a label and the extra options of
its run, e.g. ``ray-t1="--backend ray --learner-threads 1"``. Per run: updates, the time of the
first update, updates per second after it, the median seconds per update the learner measured
and the mean share of the time the workers were paused; per variant, its updates over the
first variant's (the reference), round by round.

    python benchmarks/ray_vs_local.py --seconds 120 --rounds 2 \\
        --variant local="--backend local" --variant ray="--backend ray" \\
        --variant ray-t1="--backend ray --learner-threads 1"

Writes results/NAME.json, naming the CPU and the load average before each run.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from aptrl.analysis.runs import load_run
from harness import RESULTS, machine

BASE = ["ks", "--strategy", "apt", "--workers", "2", "--interactions", "100000000", "--progress", "false"]


def run_once(label: str, extra: list[str], seconds: float, out: Path) -> dict[str, Any]:
    """One run of ``seconds``; its figures from ``metrics.csv``."""
    cmd = [sys.executable, "-m", "aptrl", "train", *BASE, "--time-limit", str(seconds), *extra, "--out", str(out)]
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    m = load_run(out).metrics
    started = np.flatnonzero(m["updates"] > 0)
    first = int(started[0]) if started.size else len(m["updates"]) - 1
    t_first = float(m["wall_time"][first])
    span = float(m["wall_time"][-1]) - t_first
    updates = int(m["updates"][-1])
    row = {
        "label": label,
        "updates": updates,
        "interactions": int(m["interactions"][-1]),
        "first_update_s": t_first,
        "updates_per_s_after_first_update": (updates - int(m["updates"][first])) / span if span > 0 else float("nan"),
        "learner_update_s_median": float(np.nanmedian(m["learner_update_s"][first:])),
        "worker_paused_mean": float(np.nanmean(m["worker_paused"][first:])),
        "process_wall_s": wall,
        "load_average_before": load,
    }
    print(f"  {label:12s} {updates:6d} updates, first at {t_first:5.1f} s, "
          f"{row['updates_per_s_after_first_update']:5.1f}/s after, "
          f"{1e3 * row['learner_update_s_median']:5.1f} ms an update (load {load:.1f})", flush=True)
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variant", action="append", required=True, metavar="LABEL=OPTIONS",
                   help="a label and the extra options of its run; the first is the reference")
    p.add_argument("--seconds", type=float, default=120.0)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--runs", default="/work/runs/ray_vs_local")
    p.add_argument("--name", default="ray_vs_local")
    args = p.parse_args()
    variants: list[tuple[str, list[str]]] = []
    for v in args.variant:
        label, sep, opts = v.partition("=")
        if not sep or not label:
            p.error(f"--variant {v!r}: give LABEL=OPTIONS")
        variants.append((label, shlex.split(opts)))
    rows: list[dict[str, Any]] = []
    for r in range(args.rounds):
        for label, extra in variants:
            rows.append({**run_once(label, extra, args.seconds, Path(args.runs) / f"{label}-{r + 1}"), "round": r + 1})
    ref = variants[0][0]
    summary: dict[str, Any] = {}
    for label, extra in variants:
        mine = [x for x in rows if x["label"] == label]
        ratios = [x["updates"] / y["updates"] for x, y in zip(mine, [x for x in rows if x["label"] == ref])]
        summary[label] = {"options": extra, "updates": [x["updates"] for x in mine],
                          f"updates_over_{ref}_by_round": ratios,
                          "learner_update_ms_median": [1e3 * x["learner_update_s_median"] for x in mine]}
        print(f"{label:12s} updates / {ref}: {', '.join(f'{q:.2f}' for q in ratios)}", flush=True)
    out = {"machine": machine(), "command": " ".join(shlex.quote(a) for a in sys.argv), "base_options": BASE,
           "seconds": args.seconds, "runs": rows, "summary": summary}
    path = RESULTS / f"{args.name}.json"
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
