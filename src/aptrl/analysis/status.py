"""Where a run stands: ``aptrl status RUN_DIR``.

A fin-ray run at the paper's budget takes hours in the background, so its operator needs,
from the run folder alone and without disturbing the run: its state, how far it is, how fast
it goes now, when it will end, its last test return, and whether anything went wrong. This
module reads the files a run writes (``config.json``, ``status.json``, ``metrics.csv``,
``eval.csv``, ``checkpoints/*/meta.json``) and nothing else.

A run killed without warning (SIGKILL, a lost machine) cannot update its ``status.json``,
which then still says ``running``. Its learner's process id and the kernel's boot id are in
``status.json``, so on the machine that ran it a dead process is recognised; elsewhere, or
for a folder written before the boot id was recorded, the age of its newest metrics row is
the evidence, and it is reported as such.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from aptrl.analysis.runs import load_run
from aptrl.processes import learner_alive

RATE_WINDOW_S = 600.0  # the current rate: over the last ten minutes of run time
STALE_AFTER_S = 600.0  # a "running" run with no metrics row for this long is suspect


@dataclass
class RunStatus:
    """The standing of one run folder; every field is from its files (or ``None``)."""

    path: str
    state: str  # running / finished / interrupted / failed / not started / lost
    label: str
    env: str
    reward: str
    seed: int | None
    interactions: int
    budget: int | None
    time_limit: float | None
    updates: int
    wall_time: float
    rate: float | None  # interactions/s over the last RATE_WINDOW_S of run time
    update_rate: float | None
    eta_s: float | None  # run time left at the current rate (interaction budget or time limit)
    last_row_age_s: float | None  # seconds since metrics.csv was written
    alive: bool | None  # the learner process is running (None: cannot tell from here)
    evaluations: list[dict[str, Any]] = field(default_factory=list)
    checkpoint: dict[str, Any] | None = None
    faults: dict[str, int] = field(default_factory=dict)
    error: str | None = None
    note: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _last(table: dict[str, np.ndarray], key: str, default: float = math.nan) -> float:
    col = table.get(key)
    if col is None or not len(col):
        return default
    try:
        return float(col[-1])
    except (TypeError, ValueError):
        return default


def _rate(metrics: dict[str, np.ndarray], key: str, window: float) -> float | None:
    """d key / d wall_time over the rows of the last ``window`` seconds of run time."""
    t, x = metrics.get("wall_time"), metrics.get(key)
    if t is None or x is None or len(t) < 2:
        return None
    t, x = np.asarray(t, float), np.asarray(x, float)
    ok = np.isfinite(t) & np.isfinite(x)
    t, x = t[ok], x[ok]
    if len(t) < 2:
        return None
    first = int(np.searchsorted(t, t[-1] - window))
    first = min(first, len(t) - 2)
    dt = t[-1] - t[first]
    return float((x[-1] - x[first]) / dt) if dt > 0 else None


def _newest_checkpoint(path: Path, now: float) -> dict[str, Any] | None:
    """The newest state whose ``meta.json`` reads (the naming of ``Checkpointer.states``,
    which is not constructed here: it would tidy the folder of a live run)."""
    for d in sorted((path / "checkpoints").glob("state-[0-9]*"), reverse=True):
        meta = d / "meta.json"
        try:
            m = json.loads(meta.read_text())
        except (OSError, ValueError):
            continue  # half-written: resume skips it too
        return {"name": d.name, "interactions": int(m.get("interactions", 0)),
                "wall_time": float(m.get("wall_time", 0.0)), "age_s": now - meta.stat().st_mtime}
    return None


def run_status(path: str | Path, now: float | None = None) -> RunStatus:
    """Read one run folder (raises FileNotFoundError if it is not one)."""
    run = load_run(path)
    path = Path(path)
    now = time.time() if now is None else now
    cfg = run.config
    st = run.status
    state = str(st.get("state", "not started"))
    m = run.metrics

    # a run that ended wrote its final counters to status.json; a running one has only its metrics
    final = st if state != "running" else {}
    interactions = int(final.get("interactions", _last(m, "interactions", 0)))
    updates = int(final.get("updates", _last(m, "updates", 0)))
    wall = float(final.get("wall_time", _last(m, "wall_time", 0.0)))
    budget = st.get("budget", cfg.get("interactions"))
    budget = int(budget) if budget else None
    limit = st.get("time_limit", cfg.get("time_limit"))
    limit = float(limit) if limit else None

    metrics_file = path / "metrics.csv"
    age = now - metrics_file.stat().st_mtime if metrics_file.exists() else None

    alive: bool | None = None
    note = None
    if state == "running":
        pid = st.get("pid")
        alive = learner_alive(st)
        if alive is False:
            state = "lost"
            note = (f"status.json says running, but its learner (pid {pid}) is gone: killed without a "
                    f"final checkpoint; `aptrl resume {path}` goes on from the newest one")
        elif alive is None and age is not None and age > STALE_AFTER_S:
            note = (f"status.json says running, but metrics.csv was last written {_duration(age)} ago: "
                    f"the run may have been killed (or runs on another machine that is not reporting); "
                    f"if it is gone, `aptrl resume {path}`")

    rate = upd_rate = eta = None
    if state == "running":
        rate = _rate(m, "interactions", RATE_WINDOW_S)
        upd_rate = _rate(m, "updates", RATE_WINDOW_S)
        left = []
        if budget and rate:
            left.append(max(budget - interactions, 0) / rate)
        if limit:
            left.append(max(limit - wall, 0.0))
        eta = min(left) if left else None

    evals = []
    e = run.evals
    if "interactions" in e:
        for k in range(len(e["interactions"])):
            row: dict[str, Any] = {"index": int(e["eval_index"][k]) if "eval_index" in e else k,
                   "interactions": int(e["interactions"][k]),
                   "test_return": float(e["test_return"][k]) if "test_return" in e else math.nan}
            if "stage" in e:
                row["stage"] = str(e["stage"][k])
            evals.append(row)

    faults = {}
    for key in ("faults", "worker_restarts", "step_timeouts", "evaluator_restarts", "eval_skipped"):
        v = _last(m, key)
        if math.isfinite(v):
            faults[key] = int(v)

    seed = cfg.get("seed")
    return RunStatus(
        path=str(path), state=state, label=run.label, env=str(cfg.get("env", "?")),
        reward=str(cfg.get("reward") or "the env's own"), seed=int(seed) if seed is not None else None,
        interactions=interactions, budget=budget, time_limit=limit, updates=updates, wall_time=wall,
        rate=rate, update_rate=upd_rate, eta_s=eta, last_row_age_s=age, alive=alive, evaluations=evals,
        checkpoint=_newest_checkpoint(path, now), faults=faults, error=st.get("error"), note=note,
    )


def _duration(s: float) -> str:
    s = int(round(s))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


def format_status(s: RunStatus, now: float | None = None, last_evals: int = 3) -> str:
    now = time.time() if now is None else now
    lines = [f"{s.path}: {s.state}" + (" (learner alive)" if s.alive else "")
             + f" - {s.label} {s.env}, reward {s.reward}, seed {s.seed}"]
    done = f"{s.interactions:,}" + (f" / {s.budget:,} ({100 * s.interactions / s.budget:.1f} %)" if s.budget else "")
    utd = f", UTD {s.updates / s.interactions:.2f}" if s.interactions else ""
    lines.append(f"  interactions {done}; updates {s.updates:,}{utd}; run time {_duration(s.wall_time)}"
                 + (f" of a {_duration(s.time_limit)} limit" if s.time_limit else ""))
    if s.state == "running":
        if s.rate is not None:
            rate = f"  now (last {RATE_WINDOW_S / 60:.0f} min of run time): {s.rate:.2f} interactions/s"
            if s.update_rate is not None:
                rate += f", {s.update_rate:.2f} updates/s"
            lines.append(rate)
        if s.eta_s is not None:
            end = time.strftime("%H:%M %Z", time.localtime(now + s.eta_s))
            lines.append(f"  ends in about {_duration(s.eta_s)} (near {end}) at this rate")
        if s.last_row_age_s is not None:
            lines.append(f"  last metrics row {_duration(s.last_row_age_s)} ago")
    if s.evaluations:
        shown = s.evaluations[-last_evals:]
        staged = len({r.get("stage") for r in s.evaluations}) > 1
        parts = [f"{r['interactions']:,}: {r['test_return']:.4g}" + (f" ({r['stage']})" if staged else "")
                 for r in shown]
        n = len(s.evaluations)
        lines.append(f"  test return at interactions ({n} evaluation{'s' if n > 1 else ''}, last {len(shown)}): "
                     + "; ".join(parts))
    else:
        lines.append("  no evaluation yet")
    if s.checkpoint:
        c = s.checkpoint
        lines.append(f"  newest checkpoint {c['name']} at {c['interactions']:,} interactions, "
                     f"written {_duration(c['age_s'])} ago")
    elif s.state == "finished":
        lines.append("  no checkpoint in the folder")
    else:
        lines.append("  no checkpoint yet: a resume starts the run again from the beginning")
    if s.state == "interrupted":
        lines.append(f"  `aptrl resume {s.path}` continues it")
    bad = {k: v for k, v in s.faults.items() if v}
    lines.append("  faults: " + (", ".join(f"{k} {v}" for k, v in bad.items()) if bad else "none"))
    if s.error:
        lines.append(f"  error: {s.error}")
    if s.note:
        lines.append(f"  note: {s.note}")
    return "\n".join(lines) + "\n"
