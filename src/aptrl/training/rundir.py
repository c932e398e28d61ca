"""Run folders: everything a training or baseline command produces, readable anywhere.

Layout (docs/design.md, "Run folders"): ``config.json`` (resolved config, package version, git commit),
``metrics.csv`` (training telemetry), ``eval.csv`` (test return vs interactions vs wall
time), ``status.json`` (running / finished / interrupted / failed), ``checkpoints/``,
``episodes/`` (test trajectories, ``.npz``), ``figures/``. Nothing in the folder refers to
the machine it was made on except as information, so a copied folder reports the same.

Usable as ``python -m aptrl.training.rundir RUN_DIR``: prints the pid of the run's learner if
it runs on this machine, nothing otherwise, and exits 0 either way, so that a script can
tell an answer from a failure (an interpreter without this package, a wrong argument).
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path
from typing import Any

from aptrl.processes import learner_alive, live_learner  # noqa: F401  (python -m aptrl.training.rundir)
from aptrl.provenance import provenance


class CsvLog:
    """Append-only CSV whose header grows when a row brings a new column (rewritten once)."""

    def __init__(self, path: Path, columns: list[str]) -> None:
        self.path = path
        self.columns = list(columns)
        self.rows: list[dict[str, Any]] = []
        if path.exists():  # resuming: keep what is there
            with path.open(newline="") as f:
                reader = csv.DictReader(f)
                self.columns = list(reader.fieldnames or self.columns)
                self.rows = list(reader)
        else:
            self._rewrite()

    def _rewrite(self) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        with tmp.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.columns, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(self.rows)
        tmp.replace(self.path)

    def truncate(self, n: int) -> None:
        """Keep the first ``n`` rows (a resumed run drops what came after its checkpoint)."""
        self.rows = self.rows[:n]
        self._rewrite()  # also drops a line half-written when the run was killed

    def write(self, row: dict[str, Any]) -> None:
        row = {k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()}
        self.rows.append(row)
        new = [k for k in row if k not in self.columns]
        if new:
            self.columns += new
            self._rewrite()
            return
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.columns, extrasaction="ignore").writerow(row)


class RunDir:
    """Creates and writes one run folder."""

    def __init__(self, path: str | Path, config: dict[str, Any], kind: str = "train", resume: bool = False) -> None:
        self.path = Path(path)
        if (self.path / "config.json").exists() and not resume:
            raise FileExistsError(f"run folder {self.path} already holds a run; choose another --out (or resume it)")
        for sub in ("checkpoints", "episodes", "figures"):
            (self.path / sub).mkdir(parents=True, exist_ok=True)
        if not resume:
            self.write_json("config.json", {"kind": kind, "config": config, **provenance()})
        self.checkpoints = self.path / "checkpoints"
        self.episodes = self.path / "episodes"
        self.figures = self.path / "figures"

    def write_json(self, name: str, data: dict[str, Any]) -> None:
        tmp = self.path / (name + ".tmp")
        tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")
        tmp.replace(self.path / name)

    def status(self, state: str, **extra: Any) -> None:
        self.write_json("status.json", {"state": state, "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **extra})

    def csv(self, name: str, columns: list[str]) -> CsvLog:
        return CsvLog(self.path / name, columns)


if __name__ == "__main__":  # python -m aptrl.training.rundir RUN_DIR: the live learner's pid, or nothing
    import sys

    if len(sys.argv) != 2:
        sys.exit("usage: python -m aptrl.training.rundir RUN_DIR (prints its live learner's pid, or nothing)")
    found = live_learner(sys.argv[1])
    if found is not None:
        print(found)
