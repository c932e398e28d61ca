"""Reading run folders. Analysis works from files only, never from live objects, so a run
folder copied to another machine gives the same figures."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


def read_table(path: Path) -> dict[str, np.ndarray]:
    """A CSV file as columns; numeric columns become float arrays (blank -> NaN)."""
    if not path.exists():
        return {}
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    out: dict[str, np.ndarray] = {}
    for key in rows[0]:
        values = [r.get(key, "") for r in rows]
        try:
            out[key] = np.array([float(v) if v not in ("", None) else math.nan for v in values])
        except ValueError:
            out[key] = np.array(values, dtype=object)
    return out


@dataclass
class Run:
    """One run folder, loaded."""

    path: Path
    meta: dict[str, Any]
    metrics: dict[str, np.ndarray] = field(default_factory=dict)
    evals: dict[str, np.ndarray] = field(default_factory=dict)
    status: dict[str, Any] = field(default_factory=dict)

    @property
    def config(self) -> dict[str, Any]:
        return self.meta.get("config", {})

    @property
    def label(self) -> str:
        """``APT-4``, ``SPT-8``, ``ST``: the paper's naming."""
        cfg = self.config
        strategy = str(cfg.get("strategy", "?")).upper()
        return strategy if strategy == "ST" else f"{strategy}-{cfg.get('workers', '?')}"


def reward_stages(run: Run) -> list[tuple[str, int]]:
    """(reward name, first interaction) of each stage of the run's reward schedule; empty
    for a run on the env's own reward."""
    from aptrl.envs.rewards import RewardSchedule

    cfg = run.config
    if not cfg.get("reward"):
        return []
    # a stage that had not begun when the run stopped (a latest start not reached) is left out
    reached = run.status.get("interactions")
    if reached is None and "interactions" in run.metrics and len(run.metrics["interactions"]):
        reached = int(run.metrics["interactions"][-1])

    def begun(start: int | None) -> bool:
        return start is not None and (reached is None or start <= int(reached))

    resolved = run.path / "reward_schedule.json"  # the starts the run had (plateau stages)
    if resolved.exists():
        stages = json.loads(resolved.read_text())["stages"]
        return [(str(name), int(start)) for name, start in stages if begun(start)]
    try:
        schedule = RewardSchedule.parse(str(cfg["reward"]), int(cfg.get("interactions", 0)))
    except ValueError:
        return []
    return [(name, start) for k, (name, start) in enumerate(schedule.stages)
            if k not in schedule.on_plateau and begun(start)]


def load_run(path: str | Path) -> Run:
    """Load ``config.json``, ``metrics.csv``, ``eval.csv`` and ``status.json`` of a run folder."""
    path = Path(path)
    cfg_file = path / "config.json"
    if not cfg_file.exists():
        raise FileNotFoundError(f"{path} is not a run folder (no config.json)")
    meta = json.loads(cfg_file.read_text())
    status_file = path / "status.json"
    status = json.loads(status_file.read_text()) if status_file.exists() else {}
    return Run(path, meta, read_table(path / "metrics.csv"), read_table(path / "eval.csv"), status)


def load_episodes(path: str | Path) -> list[dict[str, Any]]:
    """The test episodes of one ``episodes/eval_NNNNN.npz`` file."""
    with np.load(path, allow_pickle=False) as f:
        keys = [str(k) for k in f["physics_keys"]]
        n = 1 + max(int(k.split("_")[0][2:]) for k in f.files if k.startswith("ep"))
        episodes = []
        for j in range(n):
            episodes.append(
                {
                    "obs": f[f"ep{j}_obs"],
                    "actions": f[f"ep{j}_actions"],
                    "rewards": f[f"ep{j}_rewards"],
                    "physics": {k: f[f"ep{j}_physics"][:, i] for i, k in enumerate(keys)},
                    "seed": int(f[f"ep{j}_seed"]),
                    # reset options (runs before they were recorded: none)
                    "options": json.loads(str(f[f"ep{j}_options"])) if f"ep{j}_options" in f.files else {},
                    "failed": str(f[f"ep{j}_failed"]),
                }
            )
    return episodes
