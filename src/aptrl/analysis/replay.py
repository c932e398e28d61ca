"""Re-run a stored test episode of a fin-ray run to see its flow (paper figures 6-7, 10-11).

The evaluator stores each test episode's actions; the environment is deterministic, so
stepping a fresh ``FinRay-v0`` (made from the run's ``config.json``) with those actions
reproduces the episode — this module checks that it does, against the stored thrust and
power — and can then show what the stored numbers cannot: the vorticity field at chosen
control steps and the ray's shape over the last control steps, beside the same views of
the baseline's best sinusoid. Nothing of the training (no network, no torch) is needed.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from aptrl.analysis.finray import BASELINE_CASES, comparison_case, pick_episode
from aptrl.analysis.plotting import pyplot, save_figure
from aptrl.analysis.runs import Run, load_run

if TYPE_CHECKING:
    from aptrl.solvers.fsi.simulation import FlowFields

#: the paper's snapshot steps: the 60th, 65th, 70th, 75th and last of 80 control steps
PAPER_SNAPSHOTS = (60, 65, 70, 75, 80)


@dataclass
class Replay:
    """What one re-run episode shows: vorticity snapshots and ray shapes per control step."""

    label: str
    config: Any = None  # the solver's FinRayConfig
    snapshots: dict[int, tuple[FlowFields, np.ndarray]] = field(default_factory=dict)  # control step -> (flow, ray)
    shapes: dict[int, np.ndarray] = field(default_factory=dict)  # control step -> ray (n, 2)
    thrust: np.ndarray = field(default_factory=lambda: np.zeros(0))
    power: np.ndarray = field(default_factory=lambda: np.zeros(0))
    failed: str = ""  # why the re-run simulation stopped early
    difference: float = 0.0  # from the stored thrust and power, relative to max |C_P,i|
    first_different: int | None = None  # first control step beyond the tolerance


def _drive(env: Any, n_steps: int, step: Callable[[int], tuple[Any, ...]], snapshot_steps: Sequence[int],
           shape_steps: Sequence[int], label: str) -> Replay:
    out = Replay(label, env.config)
    thrust, power = [], []
    for i in range(1, n_steps + 1):
        _, _, _, truncated, info = step(i)
        if info.get("aborted"):
            out.failed = str(info["aborted"])
            break
        thrust.append(info["thrust"])
        power.append(info["power"])
        if i in snapshot_steps:
            out.snapshots[i] = (env.sim.fields(), env.ray_positions())
        if i in shape_steps:
            out.shapes[i] = env.ray_positions()
        if truncated:
            break
    out.thrust, out.power = np.array(thrust), np.array(power)
    return out


def make_env(run: Run) -> Any:
    """A fresh environment exactly as the run's evaluator made it (no simulated step cost)."""
    from aptrl.envs.spec import EnvSpec

    cfg = run.config
    env = EnvSpec(str(cfg["env"]), dict(cfg.get("env_kwargs", {}))).make(with_cost=False).unwrapped
    if not hasattr(env, "sim") or not hasattr(env, "step_prescribed"):
        raise ValueError(f"{run.path}: replay needs a FinRay-v0 run, its env is {cfg['env']!r}")
    return env


def _difference(replay: Replay, thrust: np.ndarray, power: np.ndarray, tolerance: float) -> None:
    """Set ``replay.difference`` (largest |difference| of thrust and power per step from the
    stored ones, relative to the largest stored |C_P,i|; inf when the replay ended early)
    and ``replay.first_different`` (the first control step beyond ``tolerance``)."""
    m = min(len(replay.thrust), len(thrust))
    scale = max(float(np.max(np.abs(power))) if len(power) else 1.0, 1e-12)
    per_step = np.maximum(np.abs(replay.thrust[:m] - thrust[:m]), np.abs(replay.power[:m] - power[:m])) / scale
    replay.difference = float(per_step.max(initial=0.0))
    over = np.flatnonzero(per_step > tolerance)
    replay.first_different = int(over[0]) + 1 if over.size else None
    if m < len(thrust):  # the replay diverged where the stored episode did not
        replay.difference = np.inf
        replay.first_different = replay.first_different or m + 1


def replay_run(
    run: Run,
    eval_index: int | None = None,
    episode: int = 0,
    snapshot_steps: Sequence[int] = PAPER_SNAPSHOTS,
    last: int = 20,
    tolerance: float = 1e-6,
) -> tuple[Replay, dict[str, Any], int]:
    """Re-run test episode ``episode`` of evaluation ``eval_index`` (default: the last).
    Returns the replay (with its difference from the stored thrust and power), the stored
    episode and the evaluation's index."""
    ep, index = pick_episode(run, eval_index, episode)
    env = make_env(run)
    actions = ep["actions"]
    n = len(actions)
    bad = [s for s in snapshot_steps if not 1 <= s <= n]
    if bad:
        why = f" (the stored episode diverged: {ep['failed']})" if ep["failed"] else ""
        raise ValueError(f"snapshot steps {bad} are outside the episode's control steps 1..{n}{why}")
    env.reset(seed=ep["seed"], options=ep.get("options") or None)
    replay = _drive(env, n, lambda i: env.step(actions[i - 1]), snapshot_steps,
                    range(max(1, n - last + 1), n + 1), f"RL (evaluation {index})")
    _difference(replay, ep["physics"]["thrust"], ep["physics"]["power"], tolerance)
    return replay, ep, index


def replay_baseline(run: Run, baseline_dir: str | Path, case: str | None = None, last: int = 20,
                    tolerance: float = 1e-6) -> Replay:
    """The baseline's best sinusoid (``case``: thrust, efficiency or unactuated; default
    :func:`comparison_case`) re-run in the run's environment, snapshot at its last control
    step, with its difference from the baseline's stored series."""
    from aptrl.analysis.finray import check_baseline, read_baseline
    from aptrl.baselines.cases import Case

    case = case or comparison_case(run)
    if case not in BASELINE_CASES:
        raise ValueError(f"baseline case must be one of {BASELINE_CASES}, got {case!r}")
    baseline = read_baseline(baseline_dir)
    check_baseline(run, baseline)
    entry = baseline.case(case)
    c = Case(entry["epsilon0"], entry["phi_deg"])
    env = make_env(run)
    n = len(entry["series"]["thrust"])
    env.reset(options={"epsilon": float(c.offset(env, 0)[0])})
    label = f"best {case} sinusoid (eps0 {c.epsilon0:.4f}, phi {c.phi_deg:.0f})"
    replay = _drive(env, n, lambda i: env.step_prescribed(c.offset(env, i)), (n,),
                    range(max(1, n - last + 1), n + 1), label)
    _difference(replay, entry["series"]["thrust"], entry["series"]["power"], tolerance)
    if not replay.difference <= tolerance:
        raise RuntimeError(
            f"the baseline's {label}, re-run in this run's environment, does not reproduce its stored series"
            f" ({_why(replay)}): the baseline {baseline.path} was made by commit {baseline.git_commit}, whose"
            " solver or defaults differ from this one")
    return replay


def _why(replay: Replay) -> str:
    where = f"from control step {replay.first_different}" if replay.first_different else ""
    if replay.failed:
        return f"the replay diverged: {replay.failed}" + (f"; it differs {where}" if where else "")
    return f"largest difference {replay.difference:.3g} of max |C_P,i| {where}".strip()


def vorticity_figure(replay: Replay, config: Any, out: Path, baseline: Replay | None = None) -> Path:
    """Paper figures 6 and 10: vorticity at the snapshot steps, with the baseline's at its
    last control step as the final panel; one colour range for all panels."""
    from aptrl.solvers.fsi.plotting import WINDOW, draw_vorticity, vorticity_limit

    plt = pyplot()
    panels = [(f"{r.label}, control step {i}", *r.snapshots[i])
              for r in (replay, baseline) if r is not None for i in sorted(r.snapshots)]
    if not panels:
        raise ValueError("no snapshots to draw")
    limit = max(vorticity_limit(f, config) for _, f, _ in panels)
    cols = 3 if len(panels) > 4 else len(panels)
    rows = -(-len(panels) // cols)
    aspect = (WINDOW[3] - WINDOW[2]) / (WINDOW[1] - WINDOW[0])
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 5.2 * aspect * rows + 0.8), squeeze=False)
    image = None
    for ax, (title, fields, ray) in zip(axes.flat, panels, strict=False):
        image = draw_vorticity(ax, fields, ray, config, limit)
        ax.set_title(title, fontsize=9)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    fig.colorbar(image, ax=axes, label="vorticity (1/s)", shrink=0.7)
    return save_figure(fig, out, dpi=110, tight=False)


def shapes_figure(replay: Replay, config: Any, out: Path, baseline: Replay | None = None) -> Path:
    """Paper figures 7 and 11: the ray at the end of each of the last control steps,
    darker for later steps; the baseline beside it."""
    plt = pyplot()
    sets = [replay] + ([baseline] if baseline is not None else [])
    fig, axes = plt.subplots(1, len(sets), figsize=(5.5 * len(sets), 4.5), squeeze=False, sharey=True)
    L = config.length
    x0, y0 = config.motion.root
    cmap = plt.get_cmap("Blues")
    for ax, r in zip(axes.flat, sets, strict=True):
        steps = sorted(r.shapes)
        for k, i in enumerate(steps):
            ray = r.shapes[i]
            shade = 0.3 + 0.7 * (k + 1) / len(steps)
            ax.plot((ray[:, 0] - x0) / L, (ray[:, 1] - y0) / L, color=cmap(shade), lw=1.5)
            ax.plot((ray[0, 0] - x0) / L, (ray[0, 1] - y0) / L, "o", color=cmap(shade), ms=3)
        ax.set_title(f"{r.label}\ncontrol steps {steps[0]}-{steps[-1]}" if steps else r.label, fontsize=9)
        ax.set_xlabel("x / L")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("y / L")
    return save_figure(fig, out)


def replay_figures(
    path: str | Path,
    eval_index: int | None = None,
    episode: int = 0,
    baseline_dir: str | Path | None = None,
    case: str | None = None,
    snapshot_steps: Sequence[int] = PAPER_SNAPSHOTS,
    last: int = 20,
    tolerance: float = 1e-6,
) -> tuple[list[Path], float]:
    """Re-run a test episode (and the baseline's best sinusoid when a baseline folder is
    given) and write ``figures/vorticity_evalNNNNN.png`` and ``figures/shapes_evalNNNNN.png``.
    Returns the figures and the replay's difference from the stored episode. A replay that
    does not reproduce its stored numbers within ``tolerance`` (relative to max |C_P,i|)
    raises: a run made by a solver with other numerics, or on a machine whose round-off
    differs (the flow amplifies it over thousands of steps; raise the tolerance for that)."""
    import platform

    import numpy

    run = load_run(path)
    replay, ep, index = replay_run(run, eval_index, episode, snapshot_steps, last, tolerance)
    if not replay.difference <= tolerance:
        meta = run.meta
        raise RuntimeError(
            f"the replay does not reproduce the stored episode ({_why(replay)}; tolerance {tolerance:g}). "
            f"The run was made by commit {meta.get('git_commit', '?')} on {meta.get('host', '?')} with numpy "
            f"{meta.get('numpy', '?')}; this is {platform.node()} with numpy {numpy.__version__}: other solver "
            "numerics, or round-off of another machine grown by the flow (then --tolerance)")
    base = replay_baseline(run, baseline_dir, case, last, tolerance) if baseline_dir is not None else None
    config = replay.config
    fig_dir = run.path / "figures"
    written = []
    if replay.snapshots:
        written.append(vorticity_figure(replay, config, fig_dir / f"vorticity_eval{index:05d}.png", base))
    written.append(shapes_figure(replay, config, fig_dir / f"shapes_eval{index:05d}.png", base))
    return written, replay.difference
