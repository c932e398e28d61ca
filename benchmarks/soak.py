"""Soak test: APT on KS for a long time under repeated SIGKILLs, then the figures of health.

One command (the defaults are the issue's: 30 minutes of APT-4 on KS with a 20 ms step
cost, a worker SIGKILLed about every 2 minutes, the whole run SIGKILLed once at about half
time and resumed):

    python benchmarks/soak.py [--minutes 30] [--out benchmarks/results/soak]

It samples every process of the run (learner, workers, evaluator) every few seconds and
reports: the resident-memory slope of every process (MB per minute, least squares over its
life), open file descriptors (first and last), orphans left 5 s after the main process was
SIGKILLed, transitions lost by that kill (collected but not yet flushed: at most one
``--checkpoint-interval`` worth) and duplicates in the final buffer (must be 0), plus
whether every transition flushed before the kill is in the final buffer exactly once.
Writes ``soak.json``, ``soak_samples.csv`` and ``soak.png`` into ``--out``.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from aptrl.machine import cpu_flags, cpu_model
from aptrl.processes import alive


def cpu_info() -> dict[str, str | bool]:
    flags = cpu_flags()
    return {"model": cpu_model(), "amx": "amx_tile" in flags, "avx512_bf16": "avx512_bf16" in flags}


def load_average() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def proc_sample(pid: int) -> tuple[float, int] | None:
    """(resident MB, open file descriptors) of a live process, or None."""
    try:
        with open(f"/proc/{pid}/status") as f:
            rss = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:")) / 1024.0
        return rss, len(os.listdir(f"/proc/{pid}/fd"))
    except (FileNotFoundError, ProcessLookupError, StopIteration, PermissionError):
        return None



def run_pids(run: Path) -> dict[int, str]:
    """pid -> role of the run's processes (from workers.json)."""
    try:
        info = json.loads((run / "workers.json").read_text())
    except (OSError, ValueError):
        return {}
    roles = {int(info["learner"]): "learner", int(info["evaluator"]): "evaluator"}
    for k, pid in enumerate(info["workers"]):
        roles[int(pid)] = f"worker{k}"
    return roles


def newest_checkpoint(run: Path, capacity: int):
    from aptrl.training.checkpointer import Checkpointer

    return Checkpointer(run / "checkpoints", capacity).load()


def last_metrics_interactions(run: Path) -> int:
    try:
        with open(run / "metrics.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        return int(rows[-1]["interactions"]) if rows else 0
    except (OSError, KeyError, ValueError):
        return 0


WARMUP_S = 60.0
"""A process's first minute (imports, JIT compilation, buffers filling) is left out of its slope."""


def summarise(samples: list[dict]) -> list[dict]:
    """Per process: resident memory first/last and its slope (least squares, MB per minute)
    after the first minute of its life; open file descriptors first and last."""
    per_proc: dict[int, list[dict]] = {}
    for s in samples:
        per_proc.setdefault(int(s["pid"]), []).append(s)
    processes = []
    for pid, rows in per_proc.items():
        t = np.array([float(r["t"]) for r in rows])
        rss = np.array([float(r["rss_mb"]) for r in rows])
        steady = t >= t[0] + WARMUP_S
        slope = (float(np.polyfit(t[steady] / 60.0, rss[steady], 1)[0])
                 if steady.sum() >= 5 and np.ptp(t[steady]) > 0 else float("nan"))
        processes.append({
            "pid": pid, "role": rows[0]["role"], "samples": len(rows), "minutes": float(np.ptp(t) / 60.0),
            "rss_first_mb": float(rss[0]), "rss_last_mb": float(rss[-1]),
            "rss_slope_mb_per_min_after_first_minute": slope,
            "fds_first": int(rows[0]["fds"]), "fds_last": int(rows[-1]["fds"]),
        })
    return processes


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=30.0, help="total run time (default 30)")
    p.add_argument("--workers", type=int, default=4)
    p.add_argument("--step-cost", type=float, default=0.02, help="simulated seconds per KS step (default 0.02)")
    p.add_argument("--kill-every", type=float, default=120.0, help="seconds between worker SIGKILLs (default 120)")
    p.add_argument("--main-kill-at", type=float, default=0.5, help="fraction of the run at which the main process "
                   "is SIGKILLed and resumed (default 0.5)")
    p.add_argument("--checkpoint-interval", type=float, default=60.0)
    p.add_argument("--sample-every", type=float, default=5.0)
    p.add_argument("--run", default="/tmp/aptrl-soak-run", help="run folder (removed first)")
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "soak"))
    p.add_argument("--summarise", action="store_true",
                   help="only recompute the per-process table of OUT/soak.json from OUT/soak_samples.csv")
    args = p.parse_args()
    if args.summarise:
        out = Path(args.out)
        with open(out / "soak_samples.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        result = json.loads((out / "soak.json").read_text())
        result["processes"] = summarise(rows)
        (out / "soak.json").write_text(json.dumps(result, indent=2) + "\n")
        return 0

    import shutil

    run = Path(args.run)
    shutil.rmtree(run, ignore_errors=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    total = args.minutes * 60.0
    capacity = 1_000_000
    train = [sys.executable, "-m", "aptrl.cli", "train", "ks", "--strategy", "apt", "--workers", str(args.workers),
             "--step-cost", str(args.step_cost), "--interactions", str(10**9), "--time-limit", str(total),
             "--checkpoint-interval", str(args.checkpoint_interval), "--progress", "false",
             "--buffer-size", str(capacity), "--eval.every", "5000", "--out", str(run)]
    resume = [sys.executable, "-m", "aptrl.cli", "resume", str(run)]
    log = open(out / "soak_run.log", "w")
    t0 = time.time()
    load_start = load_average()
    proc = subprocess.Popen(train, stdout=log, stderr=subprocess.STDOUT)
    samples: list[dict] = []
    worker_kills: list[dict] = []
    main_kill: dict = {}
    next_sample = next_kill = 0.0
    killed_main = False
    k_next = 0
    while proc.poll() is None or not killed_main:
        if proc.poll() is not None and not killed_main:
            raise SystemExit(f"the run ended before the main-process kill (exit {proc.returncode}); see {log.name}")
        now = time.time() - t0
        roles = run_pids(run)
        if now >= next_sample:
            next_sample = now + args.sample_every
            for pid, role in roles.items():
                got = proc_sample(pid)
                if got is not None:
                    samples.append({"t": now, "pid": pid, "role": role, "rss_mb": got[0], "fds": got[1]})
        if next_kill == 0.0 and roles:
            next_kill = now + args.kill_every
        if roles and now >= next_kill:
            workers = [pid for pid, r in roles.items() if r.startswith("worker")]
            if workers:
                pid = workers[k_next % len(workers)]
                k_next += 1
                try:
                    os.kill(pid, signal.SIGKILL)
                    worker_kills.append({"t": now, "pid": pid, "role": roles[pid]})
                except ProcessLookupError:
                    pass
            next_kill = now + args.kill_every
        if not killed_main and now >= args.main_kill_at * total and roles:
            before = newest_checkpoint(run, capacity)
            seen = last_metrics_interactions(run)
            children = [pid for pid, r in roles.items() if r != "learner"]
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            time.sleep(5.0)
            orphans = [pid for pid in children if alive(pid)]
            after = newest_checkpoint(run, capacity)
            flushed = after[2] if after else np.empty(0)
            main_kill = {
                "t": now,
                "children": len(children),
                "orphans_after_5s": len(orphans),
                "interactions_in_last_metrics_row": seen,
                "interactions_flushed": int(after[1]["interactions"]) if after else 0,
                "checkpoint_before_kill": int(before[1]["interactions"]) if before else 0,
            }
            flushed_keys = set(zip(flushed["worker_id"].tolist(), flushed["wall_time"].tolist()))
            killed_main = True
            proc = subprocess.Popen(resume, stdout=log, stderr=subprocess.STDOUT)
            old = set(roles)
            for _ in range(1200):  # the resumed run writes a new workers.json
                if set(run_pids(run)) - old:
                    break
                time.sleep(0.1)
        time.sleep(0.2)
    rc = proc.returncode
    wall = time.time() - t0
    load_end = load_average()
    final = newest_checkpoint(run, capacity)
    assert final is not None
    _, meta, records = final
    keys = list(zip(records["worker_id"].tolist(), records["wall_time"].tolist()))
    duplicates = len(keys) - len(set(keys))
    missing_flushed = len(flushed_keys - set(keys))
    status = json.loads((run / "status.json").read_text())

    processes = summarise(samples)
    with open(out / "soak_samples.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["t", "pid", "role", "rss_mb", "fds"])
        w.writeheader()
        w.writerows(samples)
    rate = meta["interactions"] / max(meta["wall_time"], 1e-9)
    lost = main_kill["interactions_in_last_metrics_row"] - main_kill["interactions_flushed"]
    result = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "cpu": cpu_info(),
        "load_average_start": load_start,
        "load_average_end": load_end,
        "minutes_requested": args.minutes,
        "wall_seconds": wall,
        "exit_code": rc,
        "status": status.get("state"),
        "stopped_by": status.get("stopped_by"),
        "interactions": meta["interactions"],
        "updates": meta["updates"],
        "transitions_per_s": rate,
        "worker_kills": len(worker_kills),
        "worker_restarts_logged": (run / "events.log").read_text().count("died and was replaced"),
        "main_kill": main_kill,
        "transitions_lost_at_main_kill": lost,
        "flush_interval_worth": rate * args.checkpoint_interval,
        "duplicates": duplicates,
        "flushed_missing_from_final_buffer": missing_flushed,
        "buffer_equals_interactions": len(records) == meta["interactions"],
        # the replay buffer's pages are touched as it fills: the learner's expected growth
        "buffer_growth_mb_per_min": rate * 60.0 * records.dtype.itemsize / 2**20,
        "processes": processes,
    }
    (out / "soak.json").write_text(json.dumps(result, indent=2) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        per_proc: dict[int, list[dict]] = {}
        for smp in samples:
            per_proc.setdefault(smp["pid"], []).append(smp)
        fig, ax = plt.subplots(1, 2, figsize=(11, 4))
        for rows in per_proc.values():
            t = [r["t"] / 60 for r in rows]
            style = "-" if rows[0]["role"] == "learner" else ":"
            ax[0].plot(t, [r["rss_mb"] for r in rows], style, lw=1)
            ax[1].plot(t, [r["fds"] for r in rows], style, lw=1)
        for k in worker_kills:
            ax[0].axvline(k["t"] / 60, color="0.8", lw=0.5)
        ax[0].axvline(main_kill["t"] / 60, color="r", lw=1)
        ax[0].set(xlabel="minutes", ylabel="resident memory (MB)", title="every process (learner solid)")
        ax[1].set(xlabel="minutes", ylabel="open file descriptors")
        fig.suptitle(f"soak: APT-{args.workers} on KS, {args.minutes:g} min; {cpu_info()['model']}", fontsize=9)
        fig.tight_layout()
        fig.savefig(out / "soak.png", dpi=110)
    except ImportError:
        pass
    print(json.dumps({k: v for k, v in result.items() if k != "processes"}, indent=1))
    return 0 if (rc == 0 and duplicates == 0 and missing_flushed == 0) else 1


if __name__ == "__main__":
    sys.exit(main())
