"""The Ray backend: the strategies, worker replacement and the CLI with workers as Ray actors."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from aptrl.config import ConfigError  # noqa: E402
from aptrl.replay.buffer import transition_dtype  # noqa: E402
from aptrl.replay.transport import RowLayout  # noqa: E402
from aptrl.training.ray_backend import RowBuffer  # noqa: E402
from aptrl.training.trainer import Trainer  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from test_training import config, read_csv  # noqa: E402


@pytest.fixture(scope="module")
def ray_instance():
    """One local Ray instance for the module's runs (a backend joins it and leaves it up).

    ``address="local"`` starts a fresh instance: without it Ray joins whatever cluster
    ``/tmp/ray/ray_current_cluster`` names, and refuses ``num_cpus`` when it finds one.
    """
    os.environ.setdefault("RAY_worker_niceness", "0")
    ray.init(address="local", num_cpus=4, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


# SPT's Ray actors (25 s here) in -m slow: the actors and their transport are APT's
@pytest.mark.parametrize("strategy, workers", [("apt", 2), pytest.param("spt", 2, marks=pytest.mark.slow)])
def test_strategies_run_with_workers_as_ray_actors(tmp_path, ray_instance, strategy, workers):
    # a 5 ms step paces the workers: free, they can take all 600 steps before the learner's
    # first published weights reach them (which is APT working, but leaves nothing to check)
    trainer = Trainer(config(tmp_path, backend="ray", strategy=strategy, workers=workers, step_cost=0.005))
    result = trainer.run()
    assert result.interactions == 600 and not result.interrupted
    assert trainer.buffer.total_inserted == 600
    stored = trainer.buffer.stored()
    assert set(np.unique(stored["worker_id"])) == set(range(workers))
    acted = stored["policy_version"][stored["policy_version"] >= 0]
    assert acted.size and acted.max() > 0  # the actors picked up published weights
    metrics = read_csv(Path(result.run_dir) / "metrics.csv")
    # telemetry travels with the transitions (a row whose window saw no take result reads 0)
    assert max(float(row["worker_busy_mean"]) for row in metrics) > 0.0
    if strategy == "spt":  # lock-step: weights reach the actors before the permits that use them
        lags = [float(r["policy_lag_max"]) for r in metrics if r["policy_lag_max"] not in ("", "nan")]
        assert lags and max(lags) <= 1.0


@pytest.mark.parametrize("strategy", ["apt", pytest.param("spt", marks=pytest.mark.slow)])
def test_a_dead_ray_actor_is_replaced(tmp_path, ray_instance, strategy):
    """The actor dies after its random phase (50 steps each); its replacement acts with the
    learner's weights at once, and in SPT steps the permits the dead one still owed."""
    marker = tmp_path / "crashed"
    cfg = config(
        tmp_path,
        backend="ray",
        env="aptrl/Faulty-v0",
        env_kwargs={"crash_at": 80, "crash_marker": str(marker)},
        strategy=strategy,
        workers=2,
        interactions=400,
        schedule={"collect_steps": 5},
    )
    trainer = Trainer(cfg)
    result = trainer.run()
    assert marker.exists() and result.interactions == 400
    backend = trainer.backend
    assert sum(backend.restarts) == 1
    if strategy == "spt":  # every permit released was collected, none twice
        assert backend.received.sum() == backend.released.sum()
    stored = trainer.buffer.stored()
    assert len(np.unique(stored[["worker_id", "wall_time"]])) == len(stored)  # no duplicates
    for k in range(2):  # past the random phase every row acted with published weights
        rows = np.sort(stored[stored["worker_id"] == k], order="wall_time")
        assert np.all(rows["policy_version"][50:] >= 0)
    metrics = read_csv(Path(result.run_dir) / "metrics.csv")
    assert int(metrics[-1]["worker_restarts"]) == 1
    assert int(metrics[-1]["episodes"]) == max(int(r["episodes"]) for r in metrics)  # counters go on
    events = (Path(result.run_dir) / "events.log").read_text()
    assert "died and was replaced" in events and "ended (" in events


def test_env_faults_reach_the_learner_from_ray_actors(tmp_path, ray_instance):
    cfg = config(tmp_path, backend="ray", env="aptrl/Faulty-v0", env_kwargs={"raise_every": 37},
                 workers=2, interactions=300)
    result = Trainer(cfg).run()
    assert result.interactions == 300
    assert "simulated solver divergence" in (Path(result.run_dir) / "events.log").read_text()


def test_ray_address_needs_the_ray_backend(tmp_path):
    with pytest.raises(ConfigError, match="ray_address"):
        config(tmp_path, ray_address="auto").validate()


def test_row_buffer_waits_when_full_and_take_frees_it():
    """A push on a full buffer waits until a take makes room, and reports the time it waited
    on the buffer's clock (a fake one here, one second a reading: no wall time is measured)."""
    layout = RowLayout(transition_dtype(2, 1, 0))
    ticks = itertools.count()
    buffer = RowBuffer(layout, capacity=3, clock=lambda: float(next(ticks)))
    for k in range(3):
        assert buffer.push_row(np.full(layout.width, k)) == 0.0
    waiting = threading.Event()  # set by the push once it finds the buffer full
    taken: list[np.ndarray] = []

    def take_once_waiting() -> None:
        waiting.wait()
        taken.append(buffer.take(0.0))

    thread = threading.Thread(target=take_once_waiting)
    thread.start()
    waited = buffer.push_row(np.full(layout.width, 3.0), should_stop=lambda: waiting.set())  # full: waits
    thread.join()
    assert waiting.is_set() and waited >= 1.0  # at least one wait, of one clock second
    np.testing.assert_array_equal(taken[0][:, 0], [0, 1, 2])
    np.testing.assert_array_equal(buffer.take(0.0)[:, 0], [3])
    assert buffer.take(0.05).shape == (0, layout.width)  # empty: returns after the timeout, with no row
    for _ in range(3):
        buffer.push_row(np.zeros(layout.width))
    assert buffer.push_row(np.zeros(layout.width), should_stop=lambda: True) == 0.0  # stop: no wait


def test_a_paused_actors_worker_sleeps_until_the_pause_is_lifted(monkeypatch):
    """A paused actor's worker thread waits on the pause itself rather than waking every few
    milliseconds: lifting the pause wakes it at once (here the longest wait is made 60 s, so
    only the wake-up can end it), a late call never undoes a newer one, and an actor that is not
    paused does not wait."""
    from aptrl.training.ray_backend import PauseSignal

    monkeypatch.setattr(PauseSignal, "WAIT", 60.0)
    signal = PauseSignal(paused=True)
    woke = threading.Event()
    started = threading.Event()

    def worker() -> None:
        started.set()
        signal.wait_cleared(0.002)
        woke.set()

    thread = threading.Thread(target=worker, daemon=True)
    thread.start()
    started.wait(5)
    assert not woke.wait(0.2)  # still paused: still asleep
    signal.apply(False, seq=2)
    assert woke.wait(10)  # woken by the lift, long before the 60-s wait ends
    thread.join(5)
    signal.apply(True, seq=1)  # older than the lift: ignored
    assert not signal.is_set()
    signal.wait_cleared(0.002)  # not paused: returns at once


@pytest.mark.slow  # a CLI run on its own Ray instance: 26 s on a 2-core machine
def test_cli_trains_on_a_private_ray_instance(tmp_path):
    """``--backend ray`` without an address starts Ray for the run and shuts it down after."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "aptrl", "train", "target", "--backend", "ray", "--strategy", "apt",
           "--workers", "2", "--interactions", "300", "--eval.every", "0", "--eval.episodes", "1",
           "--agent.hidden", "32,32", "--agent.batch-size", "32", "--schedule.learning-starts", "100",
           "--schedule.random-steps", "100", "--progress", "false", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    status = (out / "status.json").read_text()
    assert '"finished"' in status
    rows = read_csv(out / "metrics.csv")
    assert int(rows[-1]["interactions"]) == 300


def test_the_runs_sigterm_handler_outlives_ray_init(monkeypatch):
    """ray.init gives the driver a SIGTERM handler that calls sys.exit; the backend puts the
    run's own back, so that SIGTERM (Slurm's requeue) still ends in a final checkpoint."""
    import signal
    import types

    from aptrl.training.ray_backend import RayBackend

    def runs_handler(signum, frame):
        raise AssertionError("not called here")

    def like_ray_init():
        signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(signum))

    monkeypatch.setattr("aptrl.training.ray_backend.ray.is_initialized", lambda: False)
    previous = signal.signal(signal.SIGTERM, runs_handler)
    try:
        RayBackend._connect(types.SimpleNamespace(_init_ray=like_ray_init))  # type: ignore[arg-type]
        assert signal.getsignal(signal.SIGTERM) is runs_handler
    finally:
        signal.signal(signal.SIGTERM, previous)


@pytest.mark.slow  # 29 s on a 2-core machine; the local backend's interrupt test stays in the default run
@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_interrupt_stops_the_ray_actors_and_checkpoints(tmp_path, signame, wait_for):
    """SIGINT or SIGTERM to a run on a private Ray instance: checkpoint, status, and no actor left."""
    import json
    import signal

    from test_training import _alive, learning

    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "aptrl", "train", "target", "--backend", "ray", "--workers", "2",
           "--interactions", "100000000", "--step-cost", "0.01", "--agent.hidden", "32,32",
           "--schedule.learning-starts", "50", "--progress", "false", "--out", str(run)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wait_for(lambda: (run / "workers.json").exists(), "workers.json", timeout=180, proc=proc)
    wait_for(lambda: learning(run), "a metrics row with updates (the learner in its loop)", timeout=180, proc=proc)
    proc.send_signal(getattr(signal, signame))
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130, out[-3000:]
    pids = json.loads((run / "workers.json").read_text())["workers"]
    assert len(pids) == 2
    wait_for(lambda: not [p for p in pids if _alive(p)],
             lambda: f"the Ray actors to end with the run; alive: {[p for p in pids if _alive(p)]}", timeout=10)
    assert json.loads((run / "status.json").read_text())["state"] == "interrupted"
    assert list((run / "checkpoints").glob("state-*/state.pt"))


def test_a_number_min_utd_is_accepted_with_ray(tmp_path):
    """Ray actors on the learner's node can be paused, so a hand-set band is allowed."""
    config(tmp_path, backend="ray", schedule={"min_utd": "0.5"}).validate()


def test_ray_actors_pause_one_by_one_and_say_where_they_run(ray_instance, wait_for):
    """``pause_workers`` reaches only the actors named; they report the learner's node, and
    an actor elsewhere would not count as co-located."""
    from aptrl.agents import make_agent
    from aptrl.agents.config import SACConfig
    from aptrl.envs.spec import EnvSpec
    from aptrl.training.ray_backend import RayBackend
    from aptrl.training.worker import STAT_PAUSED, STAT_STEPS, probe_env

    spec = EnvSpec("aptrl/Target-v0", {}, step_cost=0.002)
    info = probe_env(spec)
    agent = make_agent("sac", info.obs_dim, info.act_dim, SACConfig(hidden=(8, 8)), seed=0)
    backend = RayBackend(spec, info, agent.actor_spec(), 2, 0, 0, agent.actor_flat_weights().size, 256)
    try:
        backend.publish(agent.actor_flat_weights(), 0)
        backend.start()
        assert backend.colocated() == [True, True]

        def until(cond, what):
            wait_for(cond, what, tick=lambda: (backend.drain(), backend.check_health()))

        until(lambda: backend.stats[:, STAT_STEPS].min() > 10, "the actors' first steps")
        backend.pause_workers({0})
        until(lambda: backend.stats[0, STAT_PAUSED] > 0.1, "actor 0 to pause")
        steps = backend.stats[:, STAT_STEPS].copy()
        until(lambda: backend.stats[1, STAT_STEPS] > steps[1] + 20, "actor 1 to step on (it was not paused)")
        assert backend.stats[0, STAT_STEPS] <= steps[0] + 1  # at most the step it was in
        backend.pause_workers(())
        until(lambda: backend.stats[0, STAT_STEPS] > steps[0] + 20, "actor 0 to resume")
        backend._here = ("another-host", "another-node")  # the learner elsewhere
        assert backend.colocated() == [False, False]
    finally:
        backend.close()


@pytest.mark.slow  # 90 s: the time limit counts the actors' start (23-42 s here on a loaded machine)
def test_auto_pauses_cpu_bound_ray_actors_on_the_learners_node(tmp_path, ray_instance):
    """Ray actors of a free env share the learner's cores here: auto measures that and
    pauses them, as it would local processes."""
    cfg = config(tmp_path, backend="ray", interactions=10**7, time_limit=90.0,
                 schedule={"learning_starts": 200, "random_steps": 200}, eval={"every": 0, "episodes": 1})
    result = Trainer(cfg).run()
    events = (Path(result.run_dir) / "events.log").read_text()
    assert "rate limiter (min_utd auto): pausing workers 0, 1" in events, events
    rows = read_csv(Path(result.run_dir) / "metrics.csv")
    assert max(float(r["worker_paused"]) for r in rows) > 0.2
