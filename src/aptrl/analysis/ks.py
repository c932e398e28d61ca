"""Kuramoto-Sivashinsky figures from a run's stored test episodes: the field u(x, t) and the
forcing f(x, t) over space and time, controlled against uncontrolled, and the dissipation
over time.

What a KS test episode stores (``episodes/eval_NNNNN.npz``, written by the evaluator): the
observations, which for ``KS-v0`` are the full state u at the 64 grid points after every
control step (and at the start), the agent's actions in [-1, 1], the rewards and the
per-step ``dissipation`` and ``power``, and the reset seed. So the controlled u is read as
stored; the forcing is rebuilt from the actions (paper eq. 19: f(x) = sum_i a_i psi_i(x) with
the env's scaling of a_i); the uncontrolled flow from the same start is not stored and is
computed by stepping a fresh env, made from the run's ``config.json`` and reset with the
episode's seed, with zero actions. The same env replays the stored actions too, as a check
that it reproduces the stored dissipation (the KS env is deterministic).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from aptrl.analysis.finray import episode_files, pick_episode
from aptrl.analysis.plotting import pyplot, save_figure
from aptrl.analysis.runs import Run


def is_ks(run: Run) -> bool:
    """A run on a KS env whose test episodes carry the dissipation."""
    return "KS" in str(run.config.get("env", "")) and "test_dissipation_sum" in run.evals


@dataclass
class KSEpisode:
    """One test episode over space and time, with its uncontrolled twin."""

    x: np.ndarray  # (n,) grid
    t: np.ndarray  # (steps + 1,) time at the control-step ends, t[0] = 0
    u: np.ndarray  # (steps + 1, n) controlled, as stored
    f: np.ndarray  # (steps, n) forcing held over each control step
    dissipation: np.ndarray  # (steps,) stored, controlled
    power: np.ndarray  # (steps,) stored, controlled
    u_free: np.ndarray  # (steps + 1, n) uncontrolled from the same start
    dissipation_free: np.ndarray  # (steps,)
    replay_difference: float  # max |replayed - stored| dissipation per step, relative to its max
    index: int  # evaluation index
    seed: int


def _env(run: Run) -> Any:
    from aptrl.envs.spec import EnvSpec

    cfg = run.config
    env = EnvSpec(str(cfg["env"]), dict(cfg.get("env_kwargs", {}))).make(with_cost=False)
    if not hasattr(env.unwrapped, "solver") or not hasattr(env.unwrapped.solver, "forcing"):
        raise ValueError(f"{run.path}: KS figures need a KS-v0 run, its env is {cfg['env']!r}")
    return env


def _env_action(env: Any, a: np.ndarray) -> np.ndarray:
    """The agent's action in [-1, 1] on the env's Box bounds, as the trainer maps it."""
    low, high = env.action_space.low, env.action_space.high
    a = np.clip(np.asarray(a, dtype=np.float64), -1.0, 1.0)
    return (low + 0.5 * (a + 1.0) * (high - low)).astype(np.float32)


def ks_episode(run: Run, eval_index: int | None = None, episode: int = 0) -> KSEpisode:
    """Test episode ``episode`` of evaluation ``eval_index`` (default: the last), with the
    uncontrolled flow from its start and the check that a replay reproduces it."""
    from aptrl.solvers.ks import ACTION_BOUND

    ep, index = pick_episode(run, eval_index, episode)
    env = _env(run)
    ks = env.unwrapped
    solver = ks.solver
    obs, _ = env.reset(seed=ep["seed"])
    u_stored = np.asarray(ep["obs"], dtype=np.float64)
    if u_stored.shape[1] != solver.n or not np.allclose(obs, u_stored[0], atol=1e-6):
        raise ValueError(f"{run.path}: the env reset with seed {ep['seed']} does not start where the stored "
                         "episode starts (another start-state bank or env arguments)")
    actions = [_env_action(env, a) for a in ep["actions"]]
    replayed = []
    for a in actions:
        _, _, _, truncated, info = env.step(a)
        replayed.append(info["dissipation"])
    env.reset(seed=ep["seed"])
    free_u, free_d = [u_stored[0]], []
    zero = np.zeros(env.action_space.shape, dtype=np.float32)
    for _ in actions:
        o, _, _, _, info = env.step(zero)
        free_u.append(np.asarray(o, dtype=np.float64))
        free_d.append(info["dissipation"])
    env.close()
    stored_d = np.asarray(ep["physics"]["dissipation"], dtype=np.float64)
    scale = max(float(np.abs(stored_d).max(initial=0.0)), 1e-12)
    diff = float(np.abs(np.asarray(replayed) - stored_d).max(initial=0.0)) / scale if len(stored_d) else 0.0
    f = np.array([solver.forcing(ACTION_BOUND * np.clip(np.asarray(a, dtype=np.float64), -1, 1)) for a in actions])
    T = solver.control_duration
    return KSEpisode(
        x=np.asarray(solver.x), t=T * np.arange(len(u_stored)), u=u_stored,
        f=f.reshape(len(actions), solver.n), dissipation=stored_d,
        power=np.asarray(ep["physics"]["power"], dtype=np.float64), u_free=np.array(free_u),
        dissipation_free=np.array(free_d), replay_difference=diff, index=index, seed=int(ep["seed"]))


def spacetime_figure(run: Run, out: Path, eval_index: int | None = None, episode: int = 0,
                     data: KSEpisode | None = None) -> Path:
    """u(x, t) uncontrolled and controlled (one colour range), the forcing f(x, t) of the
    controlled episode (the uncontrolled one has f = 0), and the dissipation
    <u_xx^2 + u_x^2> per control step of both, with the input power <u f> of the
    controlled one (their sum is minus the reward, paper eq. 20)."""
    plt = pyplot()
    d = data if data is not None else ks_episode(run, eval_index, episode)
    fig, axes = plt.subplots(1, 4, figsize=(18, 4.6), gridspec_kw={"width_ratios": [1, 1, 1, 1.3]})
    lim = float(max(np.abs(d.u).max(), np.abs(d.u_free).max()))
    extent = (float(d.x[0]), float(d.x[-1] + (d.x[1] - d.x[0])), float(d.t[0]), float(d.t[-1]))
    for ax, u, title in ((axes[0], d.u_free, "u uncontrolled"), (axes[1], d.u, "u controlled")):
        im = ax.imshow(u, origin="lower", aspect="auto", cmap="RdBu_r", vmin=-lim, vmax=lim, extent=extent,
                       interpolation="nearest")
        ax.set_title(title)
    fig.colorbar(im, ax=axes[1], label="u")
    flim = max(float(np.abs(d.f).max(initial=0.0)), 1e-12)
    fim = axes[2].imshow(d.f, origin="lower", aspect="auto", cmap="PuOr_r", vmin=-flim, vmax=flim,
                         extent=(extent[0], extent[1], float(d.t[0]), float(d.t[-1])), interpolation="nearest")
    fig.colorbar(fim, ax=axes[2], label="f")
    axes[2].set_title("forcing f controlled (uncontrolled: f = 0)")
    for ax in axes[:3]:
        ax.set_xlabel("x")
        ax.set_ylabel("t")
    steps_t = d.t[1:]
    axes[3].plot(steps_t, d.dissipation_free, color="0.4", label=f"uncontrolled (sum {d.dissipation_free.sum():.4g})")
    axes[3].plot(steps_t, d.dissipation, color="C0", label=f"controlled (sum {d.dissipation.sum():.4g})")
    axes[3].plot(steps_t, d.power, color="C1", lw=0.8, label=f"input power <u f>, controlled (sum {d.power.sum():.3g})")
    axes[3].set_xlabel("t")
    axes[3].set_ylabel("dissipation <u_xx^2 + u_x^2> per control step")
    axes[3].legend(fontsize=8)
    axes[3].grid(alpha=0.3)
    fig.suptitle(f"{run.label}: KS test episode {episode} of evaluation {d.index} (reset seed {d.seed}); "
                 f"replay reproduces the stored dissipation to {d.replay_difference:.1g} (relative)")
    return save_figure(fig, out)


def ks_figures(run: Run) -> list[Path]:
    """The KS figures the run folder has the data for, into its ``figures/``."""
    if not is_ks(run) or not episode_files(run):
        return []
    return [spacetime_figure(run, run.path / "figures" / "ks_spacetime.png")]
