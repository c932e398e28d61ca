"""The paper campaign's shell tooling (experiments/paper/): the scripts find the repository
from their own place, skip what is published, refuse what is unfinished, and carry_runs.sh
packs exactly what another machine still needs.

Marked ``experiments``: not in the default run (``python -m pytest -m experiments``)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from aptrl.training.archive import read_manifest
from aptrl.training.checkpointer import Checkpointer

pytestmark = pytest.mark.experiments

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = REPO / "experiments" / "paper"


def _env(runs: Path) -> dict[str, str]:
    """The scripts call ``aptrl`` and ``python3``: this interpreter's, first on PATH."""
    return {**os.environ, "RUNS": str(runs), "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}


def _records(n: int, start: int) -> np.ndarray:
    r = np.zeros(n, dtype=[("worker_id", np.int32), ("wall_time", np.float64)])
    r["wall_time"] = start + np.arange(n)
    return r


def _fake_run(path: Path) -> Path:
    """A run folder with logs, a workers.json and six checkpoint states, the second one kept."""
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps({"config": {"env": "x"}}))
    (path / "status.json").write_text(json.dumps({"state": "interrupted"}))
    (path / "metrics.csv").write_text("wall_time,interactions\n1.0,10\n")
    (path / "workers.json").write_text(json.dumps({"workers": [1, 2], "evaluator": 3}))
    (path / "episodes").mkdir()
    (path / "episodes" / "eval_00000.npz").write_bytes(b"episode")
    ck = Checkpointer(path / "checkpoints", capacity=25)
    for i in range(6):
        ck.save({"w": torch.full((3,), float(i))}, {"interactions": 10 * (i + 1)}, _records(10, 10 * i),
                keep=i == 1)
    return path


def test_paper_finray_skips_the_published_runs_of_this_repository(tmp_path):
    """From experiments/paper/ the script finds docs/results/ of the repository: every run named
    there is published, so nothing trains; an unknown task is refused by name."""
    names = ["thrust-s0", "gslf-s1", "dinkel-s1"]
    for name in names:
        assert (REPO / "docs" / "results" / f"p13-{name}").is_dir()
    done = subprocess.run(["bash", str(SCRIPTS / "paper_finray.sh"), *names], env=_env(tmp_path / "runs"),
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.count("published already") == len(names)
    assert not list((tmp_path / "runs").iterdir())  # no run folder made
    done = subprocess.run(["bash", str(SCRIPTS / "paper_finray.sh"), "bogus-s0"], env=_env(tmp_path / "runs"),
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "unknown task in bogus-s0" in done.stdout


def test_publish_run_refuses_an_unfinished_run(tmp_path):
    run = tmp_path / "p13-thrust-s9"
    run.mkdir()
    (run / "status.json").write_text(json.dumps({"state": "interrupted"}))
    done = subprocess.run(["bash", str(SCRIPTS / "publish_run.sh"), str(run)], env=_env(tmp_path),
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "has not finished" in done.stderr
    assert not (REPO / "docs" / "results" / "p13-thrust-s9").exists()


def test_carry_runs_packs_unpublished_runs_whole_and_a_published_gslf_run_kept_only(tmp_path):
    """carry_runs.sh before the machine goes: an unpublished run is packed whole, a published
    GSLF run whose forks are not published keeps only its fork point, and the archive of a
    published run no fork needs is removed (a GSLF seed the campaign does not fork from,
    FORK_SEEDS, included)."""
    here = tmp_path / "repo"
    (here / "experiments" / "paper").mkdir(parents=True)
    shutil.copy(SCRIPTS / "carry_runs.sh", here / "experiments" / "paper")
    carry = here / "experiments" / "paper" / "carry"
    for name in ("p13-gslf-s1", "p13-thrust-s0", "p13-gslf-s2"):
        (here / "docs" / "results" / name).mkdir(parents=True)
    carry.mkdir()
    for name in ("p13-thrust-s0", "p13-gslf-s2"):
        (carry / f"{name}.tar.xz").write_bytes(b"old")
    runs = tmp_path / "runs"
    for name, state in (("p13-gslf-s1", "finished"), ("p13-thrust-s2", "interrupted"), ("p13-gslf-s0", "finished"),
                        ("p13-gslf-s2", "finished")):
        run = _fake_run(runs / name)
        (run / "config.json").write_text(json.dumps({"config": {"buffer_size": 25}}))
        (run / "status.json").write_text(json.dumps({"state": state, "interactions": 60}))
    (here / "docs" / "results" / "p13-gslf-s0").mkdir()  # published, forks not, and no fork point left:
    for meta in (runs / "p13-gslf-s0" / "checkpoints").glob("state-*/meta.json"):  # nothing to carry
        meta.write_text(meta.read_text().replace('"kept": true', '"kept": false'))
    env = _env(runs)
    script = here / "experiments" / "paper" / "carry_runs.sh"
    done = subprocess.run(["bash", str(script)], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    assert (runs / "STOP").exists()
    gslf = read_manifest(carry / "p13-gslf-s1.tar.xz")
    assert gslf["kept_only"] and gslf["states"] == ["state-000002"]
    thrust = read_manifest(carry / "p13-thrust-s2.tar.xz")
    assert not thrust["kept_only"] and thrust["states"] == ["state-000006", "state-000002"]
    assert not (carry / "p13-thrust-s0.tar.xz").exists()
    assert not (carry / "p13-gslf-s0.tar.xz").exists()
    assert not (carry / "p13-gslf-s2.tar.xz").exists()  # kept state, but no fork of seed 2 planned
    assert "--kept-only (published; its forks are not)" in done.stdout
    # an interpreter that cannot answer whether a run is live stops the script, by name
    broken = {**env, "PATH": f"{tmp_path / 'bin'}{os.pathsep}{env['PATH']}"}
    (tmp_path / "bin").mkdir()
    (tmp_path / "bin" / "python3").write_text("#!/bin/sh\nexit 1\n")
    (tmp_path / "bin" / "python3").chmod(0o755)
    done = subprocess.run(["bash", str(script)], env=broken, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "cannot ask whether" in done.stderr


def test_screen_finray_builds_each_variants_run_and_skips_finished_ones(tmp_path):
    """Each screening variant trains with its own options on top of the shared setup (an
    ``aptrl`` stand-in records the command lines), a finished run is skipped, and an unknown
    variant is refused by name."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    log = tmp_path / "calls.jsonl"
    fake = bin_dir / "aptrl"
    fake.write_text(f"#!{sys.executable}\nimport json, sys\n"
                    f"open({str(log)!r}, 'a').write(json.dumps(sys.argv[1:]) + '\\n')\n")
    fake.chmod(0o755)
    runs = tmp_path / "runs"
    (runs / "scr-paper-s0").mkdir(parents=True)
    (runs / "scr-paper-s0" / "status.json").write_text(json.dumps({"state": "finished"}))
    env = {**_env(runs), "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}", "BUDGET": "600"}
    for name in ("scr-paper-s0", "scr-ext-s1", "scr-clone-s2", "scr-extfilt-s0"):  # none of these published
        assert not (REPO / "docs" / "results" / name).exists()
    done = subprocess.run(["bash", str(SCRIPTS / "screen_finray.sh"), "paper", "ext-s1", "clone-s2", "extfilt"],
                          env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "paper finished already" in done.stdout
    calls = [json.loads(line) for line in log.read_text().splitlines()]
    assert [c[0] for c in calls] == ["train"] * 3
    for call in calls:
        assert call[1] == "finray" and call[call.index("--reward") + 1] == "dinkelbach"
        assert call[call.index("--interactions") + 1] == "600"
        assert json.loads(call[call.index("--env-kwargs") + 1])["observation"] == "extended"
    ext, clone, filt = calls
    assert ext[ext.index("--out") + 1] == str(runs / "scr-ext-s1") and "--agent.init-actor" not in ext
    assert clone[clone.index("--seed") + 1] == "2" and clone[clone.index("--out") + 1] == str(runs / "scr-clone-s2")
    assert Path(clone[clone.index("--agent.init-actor") + 1]).is_file()  # the extended-observation clone
    assert clone[clone.index("--agent.target-entropy-per-dim") + 1] == "-3"
    assert clone[clone.index("--agent.actor-warmup-updates") + 1] == "2000"
    assert json.loads(filt[filt.index("--env-kwargs") + 1])["action_filter"] == {"kind": "lowpass", "beta": 0.1}
    done = subprocess.run(["bash", str(SCRIPTS / "screen_finray.sh"), "bogus"], env=env, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 2 and "unknown variant in bogus" in done.stdout
    done = subprocess.run(["bash", str(SCRIPTS / "screen_finray.sh"), "ext"], env=env, capture_output=True,
                          text=True, timeout=60)  # scr-ext-s0 is published in docs/results: skipped
    assert done.returncode == 0 and "ext published already" in done.stdout
