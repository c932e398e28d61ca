"""The paper's fin-ray figures from a real (tiny) GSLF run folder and baseline folder, and
the deterministic replay of a stored test episode."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from aptrl.analysis import finray as fa
from aptrl.analysis.replay import replay_figures, replay_run
from aptrl.analysis.runs import load_run
from aptrl.baselines.sinusoid import grid_search
from aptrl.config import from_dict
from aptrl.training.config import TrainConfig
from aptrl.training.trainer import Trainer

FAST = {"cycles": 0.02, "steps_per_control": 5, "solver": {"cells_per_length": 16, "n_elements": 16}}


@pytest.fixture(scope="module")
def finray_run(tmp_path_factory):
    """ST on FinRay-v0 with GSLF (r_GS, then r_LF from 24 interactions), 4-step episodes,
    an evaluation every 8 interactions."""
    out = tmp_path_factory.mktemp("runs") / "finray"
    cfg = from_dict(
        TrainConfig,
        {
            "env": "aptrl/FinRay-v0",
            "env_kwargs": FAST,
            "strategy": "st",
            "interactions": 48,
            "reward": "gslf",
            "out": str(out),
            "progress": False,
            "agent": {"hidden": (16, 16), "batch_size": 8},
            "schedule": {"learning_starts": 8, "random_steps": 8},
            "eval": {"every": 8, "episodes": 1},
        },
    )
    Trainer(cfg).run()
    return out


@pytest.fixture(scope="module")
def baseline_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("baseline")
    grid_search(out, FAST, epsilon0=(0.001, 0.003), phi_deg=(0.0, 90.0), progress=False)
    return out


def test_baseline_best_cases_with_their_series(baseline_dir):
    best = fa.read_baseline(baseline_dir)
    assert set(best) == {"thrust", "efficiency", "unactuated"}
    for entry in best.values():
        s = entry["series"]
        assert len(s["thrust"]) == 4 and np.isclose(s["thrust"].sum(), entry["total_thrust"])
    with pytest.raises(FileNotFoundError, match="not a baseline folder"):
        fa.read_baseline(baseline_dir / "cases")


def test_finray_report_figures(finray_run, baseline_dir, tmp_path):
    from aptrl.cli import main

    copy = tmp_path / "copied"  # the figures come from the folder alone
    shutil.copytree(finray_run, copy)
    assert main(["report", str(copy), "--baseline", str(baseline_dir)]) == 0
    for name in ("learning_curve", "telemetry", "rewards", "control", "trajectories"):
        assert (copy / "figures" / f"{name}.png").stat().st_size > 10_000, name
    run = load_run(copy)
    assert fa.is_finray(run) and fa.comparison_case(run) == "efficiency"
    assert fa.eval_stages(run)[0] == "gs" and fa.eval_stages(run)[max(fa.eval_stages(run))] == "lf"


def test_trajectories_and_their_principal_components(finray_run):
    run = load_run(finray_run)
    x, index, eta = fa.trajectory_matrix(run)
    n_evals = len(run.evals["interactions"])
    assert x.shape == (n_evals, 4 * 112 + 4 * 1) and list(index) == list(range(n_evals))
    assert np.all(np.isfinite(eta))
    weights, proj = fa.principal_components(x)
    assert np.isclose(weights.sum(), 1.0) and np.all(np.diff(weights) <= 1e-12)
    # a rotation: the projection keeps the distances between trajectories
    x64 = x.astype(np.float64)
    assert np.isclose(np.linalg.norm(proj[0] - proj[1]), np.linalg.norm(x64[0] - x64[1]))
    with pytest.raises(ValueError, match="at least two"):
        fa.principal_components(x[:1])


def test_pick_episode_names_what_is_missing(finray_run, tmp_path):
    run = load_run(finray_run)
    with pytest.raises(FileNotFoundError, match="no evaluation 99"):
        fa.pick_episode(run, 99)
    with pytest.raises(ValueError, match="not episode 3"):
        fa.pick_episode(run, 0, episode=3)
    bare = tmp_path / "bare"
    shutil.copytree(finray_run, bare, ignore=shutil.ignore_patterns("episodes"))
    with pytest.raises(FileNotFoundError, match="no test episodes"):
        fa.pick_episode(load_run(bare), None)


def test_replay_reproduces_the_stored_episode(finray_run, baseline_dir):
    run = load_run(finray_run)
    replay, ep, index, diff = replay_run(run, snapshot_steps=(2, 4), last=3)
    assert diff < 1e-9  # deterministic: the same thrust and power, step by step
    assert index == max(fa.eval_stages(run)) and sorted(replay.snapshots) == [2, 4]
    assert sorted(replay.shapes) == [2, 3, 4]
    assert np.allclose(replay.thrust, ep["physics"]["thrust"])

    written, _ = replay_figures(finray_run, baseline_dir=baseline_dir, snapshot_steps=(2, 4), last=3)
    names = sorted(p.name for p in written)
    assert names == [f"shapes_eval{index:05d}.png", f"vorticity_eval{index:05d}.png"]
    assert all(p.stat().st_size > 10_000 for p in written)


def test_replay_refuses_an_episode_it_does_not_reproduce(finray_run, tmp_path):
    """A run folder from another solver revision (here: doctored thrust) is not silently redrawn."""
    from aptrl.cli import main

    copy = tmp_path / "doctored"
    shutil.copytree(finray_run, copy)
    path = sorted((copy / "episodes").glob("eval_*.npz"))[-1]
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["ep0_physics"] = arrays["ep0_physics"] * 1.01
    np.savez_compressed(path, **arrays)
    with pytest.raises(RuntimeError, match="does not reproduce"):
        replay_figures(copy, snapshot_steps=(4,))
    assert main(["replay", str(copy), "--snapshots", "4"]) == 2
    assert main(["replay", str(finray_run), "--snapshots", "9"]) == 2  # outside the 4-step episode


def test_replay_rejects_runs_of_other_envs(tmp_path):
    out = tmp_path / "ks"
    out.mkdir()
    (out / "config.json").write_text(json.dumps({"config": {"env": "aptrl/Target-v0", "env_kwargs": {}}}))
    from aptrl.analysis.replay import make_env

    with pytest.raises(ValueError, match="needs a FinRay-v0 run"):
        make_env(load_run(out))


def test_vorticity_snapshot_of_a_simulation(tmp_path):
    """``python -m aptrl.solvers.fsi.plotting`` (docs/finray_vorticity.png) draws through the same helper."""
    from dataclasses import replace

    from aptrl.solvers.fsi.plotting import plot_vorticity
    from aptrl.solvers.fsi.simulation import FinRayConfig, FinRaySimulation

    sim = FinRaySimulation(replace(FinRayConfig(), cells_per_length=16, n_elements=16))
    for _ in range(5):
        sim.step(0.001)
    plot_vorticity(sim, str(tmp_path / "w.png"))
    assert (tmp_path / "w.png").stat().st_size > 10_000
