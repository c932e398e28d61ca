"""Evaluation on a wall-clock schedule (``eval.every_seconds``)."""

from __future__ import annotations

import csv

import pytest

from aptrl.config import ConfigError, from_dict
from aptrl.training.config import TrainConfig
from aptrl.training.trainer import train


def test_evaluations_follow_the_clock_not_the_interactions(tmp_path):
    cfg = from_dict(
        TrainConfig,
        {
            "env": "target",
            "strategy": "spt",
            "workers": 2,
            "interactions": 100_000,
            "time_limit": 4.0,
            "step_cost": 0.002,
            "out": str(tmp_path / "run"),
            "agent": {"hidden": (16, 16), "batch_size": 16},
            "progress": False,
            "schedule": {"learning_starts": 50, "random_steps": 50},
            # every 50 interactions would be dozens of evaluations; the clock schedule replaces it
            # wait: a due evaluation is not skipped while a slow first one (a fresh evaluator) runs
            "eval": {"every": 50, "every_seconds": 1.0, "episodes": 1, "wait": True},
        },
    )
    result = train(cfg)
    with (result.run_dir / "eval.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    times = [float(r["wall_time"]) for r in rows]
    periodic, final = times[:-1], times[-1]
    # at most one evaluation per elapsed second, the first at 1 s (the final one at the time
    # limit comes on its own). Not exactly one per second: with eval.wait the trainer waits for
    # the running evaluation, and a fresh evaluator process can take seconds to start (4 s on
    # a slow 2-core machine), so due evaluations meanwhile come as one, late.
    slots = [int(t // 1.0) for t in periodic]
    assert periodic and 1.0 <= periodic[0] < 2.0, times
    assert all(a < b for a, b in zip(slots, slots[1:])), times
    assert len(periodic) <= int(final), times
    assert final >= 4.0 and int(rows[-1]["interactions"]) == result.interactions


@pytest.mark.parametrize("value", [-1.0, float("inf"), float("nan")])
def test_bad_every_seconds_is_rejected(value):
    with pytest.raises(ConfigError, match="eval.every_seconds"):
        from_dict(TrainConfig, {"eval": {"every_seconds": value}})


def test_eval_wait_runs_every_due_evaluation(tmp_path):
    """With ``eval.wait`` an evaluation due while another runs is not skipped: one row per
    ``every`` interactions (the evaluator here is slower than training: 16 test episodes of
    Target-v0 against single cheap steps)."""
    cfg = from_dict(
        TrainConfig,
        {
            "env": "target",
            "strategy": "st",
            "interactions": 120,
            "out": str(tmp_path / "run"),
            "agent": {"hidden": (16, 16), "batch_size": 16},
            "progress": False,
            "schedule": {"learning_starts": 20, "random_steps": 20},
            "eval": {"every": 10, "episodes": 16, "wait": True},
        },
    )
    result = train(cfg)
    with (result.run_dir / "eval.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["interactions"]) for r in rows] == list(range(10, 121, 10))
    with (result.run_dir / "metrics.csv").open(newline="") as f:
        assert int(list(csv.DictReader(f))[-1]["eval_skipped"]) == 0
