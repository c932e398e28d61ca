"""SAC, TD3 and DDPG, each through ST, SPT and APT, with the learner's speed options set,
through the public entry point ``train(TrainConfig(...))`` on the tiny target env.

The default run has SAC through all three strategies and TD3 and DDPG through APT (the
strategies' code is the same for every algorithm); the rest of the matrix, and SAC compiled
through ``train`` (tens of seconds of compilation; compiled against eager updates is in
test_learner_speed), are ``-m slow``."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from aptrl.agents import execution
from aptrl.config import from_dict
from aptrl.training.config import TrainConfig
from aptrl.training.trainer import train

PRECISION = "bf16" if execution.cpu_bf16_matmul() is not None else "fp32"
CAN_COMPILE = execution.compile_problem(torch.device("cpu")) is None
STRATEGIES = [("st", 1), ("spt", 2), ("apt", 2)]
CASES = [
    pytest.param(algo, strategy, workers, False, id=f"{algo}-{strategy}-{workers}",
                 marks=() if algo == "sac" or strategy == "apt" else pytest.mark.slow)
    for algo in ("sac", "td3", "ddpg")
    for strategy, workers in STRATEGIES
] + [
    pytest.param("sac", "st", 1, True, id="sac-st-1-compiled", marks=[
        pytest.mark.slow, pytest.mark.skipif(not CAN_COMPILE, reason="torch.compile unusable here")]),
]


@pytest.mark.parametrize("algo, strategy, workers, compile_", CASES)
def test_every_algorithm_trains_with_the_speed_options(
    tmp_path: Path, algo: str, strategy: str, workers: int, compile_: bool
) -> None:
    options = {
        "hidden": [32, 32],
        "batch_size": 32,
        "device": "cpu",
        "precision": PRECISION,
        "adam": "fused",
        "compile": compile_,
        "prefetch": 2,
    }
    cfg = from_dict(
        TrainConfig,
        {
            "env": "aptrl/Target-v0",
            "algo": algo,
            "strategy": strategy,
            "workers": workers,
            "interactions": 400,
            "out": str(tmp_path / "run"),
            "agent": options,
            "progress": False,
            "metrics_interval": 0.2,
            "learner_threads": 1,
            "schedule": {"learning_starts": 100, "random_steps": 100},
            "eval": {"every": 0, "episodes": 1},
            # APT's workers never wait for each other: on a free env the first one up could
            # take every step while the other still imports torch
            **({"step_cost": 0.01} if strategy == "apt" else {}),
        },
    )
    result = train(cfg)
    assert result.interactions == 400 and not result.interrupted and result.updates > 0
    assert np.isfinite(result.final_test_return)
    agent = json.loads((result.run_dir / "config.json").read_text())["config"]["agent"]
    assert {k: agent[k] for k in options} == options
    with (result.run_dir / "metrics.csv").open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("critic_loss") not in (None, "", "nan")]
    assert rows and all(np.isfinite(float(r["critic_loss"])) for r in rows)
