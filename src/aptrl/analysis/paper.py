"""The paper's two fin-ray claims side by side with run folders (``aptrl paper``).

The paper (section 4.1-4.2, and its conclusion) reports:

- maximum thrust: after 6e4 interactions the APT-trained SAC policy gives a total thrust of
  3.2682e4 against 1.7519e4 for the best sinusoid of its grid search (+86.6 %);
- maximum efficiency: GSLF finds a policy of 29.23 % efficiency against 29.84 % for the
  most efficient sinusoid.

A run's outcome is read from its test episodes (``episodes/eval_*.npz``), not from
``eval.csv``'s means, because the fin ray is tested from several fixed starts
(``eval.reset_options``) and only the start from rest is the one the sinusoidal baseline
is run from. Per run: the mean over its last ``last`` complete evaluations (no failed
episode) of the total thrust sum C_T and the episode efficiency eta, from rest and over
all starts. Per task: the mean and the spread (sample standard deviation and range) of
those over the runs (seeds), against the baseline's best sinusoids and the unactuated ray.

The paper's thrust is in its own units (N s); ours is the sum of thrust coefficients over
the episode, so thrust is compared as the gain over each one's best sinusoid.
"""

from __future__ import annotations

import json
import math
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from aptrl.analysis.finray import (
    Baseline,
    check_baseline,
    comparison_case,
    episode_files,
    eval_column,
    eval_stages,
    is_finray,
)
from aptrl.analysis.plotting import pyplot, save_figure
from aptrl.analysis.runs import Run, load_episodes, reward_stages

#: the paper's numbers (thrust in the paper's units, N s; efficiency as a fraction)
PAPER = {
    "thrust": {"rl": 3.2682e4, "sinusoid": 1.7519e4, "interactions": 60_000},
    "efficiency": {"rl": 0.2923, "sinusoid": 0.2984, "interactions": 60_000},
}


@dataclass
class Outcome:
    """One run's result: per evaluation and test start the total thrust and efficiency,
    and the means over its last complete evaluations."""

    run: Run
    task: str
    """``thrust`` or ``efficiency`` (:func:`comparison_case`)."""
    interactions: list[int]
    """Interactions at each complete evaluation, in order."""
    thrust: np.ndarray
    """Total thrust sum C_T, shape (evaluations, starts)."""
    efficiency: np.ndarray
    """Episode efficiency eta (the running value at the last step), shape (evaluations, starts)."""
    power: np.ndarray
    """Total power sum C_P, shape (evaluations, starts)."""
    starts: list[str]
    """A label of each test start (``rest``, ``periodic 1``, ...)."""
    last: int
    stages: list[str] = field(default_factory=list)
    """The reward stage in force at each evaluation (``eval.csv``; empty where unrecorded):
    the reward of :attr:`returns`."""
    returns: list[float] = field(default_factory=list)
    """The test return at each evaluation, the mean over the starts under the reward stage
    in force (``eval.csv``'s ``test_return``: the episode files keep the env's own reward;
    nan where unrecorded)."""
    used: list[int] = field(default_factory=list)
    """Interactions of the evaluations the means are over."""
    dropped: int = 0
    """Evaluations left out because a test episode failed (diverged) or was empty."""

    @property
    def rest(self) -> int | None:
        """Index of the test start from rest (the baseline's start), None if there is none."""
        return self.starts.index("rest") if "rest" in self.starts else None

    def values(self, quantity: str) -> np.ndarray:
        """``thrust`` or ``efficiency``, shape (evaluations, starts)."""
        return self.thrust if quantity == "thrust" else self.efficiency

    def mean(self, quantity: str, start: int | None | str = "rest") -> float:
        """Mean over the last evaluations of ``quantity`` (thrust or efficiency) from test start
        ``start`` (an index; ``"rest"``: the start from rest, nan if the run has none), or over
        all starts (None)."""
        tail = self.values(quantity)[-self.last:]
        if start == "rest":
            start = self.rest
            if start is None:
                return math.nan
        if tail.size == 0:
            return math.nan
        return float(tail.mean() if start is None else tail[:, int(start)].mean())

    def series(self, quantity: str) -> np.ndarray:
        """``quantity`` per evaluation from rest (nan where the run has no start from rest)."""
        values = self.values(quantity)
        return values[:, self.rest] if self.rest is not None else np.full(len(values), np.nan)

    @property
    def seed(self) -> int:
        return int(self.run.config.get("seed", 0))

    @property
    def variant(self) -> str:
        """The reward schedule the run trained with (``thrust``, ``gslf``, or an alternative
        such as ``efficiency_increment`` or ``gs:0,lf:plateau``) and any option beyond the
        paper's setup (:func:`options_of`), as ``"gslf; observation extended"``: seeds are
        pooled only within one, so an alternative never enters the paper's rows."""
        reward = str(self.run.config.get("reward") or (self.run.config.get("env_kwargs") or {}).get("reward", "thrust"))
        options = options_of(self.run.config)
        return f"{reward}; {', '.join(options)}" if options else reward

    @property
    def wall_time(self) -> float:
        return float(self.run.status.get("wall_time", math.nan))

    @property
    def scheduled(self) -> list[int]:
        """The interaction count each evaluation was due at: :attr:`interactions` rounded to
        the run's ``eval.every`` (unchanged for a run evaluated on a clock)."""
        every = int(self.run.config.get("eval", {}).get("every", 0) or 0)
        return [int(round(i / every)) * every for i in self.interactions] if every > 0 else list(self.interactions)

    @property
    def final_interactions(self) -> int:
        return int(self.run.status.get("interactions", self.interactions[-1] if self.interactions else 0))


def options_of(config: dict[str, Any]) -> list[str]:
    """The options of a fin-ray run's config that the paper's setup does not use (the
    efficiency options of ``docs/numerics/efficiency-study.md``), each as a short label:
    the extended observation, an action filter, a target entropy other than -1 per dimension
    or one that decays, a fixed temperature, an actor started from a policy, an actor warm-up."""
    from aptrl.agents.config import SACConfig

    paper = SACConfig()  # the paper's learner: its defaults are the setup the options depart from
    env = config.get("env_kwargs") or {}
    agent = config.get("agent") or {}
    out = []
    if env.get("observation", "paper") != "paper":
        out.append(f"observation {env['observation']}")
    if env.get("action_filter"):
        f = env["action_filter"]
        parts = [str(f.get("kind", "?"))] + [f"{k} {v}" for k, v in sorted(f.items()) if k != "kind"]
        out.append("action filter " + " ".join(parts))
    if not agent.get("autotune_alpha", paper.autotune_alpha):
        out.append(f"fixed alpha {agent.get('alpha')}")
    else:
        start = float(agent.get("target_entropy_per_dim", paper.target_entropy_per_dim))
        final = float(agent.get("target_entropy_final", start))
        decay = int(agent.get("target_entropy_decay_updates", paper.target_entropy_decay_updates) or 0)
        if decay > 0 and final != start:
            out.append(f"target entropy {start:g} to {final:g} per dim over {decay} updates")
        elif start != paper.target_entropy_per_dim:
            out.append(f"target entropy {start:g} per dim")
    if agent.get("init_actor"):
        out.append(f"actor from {Path(str(agent['init_actor'])).name}")
    if int(agent.get("actor_warmup_updates", paper.actor_warmup_updates) or 0) > 0:
        out.append(f"actor warm-up {int(agent['actor_warmup_updates'])} updates")
    return out


def _start_label(options: dict[str, Any], env_kwargs: dict[str, Any]) -> str:
    """``rest`` or ``periodic C`` (after C unactuated cycles): the reset options over the
    env's own arguments over FinRay-v0's defaults (``start``, ``periodic_cycles``)."""
    import inspect

    from aptrl.envs.finray import FinRayEnv

    defaults = {k: p.default for k, p in inspect.signature(FinRayEnv).parameters.items()
                if k in ("start", "periodic_cycles")}
    merged = {**defaults, **env_kwargs, **options}
    if merged["start"] == "rest":
        return "rest"
    return f"periodic {float(merged['periodic_cycles']):g}"


def outcome(run: Run, last: int = 3) -> Outcome:
    """The run's total thrust and efficiency per complete evaluation and test start."""
    if not is_finray(run):
        raise ValueError(f"{run.path} is not a fin-ray run (its evaluations have no thrust and power)")
    if last < 1:
        raise ValueError(f"last must be >= 1 evaluation, got {last}")
    indices, inter, thrust, eta, power, labels, dropped = [], [], [], [], [], None, 0
    env_kwargs = dict(run.config.get("env_kwargs", {}))
    for index, path in episode_files(run).items():
        episodes = load_episodes(path)
        if any(ep["failed"] or not len(ep["rewards"]) for ep in episodes):
            dropped += 1
            continue
        these = [_start_label(ep.get("options", {}), env_kwargs) for ep in episodes]
        if labels is None:
            labels = these
        elif these != labels:
            raise ValueError(f"{path}: its test starts {these} differ from the run's first {labels}")
        with np.load(path, allow_pickle=False) as f:
            inter.append(int(f["meta_interactions"]))
        thrust.append([float(ep["physics"]["thrust"].sum()) for ep in episodes])
        eta.append([float(ep["physics"]["efficiency"][-1]) for ep in episodes])
        power.append([float(ep["physics"]["power"].sum()) for ep in episodes])
        indices.append(index)
    if not inter:
        raise ValueError(f"{run.path} has no complete test evaluation (episodes/eval_*.npz)")
    order = np.argsort(inter, kind="stable")
    kept, in_force = np.asarray(indices)[order], eval_stages(run)
    out = Outcome(run, comparison_case(run), [inter[i] for i in order], np.asarray(thrust)[order],
                  np.asarray(eta)[order], np.asarray(power)[order], labels or [], last,
                  stages=[in_force.get(int(i), "") for i in kept],
                  returns=[float(r) for r in eval_column(run, "test_return", kept)], dropped=dropped)
    out.used = out.interactions[-last:]
    return out


def _cpu(run: Run) -> str:
    """The CPU a run recorded (``config.json``; runs before aptrl recorded it name the host)."""
    cpu = run.meta.get("cpu")
    return str(cpu) if cpu else f"host {run.meta.get('host', '?')}, CPU not recorded"


def _spread(values: Sequence[float]) -> dict[str, float]:
    v = np.asarray([x for x in values if math.isfinite(x)], dtype=float)
    if v.size == 0:
        return {"mean": math.nan, "sd": math.nan, "min": math.nan, "max": math.nan, "n": 0}
    return {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if v.size > 1 else 0.0,
            "min": float(v.min()), "max": float(v.max()), "n": int(v.size)}


#: the reward schedules the paper ran, one per task; the others are our alternatives
PAPER_VARIANTS = ("thrust", "gslf")


def groups(outcomes: Sequence[Outcome]) -> list[tuple[str, str, list[Outcome]]]:
    """``(task, variant, outcomes)`` per task and reward schedule: thrust first, then the
    paper's GSLF, then the alternatives by name."""
    keys = sorted({(o.task, o.variant) for o in outcomes},
                  key=lambda k: (k[0] != "thrust", k[1] not in PAPER_VARIANTS, k[1]))
    return [(task, variant, [o for o in outcomes if (o.task, o.variant) == (task, variant)])
            for task, variant in keys]


def variant_label(task: str, variant: str) -> str:
    """How a table row or a panel names a task and its reward schedule."""
    if task == "thrust":
        return "max thrust" if variant == "thrust" else f"max thrust, reward {variant}"
    return "max efficiency (GSLF)" if variant == "gslf" else f"max efficiency, reward {variant}"


def task_rows(outcomes: Sequence[Outcome], baseline: Baseline) -> list[dict[str, Any]]:
    """One row per task and reward schedule (:func:`groups`): the seeds' means and spreads
    against the best sinusoid, unactuated ray and, for the paper's own schedules, the paper.
    Thrust rows compare total thrust (gain over the best-thrust sinusoid), efficiency rows
    the efficiency (against the most efficient one)."""
    rows = []
    for task, variant, group in groups(outcomes):
        for o in group:
            check_baseline(o.run, baseline)
        best, still = baseline.cases[task], baseline.cases["unactuated"]
        key = "total_thrust" if task == "thrust" else "efficiency"
        quantity = "thrust" if task == "thrust" else "efficiency"
        rest = _spread([o.mean(quantity) for o in group])
        every = _spread([o.mean(quantity, None) for o in group])
        row: dict[str, Any] = {
            "task": task,
            "variant": variant,
            "runs": [str(o.run.path) for o in group],
            "seeds": [o.seed for o in group],
            "rest": rest,
            "all_starts": every,
            "sinusoid": float(best[key]),
            "sinusoid_case": {"epsilon0": best["epsilon0"], "phi_deg": best["phi_deg"]},
            "sinusoid_efficiency": float(best["efficiency"]),
            "unactuated": float(still[key]),
            "interactions": [o.final_interactions for o in group],
            "wall_time": [o.wall_time for o in group],
            "cpu": sorted({_cpu(o.run) for o in group}),
            "paper": PAPER[task] if variant in PAPER_VARIANTS else None,
            "per_run": [
                {"seed": o.seed, "run": str(o.run.path), "starts": o.starts, "evaluations": o.used,
                 "thrust": [float(x) for x in o.thrust[-o.last:].mean(axis=0)],
                 "efficiency": [float(x) for x in o.efficiency[-o.last:].mean(axis=0)],
                 "interactions": o.final_interactions, "wall_time": o.wall_time, "cpu": _cpu(o.run),
                 "dropped_evaluations": o.dropped}
                for o in group
            ],
        }
        if task == "thrust":
            row["gain"] = _spread([o.mean("thrust") / row["sinusoid"] - 1 for o in group])
            row["efficiency_at_thrust"] = _spread([o.mean("efficiency") for o in group])
            row["paper_gain"] = PAPER["thrust"]["rl"] / PAPER["thrust"]["sinusoid"] - 1
        else:
            row["thrust_at_efficiency"] = _spread([o.mean("thrust") for o in group])
            row["sinusoid_thrust"] = float(best["total_thrust"])
            row["unactuated_thrust"] = float(still["total_thrust"])
        rows.append(row)
    return rows


def _pm(s: dict[str, float], fmt: str, scale: float = 1.0) -> str:
    if not s["n"]:
        return "-"
    text = f"{s['mean'] * scale:{fmt}}"
    if s["n"] > 1:
        text += f" +- {s['sd'] * scale:{fmt}} [{s['min'] * scale:{fmt}}, {s['max'] * scale:{fmt}}]"
    return text + f" (n={s['n']})"


def _hours(seconds: float) -> str:
    return f"{seconds / 3600:.1f} h" if math.isfinite(seconds) else "?"


def _where(row: dict[str, Any]) -> str:
    """Wall time and machine of a task's runs: once for all when they ran on one CPU (the
    mean time), else per seed, since runs on different machines differ in speed."""
    runs = row["per_run"]
    if len({pr["cpu"] for pr in runs}) == 1 and all(math.isfinite(pr["wall_time"]) for pr in runs):
        ok = [pr["wall_time"] for pr in runs if math.isfinite(pr["wall_time"])]
        each = _hours(float(np.mean(ok))) if ok else "?"
        return f"{each}{' each' if len(runs) > 1 else ''}, {runs[0]['cpu']}"
    return "; ".join(f"seed {pr['seed']}: {_hours(pr['wall_time'])}, {pr['cpu']}" for pr in runs)


def markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The side-by-side table (mean +- sample sd [min, max] over seeds), then one line per run."""
    head = ("| task | paper RL | paper best sinusoid | our RL (mean +- sd [min, max] over seeds) "
            "| our best sinusoid | unactuated | interactions | wall time, machine |\n|---|---|---|---|---|---|---|---|")
    lines = [head]
    for r in rows:
        inter = sorted(set(r["interactions"]))
        where = _where(r)
        p = r["paper"]
        name = variant_label(r["task"], r["variant"])
        if r["task"] == "thrust":
            paper = (f"{p['rl']:.4g} N s (+{r['paper_gain'] * 100:.1f} %) | {p['sinusoid']:.4g} N s" if p
                     else "- | -")
            lines.append(
                f"| {name}: total thrust | {paper} "
                f"| sum C_T {_pm(r['rest'], '.1f')}; gain {_pm(r['gain'], '+.1f', 100)} % "
                f"| sum C_T {r['sinusoid']:.1f} | {r['unactuated']:.1f} | {', '.join(map(str, inter))} | {where} |")
            lines.append(
                f"| {name}: efficiency at that thrust | - | - | {_pm(r['efficiency_at_thrust'], '.1f', 100)} % "
                f"| {r['sinusoid_efficiency'] * 100:.1f} % | - | | |")
        else:
            paper = f"{p['rl'] * 100:.2f} % | {p['sinusoid'] * 100:.2f} %" if p else "- | -"
            lines.append(
                f"| {name}: efficiency | {paper} "
                f"| {_pm(r['rest'], '.1f', 100)} %; at sum C_T {_pm(r['thrust_at_efficiency'], '.1f')} "
                f"| {r['sinusoid'] * 100:.1f} % at sum C_T {r['sinusoid_thrust']:.1f} "
                f"| {r['unactuated'] * 100:.1f} % at sum C_T {r['unactuated_thrust']:.1f} "
                f"| {', '.join(map(str, inter))} | {where} |")
    lines.append("")
    lines.append("| task | seed | test start | sum C_T | efficiency | evaluations (interactions) | left out (failed) |")
    lines.append("|---|---|---|---|---|---|---|")
    for r in rows:
        for pr in r["per_run"]:
            for k, start in enumerate(pr["starts"]):
                task = r["task"] if r["variant"] in PAPER_VARIANTS else f"{r['task']}, {r['variant']}"
                lines.append(f"| {task} | {pr['seed']} | {start} | {pr['thrust'][k]:.1f} "
                             f"| {pr['efficiency'][k] * 100:.1f} % | {', '.join(map(str, pr['evaluations']))} "
                             f"| {pr['dropped_evaluations']} |")
    return "\n".join(lines) + "\n"


def evaluation_table(outcomes: Sequence[Outcome]) -> str:
    """Per task and reward schedule (:func:`groups`), one Markdown table of the runs' every
    evaluation: columns are the scheduled interaction counts (:attr:`Outcome.scheduled`),
    rows per seed the mean over the test starts of sum C_T, sum C_P, the efficiency (the mean
    of each start's eta) and the test return under the reward stage in force, with that
    stage where the run has more than one. These are ``eval.csv``'s ``test_*`` means, with
    failed evaluations left out, so a learning curve in the README is a command's output,
    not arithmetic."""
    parts = []
    for task, variant, group in groups(outcomes):
        grid = sorted({i for o in group for i in o.scheduled})
        parts.append(f"{variant_label(task, variant)}: per evaluation, mean over the test starts")
        parts.append("")
        parts.append("| interactions | " + " | ".join(f"{i:,}" for i in grid) + " |")
        parts.append("|---|" + "---|" * len(grid))
        for o in sorted(group, key=lambda o: o.seed):
            rows: list[tuple[str, Sequence[Any], str]] = [
                ("sum C_T", o.thrust.mean(axis=1), ".1f"), ("sum C_P", o.power.mean(axis=1), ".1f"),
                ("efficiency (%)", 100 * o.efficiency.mean(axis=1), ".1f"), ("test return", o.returns, ".1f")]
            if len(set(o.stages) - {""}) > 1:
                rows.insert(0, ("reward stage", o.stages, "s"))
            at = {i: k for k, i in enumerate(o.scheduled)}
            for name, values, fmt in rows:
                cells = [format(values[at[i]], fmt) if i in at else "-" for i in grid]
                parts.append(f"| seed {o.seed}: {name} | " + " | ".join(cells) + " |")
        parts.append("")
    return "\n".join(parts)


def _mean_series(group: Sequence[Outcome], quantity: str) -> tuple[list[int], list[float]]:
    """The seeds' mean of ``quantity`` from rest at the evaluations every seed has, matched by
    their scheduled interaction counts (:attr:`Outcome.scheduled`: an evaluation due at 54,000
    runs at 54,000-54,004, depending on when the workers' transitions arrive)."""
    grid = sorted({i for o in group for i in o.scheduled})
    common = [i for i in grid if all(i in o.scheduled for o in group)]
    return common, [float(np.mean([o.series(quantity)[o.scheduled.index(i)] for o in group])) for i in common]


def learning_figure(outcomes: Sequence[Outcome], baseline: Baseline, out: Path) -> Path:
    """Per task and reward schedule (:func:`groups`), the test total thrust (thrust task) or
    efficiency (GSLF and its alternatives) from rest against interactions, one line per seed
    and their mean, with the best sinusoid and the unactuated ray; stage switches are marked,
    and an alternative's panel shows the paper's GSLF (mean of its seeds) for reference."""
    plt = pyplot()
    panels = groups(outcomes)
    if not panels:
        raise ValueError("no fin-ray outcome to draw")
    cols = min(3, len(panels))
    nrows = -(-len(panels) // cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(6.0 * cols, 4.0 * nrows), squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    reference = {task: group for task, variant, group in panels if variant in PAPER_VARIANTS}
    for ax, (task, variant, group) in zip(axes.flat, panels):
        quantity, key = ("thrust", "total_thrust") if task == "thrust" else ("efficiency", "efficiency")
        scale = 1.0 if task == "thrust" else 100.0
        for o in group:
            line, = ax.plot(o.interactions, o.series(quantity) * scale, lw=0.9, alpha=0.6, marker="o", ms=3,
                            label=f"seed {o.seed}")
            values = o.values(quantity)
            for start in range(len(o.starts)):
                if start != o.rest:
                    ax.plot(o.interactions, values[:, start] * scale, lw=0.5, alpha=0.3, ls=":",
                            color=line.get_color())
            for name, start in reward_stages(o.run)[1:]:  # each seed's own switch (plateau stages differ)
                ax.axvline(start, color=line.get_color(), lw=0.8, ls="-.")
                ax.annotate(f" {name}", (start, 1.0), xycoords=("data", "axes fraction"), va="top", fontsize=7,
                            color=line.get_color())
        if len(group) > 1:
            common, mean = _mean_series(group, quantity)
            if common:
                ax.plot(common, np.asarray(mean) * scale, color="k", lw=2, label=f"mean of {len(group)} seeds")
        if variant not in PAPER_VARIANTS and task in reference:
            common, mean = _mean_series(reference[task], quantity)
            if common:
                ax.plot(common, np.asarray(mean) * scale, color="0.3", lw=1.5, ls="-.",
                        label=f"{variant_label(task, reference[task][0].variant)}, "
                              f"{len(reference[task])} seed(s)")
        ax.axhline(float(baseline.cases[task][key]) * scale, color="tab:red", ls="--", lw=1.2,
                   label=f"best {task} sinusoid")
        ax.axhline(float(baseline.cases["unactuated"][key]) * scale, color="0.5", ls="--", lw=1.0, label="unactuated")
        ax.set_xlabel("interactions")
        ax.set_ylabel("total thrust sum C_T (test, from rest)" if task == "thrust"
                      else "efficiency % (test, from rest)")
        ax.set_title(f"{variant_label(task, variant)}: {group[0].run.label}, {len(group)} seed(s)", fontsize=10)
        ax.legend(fontsize=7)
    cpus = sorted({_cpu(o.run) for o in outcomes})
    title = f"fin ray at the paper's budget; dotted: periodic test starts. {'; '.join(cpus)}"
    # one line per figure width (about 16 characters an inch at 8 pt): the CPUs of several runs
    fig.suptitle(textwrap.fill(title, width=int(16 * fig.get_figwidth())), fontsize=8)
    return save_figure(fig, out)


def paper_table(paths: Sequence[str | Path], baseline_dir: str | Path, last: int = 3,
                out: Path | None = None) -> tuple[str, list[dict[str, Any]], Path | None]:
    """Markdown table and rows for the runs at ``paths``; with ``out`` (a folder) also
    ``paper_table.md``, ``paper_table.json``, ``paper_evaluations.md`` (every evaluation of
    every run, :func:`evaluation_table`) and ``paper_learning.png`` there."""
    from aptrl.analysis.finray import read_baseline
    from aptrl.analysis.runs import load_run

    baseline = read_baseline(baseline_dir)
    outcomes = [outcome(load_run(p), last) for p in paths]
    rows = task_rows(outcomes, baseline)
    text = markdown(rows)
    figure = None
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "paper_table.md").write_text(text)
        (out / "paper_table.json").write_text(json.dumps(rows, indent=2) + "\n")
        (out / "paper_evaluations.md").write_text(evaluation_table(outcomes))
        try:
            figure = learning_figure(outcomes, baseline, out / "paper_learning.png")
        except RuntimeError:  # no matplotlib: the table still stands
            figure = None
    return text, rows, figure
