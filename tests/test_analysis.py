"""Reports are made from run folders alone, including ones copied elsewhere."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from aptrl.analysis.figures import report
from aptrl.analysis.runs import load_episodes, load_run
from aptrl.config import from_dict
from aptrl.training.config import TrainConfig
from aptrl.training.trainer import Trainer


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "st"
    cfg = from_dict(
        TrainConfig,
        {
            "env": "aptrl/Faulty-v0",
            "strategy": "st",
            "interactions": 300,
            "out": str(out),
            "progress": False,
            "agent": {"hidden": (32, 32), "batch_size": 32},
            "schedule": {"learning_starts": 100},
            "eval": {"every": 100, "episodes": 2, "wait": True},
        },
    )
    Trainer(cfg).run()
    return out


def test_load_run_and_episodes(run_dir):
    run = load_run(run_dir)
    assert run.label == "ST" and run.status["state"] == "finished"
    assert run.evals["interactions"][-1] == 300
    eps = load_episodes(sorted((run_dir / "episodes").glob("*.npz"))[-1])
    assert len(eps) == 2
    ep = eps[0]
    assert ep["actions"].shape == (10, 2) and ep["obs"].shape == (11, 2)
    # the stored physics reproduce the rewards (Faulty-v0 reports squared_error = -reward)
    assert np.allclose(ep["physics"]["squared_error"], -ep["rewards"])


def test_report_from_a_copied_folder(run_dir, tmp_path):
    copy = tmp_path / "elsewhere"
    shutil.copytree(run_dir, copy)
    written = report([copy, run_dir], out=tmp_path / "cmp.png")
    assert (copy / "figures" / "learning_curve.png").exists()
    assert (copy / "figures" / "telemetry.png").exists()
    assert (tmp_path / "cmp.png") in written and (tmp_path / "cmp.png").stat().st_size > 10_000


def test_report_rejects_non_run_folder(tmp_path):
    from aptrl.cli import main

    assert main(["report", str(tmp_path)]) == 2


def test_stage_switches_are_marked():
    """A GSLF run's learning curve marks where test_return changes reward."""
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from aptrl.analysis.figures import _mark_stages
    from aptrl.analysis.runs import Run

    run = Run(Path("."), {"config": {"reward": "gslf", "interactions": 1000}},
              metrics={"interactions": np.array([0.0, 1000.0]), "wall_time": np.array([0.0, 10.0])})
    fig, axes = plt.subplots(1, 3)
    _mark_stages(axes, run, "C0")
    assert [line.get_xdata()[0] for line in axes[0].lines] == [500]
    assert [line.get_xdata()[0] for line in axes[1].lines] == [5.0]
    plt.close(fig)
