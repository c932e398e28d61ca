"""The three training strategies of the paper over one set of components.

- **ST** (paper Algorithm 1): one environment; each iteration collects ``n_i`` steps, then
  updates. It is SPT with one worker.
- **SPT**: ``N`` environments stepped in lock-step — every worker takes ``n_i`` steps, the
  learner waits for the slowest, then updates; no environment steps during updates.
- **APT** (paper Algorithm 2, section 2.3): ``N`` workers step continuously and the
  learner updates continuously; neither waits for the other. The learner's only bound is
  the update-to-data limiter.

Agent, replay buffer, UTD limiter, worker code, transport, evaluator and logging are the
same objects in all three, so a comparison differs only in scheduling.
"""

from __future__ import annotations

import math
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from aptrl.agents import config_class, make_agent
from aptrl.config import from_dict, to_dict
from aptrl.envs.rewards import GSConstants, RewardSchedule, reward_fn
from aptrl.replay.buffer import ReplayBuffer
from aptrl.training.backends import LocalBackend

if TYPE_CHECKING:
    from aptrl.training.ray_backend import RayBackend
from aptrl.envs.spec import EnvSpec
from aptrl.training.config import TrainConfig
from aptrl.training.evaluator import EvalRequest, EvalSetup, Evaluator
from aptrl.training.limiter import UTDLimiter
from aptrl.training.rundir import RunDir
from aptrl.training.worker import (
    STAT_ACTIVE,
    STAT_EPISODES,
    STAT_FAULTS,
    STAT_LAST_RETURN,
    STAT_WAIT,
    probe_env,
)

METRIC_COLUMNS = [
    "wall_time",
    "interactions",
    "updates",
    "utd",
    "learner_busy",
    "worker_busy_mean",
    "worker_busy_min",
    "policy_lag_mean",
    "policy_lag_max",
    "transitions_per_s",
    "updates_per_s",
    "buffer_size",
    "episodes",
    "train_return",
    "faults",
    "worker_restarts",
    "eval_skipped",
    "stage",
]
EVAL_COLUMNS = ["eval_index", "interactions", "updates", "wall_time", "policy_version", "stage", "test_return"]


@dataclass
class TrainResult:
    """What a finished (or interrupted) run reports."""

    run_dir: Path
    interactions: int
    updates: int
    wall_time: float
    final_test_return: float
    interrupted: bool


class _Terminate(Exception):
    """SIGTERM turned into an exception in the main thread."""


class Trainer:
    """Builds every component of a run from a :class:`TrainConfig` and runs its strategy."""

    t_start: float  # perf_counter of the run's start (a resumed run's earlier time subtracted); set by run()

    def __init__(self, cfg: TrainConfig, resume: bool = False) -> None:
        """Build the run; with ``resume``, continue the run in ``cfg.out`` from its checkpoint
        (agent, optimisers, replay buffer, counters; environments start fresh episodes)."""
        cfg.validate()
        self.cfg = cfg
        self.agent_cfg = from_dict(config_class(cfg.algo), cfg.agent, prefix="agent.")
        self.n_workers = 1 if cfg.strategy == "st" else cfg.workers
        torch.set_num_threads(learner_threads(cfg.learner_threads, self.n_workers))
        self.env_spec = EnvSpec(cfg.env, dict(cfg.env_kwargs), cfg.step_cost, cfg.step_cost_sigma)
        self.env_info = probe_env(self.env_spec)
        info = self.env_info
        self.agent = make_agent(cfg.algo, info.obs_dim, info.act_dim, self.agent_cfg, seed=cfg.seed)
        self.batch_size = int(self.agent_cfg.batch_size)
        self.buffer = ReplayBuffer(cfg.buffer_size, info.obs_dim, info.act_dim, info.physics_keys, seed=cfg.seed)
        self.limiter = UTDLimiter(cfg.schedule.utd_pieces, cfg.schedule.learning_starts)
        self._init_rewards()
        stamp = time.strftime("%Y%m%d-%H%M%S")
        out = cfg.out or f"runs/{cfg.env.split('/')[-1]}-{cfg.strategy}{self.n_workers}-{cfg.algo}-{stamp}"
        resolved = to_dict(cfg)
        resolved["out"] = out
        resolved["agent"] = to_dict(self.agent_cfg)
        resolved["env_info"] = {
            "obs_dim": info.obs_dim,
            "act_dim": info.act_dim,
            "physics_keys": list(info.physics_keys),
        }
        self.resolved_config = resolved
        self.run_dir = RunDir(out, resolved, resume=resume)
        self.metrics_log = self.run_dir.csv("metrics.csv", METRIC_COLUMNS)
        self.eval_log = self.run_dir.csv("eval.csv", EVAL_COLUMNS)
        self.tb = _tensorboard_writer(self.run_dir.path / "tensorboard")
        # telemetry accumulators of the current metrics window
        self._busy = 0.0
        self._lags: list[np.ndarray] = []
        self._last_row: dict[str, Any] = {
            "t": 0.0,
            "interactions": 0,
            "updates": 0,
            "worker_active": None,
            "worker_wait": None,
        }
        self._last_agent_metrics: dict[str, float] = {}
        self._restarts = 0
        self._faults_logged = 0
        self.latest_test_return = math.nan
        self._trained_stage: str | None = None  # the reward of the latest gradient update
        self._eval_index = 0
        self._next_eval = cfg.eval.every if cfg.eval.every > 0 else math.inf
        self._next_checkpoint = cfg.checkpoint_interval
        self._updates_since_publish = 0
        self.pbar: Any = None
        self._wall_offset = 0.0
        if resume:
            self._restore()

    def _restore(self) -> None:
        """Load ``checkpoints/`` of this run folder and continue its counters and logs."""
        ck = self.run_dir.checkpoints
        if not (ck / "checkpoint.pt").exists():
            raise FileNotFoundError(f"{self.run_dir.path} has no checkpoint to resume from")
        state = torch.load(ck / "checkpoint.pt", map_location="cpu", weights_only=False)
        self.agent.load_state_dict(state["agent"])
        self.buffer.load(ck / "buffer.npz")
        self._eval_index = int(state["eval_index"])
        self._last_eval_interactions = int(state["interactions"])
        self._wall_offset = float(state["wall_time"])
        every = self.cfg.eval.every
        self._next_eval = (self.interactions // every + 1) * every if every > 0 else math.inf
        self._last_row.update(
            {"t": self._wall_offset, "interactions": self.interactions, "updates": self.agent.updates}
        )
        if self.reward_schedule is not None:
            self.stage = self.reward_schedule.stage(self.interactions)
        self._next_checkpoint = self._wall_offset + self.cfg.checkpoint_interval

    def _init_rewards(self) -> None:
        """GSLF: the learner recomputes rewards from stored physics by the stage in force."""
        cfg = self.cfg
        self.reward_schedule: RewardSchedule | None = None
        self.reward_constants: GSConstants | None = None
        self.stage = 0
        if not cfg.reward:
            return
        self.reward_schedule = RewardSchedule.parse(cfg.reward, cfg.interactions)
        self.reward_constants = GSConstants(**cfg.reward_constants)
        missing = [k for k in self.reward_schedule.required_keys() if k not in self.env_info.physics_keys]
        if missing:
            raise ValueError(
                f"reward {cfg.reward!r} needs the physical quantities {missing}, which {cfg.env} does not report "
                f"(its physics_keys: {list(self.env_info.physics_keys)})"
            )
        self._reward_fns = {n: reward_fn(n, self.reward_constants) for n in self.reward_schedule.names()}

    def _stage_name(self) -> str:
        return self.reward_schedule.stages[self.stage][0] if self.reward_schedule else "env"

    def _relabel(self, records: np.ndarray) -> None:
        """Rewards of new records by the current stage (in place)."""
        keys = self.env_info.physics_keys
        phys = {k: records["physics"][:, i] for i, k in enumerate(keys)}
        records["reward"] = self._reward_fns[self._stage_name()](phys)

    def _advance_stage(self) -> None:
        """Switch reward stage when the interaction count passes its start; relabel the buffer."""
        assert self.reward_schedule is not None
        stage = self.reward_schedule.stage(self.interactions)
        if stage == self.stage:
            return
        self.stage = stage
        self.buffer.relabel(self._reward_fns[self._stage_name()])
        self._log(
            f"reward stage {stage}: {self._stage_name()} from {self.interactions} interactions "
            f"({self.agent.updates} updates); {self.buffer.size} stored transitions relabelled"
        )

    # ------------------------------------------------------------------ components
    def _make_backend(self) -> LocalBackend | RayBackend:
        cfg = self.cfg
        common: dict[str, Any] = {
            "env_spec": self.env_spec,
            "env_info": self.env_info,
            "actor_spec": self.agent.actor_spec(),
            "n_workers": self.n_workers,
            "seed": cfg.seed,
            "random_steps": cfg.schedule.random_steps,
            "n_params": self.agent.actor_flat_weights().size,
            "ring_capacity": cfg.ring_capacity,
            "lockstep": cfg.strategy in ("st", "spt"),
        }
        if cfg.backend == "ray":
            from aptrl.training.ray_backend import RayBackend

            return RayBackend(**common, address=cfg.ray_address)
        return LocalBackend(**common)

    @property
    def interactions(self) -> int:
        return self.buffer.total_inserted

    # ------------------------------------------------------------------ learner phases
    def _ingest(self, records: np.ndarray) -> None:
        """Insert drained transitions (never beyond the interaction budget); record lags."""
        room = self.cfg.interactions - self.interactions
        if len(records) > room:
            records = records[: max(room, 0)]
        if len(records) == 0:
            return
        if self.reward_schedule is not None:
            # split at a stage boundary so each transition gets the reward of its stage
            boundary = next((st for _, st in self.reward_schedule.stages if self.interactions < st), None)
            if boundary is not None and self.interactions + len(records) > boundary:
                cut = boundary - self.interactions
                self._ingest(records[:cut])
                self._ingest(records[cut:])
                return
            self._advance_stage()
            self._relabel(records)
        self.buffer.add(records)
        acted = records["policy_version"]
        acted = acted[acted >= 0]
        if acted.size:
            self._lags.append(self.agent.updates - acted)
        if self.pbar is not None:
            self.pbar.update(len(records))

    def _update(self, n: int) -> None:
        """``n`` gradient steps, publishing weights every ``publish_every`` (APT)."""
        t0 = time.perf_counter()
        for _ in range(n):
            batch = self.buffer.sample(self.batch_size, self.agent.device)
            self._last_agent_metrics = self.agent.update(batch)
            self._updates_since_publish += 1
            if self.cfg.strategy == "apt" and self._updates_since_publish >= self.cfg.schedule.publish_every:
                self._publish()
        if n > 0:  # the stage cannot change within one call
            self._trained_stage = self._stage_name()
        self._busy += time.perf_counter() - t0

    def _publish(self) -> None:
        self.backend.publish(self.agent.actor_flat_weights(), self.agent.updates)
        self._updates_since_publish = 0

    def _allowed_updates(self) -> int:
        if self.buffer.size < self.batch_size:
            return 0
        return self.limiter.allowed(self.interactions, self.agent.updates)

    # ------------------------------------------------------------------ housekeeping
    def _housekeeping(self, force_metrics: bool = False) -> None:
        now = time.perf_counter() - self.t_start
        for k in self.backend.check_health():
            self._restarts += 1
            self._log(f"worker {k} died and was replaced (restart {self.backend.restarts[k]})")
        for _, msg in self.backend.faults():
            self._faults_logged += 1
            self._log(f"fault: {msg}")
        if self.interactions >= self._next_eval:
            self._submit_eval()
            self._next_eval += self.cfg.eval.every
        self._write_evals(self.evaluator.poll())
        if force_metrics or now - self._last_row["t"] >= self.cfg.metrics_interval:
            self._write_metrics(now)
        if now >= self._next_checkpoint:
            self.checkpoint()
            self._next_checkpoint = now + self.cfg.checkpoint_interval

    def _log(self, msg: str) -> None:
        line = f"[aptrl {time.perf_counter() - self.t_start:8.1f}s] {msg}"
        if self.pbar is not None:
            self.pbar.write(line)
        else:
            print(line, flush=True)
        with (self.run_dir.path / "events.log").open("a") as f:
            f.write(line + "\n")

    def _submit_eval(self) -> None:
        self.evaluator.submit(
            EvalRequest(
                index=self._eval_index,
                interactions=self.interactions,
                updates=self.agent.updates,
                wall_time=time.perf_counter() - self.t_start,
                version=self.agent.updates,
                weights=self.agent.actor_flat_weights(),
                # the reward these weights were trained on: an evaluation right at a stage
                # switch tests a policy that has not had an update under the new reward
                stage=self._trained_stage or self._stage_name(),
            )
        )
        self._eval_index += 1
        self._last_eval_interactions = self.interactions

    def _write_evals(self, done: list[tuple[EvalRequest, dict[str, float]]]) -> None:
        for req, summary in done:
            row: dict[str, Any] = {
                "eval_index": req.index,
                "interactions": req.interactions,
                "updates": req.updates,
                "wall_time": req.wall_time,
                "policy_version": req.version,
                "stage": req.stage,
                **summary,
            }
            self.eval_log.write(row)
            self.latest_test_return = float(row["test_return"])
            self._tb_scalars({"eval/" + k: v for k, v in summary.items()}, req.interactions)

    def _write_metrics(self, now: float) -> None:
        last = self._last_row
        dt = max(now - last["t"], 1e-9)
        stats = self.backend.worker_stats()
        active, wait = stats[:, STAT_ACTIVE], stats[:, STAT_WAIT]
        # busy = share of the window a worker spent stepping, acting and writing, i.e. not
        # waiting (for a lock-step permit or a full ring). Waits are published the moment
        # they end; a worker that only started during the window counts its active share.
        if last["worker_active"] is None:
            busy = np.clip((active - wait) / dt, 0.0, 1.0)
        else:
            running = last["worker_active"] > 0
            fresh = np.clip((active - wait) / dt, 0.0, 1.0)
            busy = np.where(running, np.clip(1.0 - (wait - last["worker_wait"]) / dt, 0.0, 1.0), fresh)
        lags = np.concatenate(self._lags) if self._lags else np.zeros(0)
        d_int = self.interactions - last["interactions"]
        d_upd = self.agent.updates - last["updates"]
        returns = stats[:, STAT_LAST_RETURN][stats[:, STAT_EPISODES] > 0]
        row: dict[str, Any] = {
            "wall_time": now,
            "interactions": self.interactions,
            "updates": self.agent.updates,
            "utd": self.agent.updates / max(self.interactions, 1),
            "learner_busy": min(self._busy / dt, 1.0),
            "worker_busy_mean": float(busy.mean()),
            "worker_busy_min": float(busy.min()),
            "policy_lag_mean": float(lags.mean()) if lags.size else math.nan,
            "policy_lag_max": float(lags.max()) if lags.size else math.nan,
            "transitions_per_s": d_int / dt,
            "updates_per_s": d_upd / dt,
            "buffer_size": self.buffer.size,
            "episodes": int(stats[:, STAT_EPISODES].sum()),
            "train_return": float(returns.mean()) if returns.size else math.nan,
            "faults": int(stats[:, STAT_FAULTS].sum()),
            "worker_restarts": self._restarts,
            "eval_skipped": self.evaluator.skipped,
            "stage": self._stage_name(),
            **self._last_agent_metrics,
        }
        self.metrics_log.write(row)
        self._tb_scalars({"train/" + k: v for k, v in row.items() if k != "interactions"}, self.interactions)
        if self.pbar is not None:
            self.pbar.set_postfix(
                upd_s=f"{row['updates_per_s']:.0f}",
                busy=f"{row['learner_busy']:.2f}",
                test=f"{self.latest_test_return:.1f}",
                refresh=False,
            )
        self._busy = 0.0
        self._lags = []
        self._last_row = {
            "t": now,
            "interactions": self.interactions,
            "updates": self.agent.updates,
            "worker_active": active,
            "worker_wait": wait,
        }

    def _tb_scalars(self, scalars: dict[str, Any], step: int) -> None:
        if self.tb is None:
            return
        for k, v in scalars.items():
            if isinstance(v, (int, float)) and math.isfinite(v):
                self.tb.add_scalar(k, v, step)

    def checkpoint(self) -> Path:
        """Agent, replay buffer and counters, written atomically to ``checkpoints/``."""
        ck = self.run_dir.checkpoints
        state = {
            "agent": self.agent.state_dict(),
            "interactions": self.interactions,
            "updates": self.agent.updates,
            "wall_time": time.perf_counter() - self.t_start,
            "eval_index": self._eval_index,
            "config": self.resolved_config,
        }
        tmp = ck / "checkpoint.pt.tmp"
        torch.save(state, tmp)
        tmp.replace(ck / "checkpoint.pt")
        self.buffer.save(ck / "buffer.npz")
        return ck / "checkpoint.pt"

    # ------------------------------------------------------------------ strategies
    def _budget_left(self) -> bool:
        """Interactions still to collect and wall time (``time_limit``) still left."""
        limit = self.cfg.time_limit
        if limit and time.perf_counter() - self.t_start >= limit:
            self.stopped_by = "time_limit"
            return False
        return self.interactions < self.cfg.interactions

    def _run_apt(self) -> None:
        """Algorithm 2: workers free-running; the learner drains, updates, publishes."""
        chunk = self.cfg.schedule.update_chunk
        while self._budget_left():
            self._ingest(self.backend.drain())
            n = min(self._allowed_updates(), chunk)
            if n > 0:
                self._update(n)
            else:
                time.sleep(0.0005)  # the limiter holds the learner; workers keep stepping
            self._housekeeping()

    def _run_lockstep(self) -> None:
        """Algorithm 1 (ST) and its synchronous parallel version (SPT)."""
        n_i = self.cfg.schedule.collect_steps
        while self._budget_left():
            remaining = self.cfg.interactions - self.interactions
            self.backend.release_steps(max(1, min(n_i, -(-remaining // self.n_workers))))
            while self.backend.pending() > 0:  # wait for the slowest environment
                self._ingest(self.backend.drain())
                if self.backend.pending() > 0:
                    time.sleep(0.0002)
                    self._housekeeping()
            self._update(self._allowed_updates())
            self._publish()
            self._housekeeping()

    def run(self) -> TrainResult:
        """Run the configured strategy to the interaction budget, or until interrupted."""
        cfg = self.cfg
        self.pbar = _progress_bar(cfg) if cfg.progress else None
        self.backend = self._make_backend()
        self.evaluator = Evaluator(
            EvalSetup(
                self.env_spec,
                self.env_info,
                self.agent.actor_spec(),
                cfg.eval.episodes,
                cfg.eval.seed,
                str(self.run_dir.episodes) if cfg.eval.save_episodes else None,
                self.reward_schedule.names() if self.reward_schedule else (),
                self.reward_constants,
            )
        )
        interrupted = False
        self.stopped_by = "interactions"
        old_term, old_int = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
        self.t_start = time.perf_counter() - self._wall_offset  # a resumed run continues its clock
        self.run_dir.status("running")
        try:
            signal.signal(signal.SIGTERM, _raise_terminate)
            # explicitly: a process started in the background by a shell inherits SIGINT ignored,
            # and kill -INT must still stop the run cleanly
            signal.signal(signal.SIGINT, signal.default_int_handler)
            self._publish()  # version 0: workers act with the initial policy after the random phase
            self.backend.start()
            self.run_dir.write_json("workers.json", {"learner": os.getpid(), "workers": self.backend.pids()})
            self._log(
                f"training {cfg.env} with {cfg.strategy.upper()} x{self.n_workers} ({cfg.algo}), "
                f"{cfg.interactions} interactions -> {self.run_dir.path}"
            )
            if cfg.strategy == "apt":
                self._run_apt()
            else:
                self._run_lockstep()
            if self.stopped_by == "time_limit":
                self._log(f"time limit of {cfg.time_limit:g} s reached at {self.interactions} interactions")
            self.backend.close()
            if self._eval_index == 0 or self._last_eval_interactions != self.interactions:
                self._submit_eval()  # the final policy is always evaluated
            self._write_evals(self.evaluator.drain())
        except (KeyboardInterrupt, _Terminate):
            interrupted = True
            self._log("interrupted: stopping workers and writing a final checkpoint")
        except BaseException as exc:
            self.run_dir.status("failed", error=repr(exc))
            raise
        finally:
            signal.signal(signal.SIGTERM, old_term)
            signal.signal(signal.SIGINT, old_int)
            self.backend.close()
            self.evaluator.close()
            if hasattr(self, "t_start"):
                self._write_metrics(time.perf_counter() - self.t_start)
            self.checkpoint()
            if self.pbar is not None:
                self.pbar.close()
            if self.tb is not None:
                self.tb.close()
        wall = time.perf_counter() - self.t_start
        self.run_dir.status(
            "interrupted" if interrupted else "finished",
            interactions=self.interactions,
            updates=self.agent.updates,
            wall_time=wall,
            final_test_return=self.latest_test_return,
            **({} if interrupted else {"stopped_by": self.stopped_by}),
        )
        return TrainResult(
            self.run_dir.path, self.interactions, self.agent.updates, wall, self.latest_test_return, interrupted
        )


def learner_threads(requested: int, n_workers: int) -> int:
    """Torch threads for the learner: as requested, or (0) the cores left after the workers
    and the evaluator, at least one — more threads than free cores slow every update down."""
    if requested > 0:
        return requested
    return max(1, (os.cpu_count() or 1) - n_workers - 1)


def _raise_terminate(signum: int, frame: Any) -> None:
    raise _Terminate()


def _progress_bar(cfg: TrainConfig) -> Any:
    from tqdm.auto import tqdm

    return tqdm(total=cfg.interactions, unit="int", dynamic_ncols=True, desc=f"{cfg.strategy.upper()}", smoothing=0.05)


def _tensorboard_writer(path: Path) -> Any:
    """A TensorBoard writer when the ``tensorboard`` extra is installed, else ``None``."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(path))


def train(cfg: TrainConfig) -> TrainResult:
    """Train with the strategy ``cfg.strategy``; the library entry point of ``aptrl train``."""
    return Trainer(cfg).run()


def resume(run_dir: str | Path, interactions: int | None = None, time_limit: float | None = None) -> TrainResult:
    """Continue an interrupted (or finished) run from its checkpoint, optionally to a larger
    interaction budget or wall-clock limit (total, earlier time included); the run folder's
    logs are appended to."""
    import json

    meta = json.loads((Path(run_dir) / "config.json").read_text())
    values = dict(meta["config"])
    values.pop("env_info", None)
    values["out"] = str(run_dir)
    if interactions is not None:
        if str(values.get("reward", "")).strip() == "gslf":
            # gslf switches at half the budget: keep the switch of the run as it was planned
            # (the buffer was relabelled there), not half of the new budget
            values["reward"] = RewardSchedule.parse("gslf", int(values["interactions"])).spec()
        values["interactions"] = interactions
    if time_limit is not None:
        values["time_limit"] = time_limit
    cfg = from_dict(TrainConfig, values)
    return Trainer(cfg, resume=True).run()
