"""The paper's fin-ray figures from a real (tiny) GSLF run folder and baseline folder, and
the deterministic replay of a stored test episode."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from aptrl.analysis import finray as fa
from aptrl.analysis.replay import replay_figures, replay_run
from aptrl.analysis.runs import load_episodes, load_run
from aptrl.baselines.sinusoid import grid_search
from aptrl.config import from_dict
from aptrl.training.config import TrainConfig
from aptrl.training.trainer import Trainer

FAST = {"cycles": 0.02, "steps_per_control": 5, "solver": {"cells_per_length": 16, "n_elements": 16}}


@pytest.fixture(scope="module")
def finray_run(tmp_path_factory):
    """ST on FinRay-v0 with GSLF (r_GS, then r_LF from 24 interactions), 4-step episodes,
    an evaluation every 8 interactions on two test starts (rest and a periodic flow)."""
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
            # every evaluation, even on a busy machine; a second test start: the flow after 0.01 cycles
            "eval": {"every": 8, "episodes": 2, "wait": True,
                     "reset_options": ({}, {"start": "periodic", "periodic_cycles": 0.01})},
        },
    )
    Trainer(cfg).run()
    return out


@pytest.fixture(scope="module")
def baseline_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("baseline")
    grid_search(out, FAST, epsilon0=(0.001, 0.003), phi_deg=(0.0, 90.0, 270.0), progress=False)
    return out


def test_baseline_best_cases_with_their_series(baseline_dir, tmp_path):
    best = fa.read_baseline(baseline_dir)
    assert set(best.cases) == {"thrust", "efficiency", "unactuated"} and best.env_kwargs == FAST
    for key, entry in best.cases.items():
        s = best.case(key)["series"]
        assert len(s["thrust"]) == 4 and np.isclose(s["thrust"].sum(), entry["total_thrust"])
    thrust, eff = best.case("thrust"), best.case("efficiency")
    assert (thrust["epsilon0"], thrust["phi_deg"]) != (eff["epsilon0"], eff["phi_deg"])  # the test tells them apart
    with pytest.raises(FileNotFoundError, match="not a baseline folder"):
        fa.read_baseline(baseline_dir / "cases")
    bare = tmp_path / "bare"
    shutil.copytree(baseline_dir, bare, ignore=shutil.ignore_patterns("trajectories"))
    with pytest.raises(FileNotFoundError, match="has no trajectory"):
        fa.read_baseline(bare).case("efficiency")



def _eval_csv(path):
    """eval.csv's columns, read here without the package's reader: numbers, and the stage names."""
    with (path / "eval.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([r[k] for r in rows]) if k == "stage" else np.array([float(r[k]) for r in rows])
            for k in rows[0]}


def test_finray_report_figures(finray_run, baseline_dir, tmp_path, figures_of):
    from aptrl.cli import main

    copy = tmp_path / "copied"  # the figures come from the folder alone
    shutil.copytree(finray_run, copy)
    code = []
    figs = figures_of(lambda: code.append(main(["report", str(copy), "--baseline", str(baseline_dir)])))
    assert code == [0]
    names = ("learning_curve", "telemetry", "rewards", "control", "trajectories")
    assert set(figs) == {copy / "figures" / f"{name}.png" for name in names}
    run = load_run(copy)
    assert fa.is_finray(run) and fa.comparison_case(run) == "efficiency"
    stages = fa.eval_stages(run)
    assert stages[min(stages)] == "gs" and stages[max(stages)] == "lf"
    ev = _eval_csv(copy)
    assert np.all(ev["test_failed"] == 0) and np.all(np.diff(ev["interactions"]) > 0)

    # the learning curve: eval.csv's test_return, the switch to r_LF at 24 interactions marked
    curve = figs[copy / "figures" / "learning_curve.png"].axes[0]
    (line,) = [line for line in curve.get_lines() if line.get_linestyle() != "--"]
    assert np.array_equal(line.get_xdata(), ev["interactions"]) and np.array_equal(line.get_ydata(), ev["test_return"])
    assert [m.get_xdata()[0] for m in curve.get_lines() if m.get_linestyle() == "--"] == [24]

    # figure 12a: r_GS and r_LF min-max normalised over the run, solid where trained on; eta beside
    rewards = figs[copy / "figures" / "rewards.png"]
    normalised = {}
    for name in ("gs", "lf"):
        y = ev[f"test_return_{name}"]
        normalised[name] = (y - y.min()) / (y.max() - y.min())
    series = [line for line in rewards.axes[0].get_lines() if len(line.get_xdata()) == len(ev["interactions"])]
    dashed = [line for line in series if line.get_linestyle() == "--"]
    assert len(dashed) == 2
    switch = [line for line in rewards.axes[0].get_lines() if len(line.get_xdata()) == 2]  # axvline
    assert [line.get_xdata()[0] for line in switch] == [24]
    for line, name in zip(dashed, ("gs", "lf"), strict=True):
        assert np.allclose(line.get_ydata(), normalised[name])
    solid = [line for line in series if line.get_linestyle() == "-"]
    assert len(solid) == 2
    for line, name in zip(solid, ("gs", "lf"), strict=True):
        trained = ev["stage"] == name
        assert np.allclose(line.get_ydata(), np.where(trained, normalised[name], np.nan), equal_nan=True)
    (eta,) = rewards.axes[1].get_lines()
    assert np.array_equal(eta.get_xdata(), ev["interactions"]) and np.allclose(eta.get_ydata(),
                                                                                ev["test_efficiency_final"])

    # figure 12c: the principal components' weights on a log axis, as the paper's
    assert figs[copy / "figures" / "trajectories.png"].axes[0].get_yscale() == "log"

    # the control figure: the stored episode against the most efficient sinusoid and the unactuated ray
    best = fa.read_baseline(baseline_dir)
    fig = figs[copy / "figures" / "control.png"]
    ep, _ = fa.pick_episode(run)
    lines = {str(line.get_label()): line for line in fig.axes[1].get_lines()}
    eff = best.case("efficiency")
    assert np.allclose(lines["RL"].get_ydata(), ep["physics"]["thrust"])
    assert np.allclose(lines[f"best efficiency sinusoid (eps0 {eff['epsilon0']:.4f}, phi {eff['phi_deg']:.0f})"]
                       .get_ydata(), eff["series"]["thrust"])
    assert np.allclose(lines["unactuated"].get_ydata(), best.case("unactuated")["series"]["thrust"])
    assert np.allclose(fig.axes[0].get_lines()[1].get_ydata(), ep["physics"]["epsilon"])

    # a baseline of another setup is refused, naming what differs
    other = tmp_path / "other_baseline"
    shutil.copytree(baseline_dir, other)
    meta = json.loads((other / "config.json").read_text())
    meta["config"]["env_kwargs"] = {**FAST, "cycles": 0.04}
    (other / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="differing: cycles"):
        fa.control_figure(run, tmp_path / "c.png", fa.read_baseline(other))
    assert main(["report", str(copy), "--baseline", str(other)]) == 2


def test_half_written_episode_files_are_ignored(finray_run, tmp_path):
    copy = tmp_path / "live"
    shutil.copytree(finray_run, copy)
    last = max(fa.episode_files(load_run(copy)))
    (copy / "episodes" / f"eval_{last + 1:05d}.npz.tmp.npz").write_bytes(b"partial")
    run = load_run(copy)
    assert max(fa.episode_files(run)) == last and fa.pick_episode(run)[1] == last


def test_failed_evaluations_are_left_out_of_the_stage_figures(finray_run, tmp_path, figure_of):
    copy = tmp_path / "failed"
    shutil.copytree(finray_run, copy)
    text = (copy / "eval.csv").read_text().splitlines()
    header = text[0].split(",")
    col = header.index("test_failed")
    row = text[1].split(",")
    row[col] = "1"
    (copy / "eval.csv").write_text("\n".join([text[0], ",".join(row), *text[2:]]) + "\n")
    run = load_run(copy)
    fig = figure_of(lambda: fa.reward_figure(run, tmp_path / "r.png"))
    eta_line = next(line for line in fig.axes[1].get_lines() if str(line.get_label()).startswith("eta"))
    assert np.isnan(eta_line.get_ydata()[0]) and np.all(np.isfinite(eta_line.get_ydata()[1:]))
    assert any(str(line.get_label()) == "test episode diverged" for line in fig.axes[0].get_lines())


def test_trajectories_and_their_principal_components(finray_run):
    run = load_run(finray_run)
    x, index, eta = fa.trajectory_matrix(run)
    assert x.shape == (len(index), 4 * 112 + 4 * 1) and len(index) >= 3
    assert list(index) == sorted(int(i) for i in run.evals["eval_index"])
    assert np.all(np.isfinite(eta))
    weights, proj = fa.principal_components(x)
    # k trajectories span k - 1 directions; the weights are fractions, largest first
    assert len(weights) == len(index) - 1 and proj.shape == (len(index), len(index) - 1)
    assert np.isclose(weights.sum(), 1.0) and np.all(np.diff(weights) <= 1e-12)
    # a rotation: the projection keeps the distances between trajectories
    x64 = x.astype(np.float64)
    assert np.isclose(np.linalg.norm(proj[0] - proj[1]), np.linalg.norm(x64[0] - x64[1]))
    with pytest.raises(ValueError, match="at least two"):
        fa.principal_components(x[:1])
    with pytest.raises(ValueError, match="all the same"):
        fa.principal_components(np.stack([x[0], x[0]]))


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


def test_replay_reproduces_the_stored_episode(finray_run, baseline_dir, tmp_path, figures_of):
    from aptrl.analysis.replay import replay_baseline

    copy = tmp_path / "replayed"  # figures go into the copy, not the shared fixture
    shutil.copytree(finray_run, copy)
    run = load_run(copy)
    replay, ep, index = replay_run(run, snapshot_steps=(2, 4), last=3)
    assert replay.difference < 1e-9 and not replay.failed  # deterministic: the same thrust and power
    assert index == max(fa.episode_files(run)) and sorted(replay.snapshots) == [2, 4]
    assert sorted(replay.shapes) == [2, 3, 4]
    assert np.allclose(replay.thrust, ep["physics"]["thrust"])
    assert ep["options"] == {} and load_episodes(fa.episode_files(run)[index])[1]["options"] == {
        "start": "periodic", "periodic_cycles": 0.01}
    # the second start is replayed from its own flow
    periodic, ep1, _ = replay_run(run, episode=1, snapshot_steps=(4,), last=3)
    assert periodic.difference < 1e-9 and np.allclose(periodic.thrust, ep1["physics"]["thrust"])
    assert not np.allclose(ep1["physics"]["thrust"], ep["physics"]["thrust"])

    base = replay_baseline(run, baseline_dir, last=3)  # the best efficiency sinusoid, as stored
    eff = fa.read_baseline(baseline_dir).case("efficiency")
    assert base.difference < 1e-9 and np.allclose(base.power, eff["series"]["power"])
    assert sorted(base.snapshots) == [4] and sorted(base.shapes) == [2, 3, 4]

    written = []
    figs = figures_of(lambda: written.extend(
        replay_figures(copy, baseline_dir=baseline_dir, snapshot_steps=(2, 4), last=3)[0]))
    names = sorted(p.name for p in written)
    assert names == [f"shapes_eval{index:05d}.png", f"vorticity_eval{index:05d}.png"] and set(written) == set(figs)
    # figures 6 and 10: the replayed flow at steps 2 and 4, the sinusoid's at its last step, one colour range
    config = replay.config
    (x0, y0), length = config.motion.root, config.length
    vorticity = figs[copy / "figures" / f"vorticity_eval{index:05d}.png"]
    panels = [(replay, 2), (replay, 4), (base, 4)]
    drawn = [ax for ax in vorticity.axes if ax.get_label() != "<colorbar>" and ax.collections]
    assert len(drawn) == len(panels)
    for ax, (r, step) in zip(drawn, panels, strict=True):
        fields, ray = r.snapshots[step]
        assert ax.get_title() == f"{r.label}, control step {step}"
        assert np.allclose(np.ravel(ax.collections[0].get_array()), np.ravel(fields.vorticity.T))
        (outline,) = ax.get_lines()
        assert np.allclose(outline.get_xdata(), (ray[:, 0] - x0) / length)
        assert np.allclose(outline.get_ydata(), (ray[:, 1] - y0) / length)
    assert len({ax.collections[0].get_clim() for ax in drawn}) == 1
    # figures 7 and 11: the ray after each of the last three control steps, the sinusoid's beside it
    shapes = figs[copy / "figures" / f"shapes_eval{index:05d}.png"]
    for ax, r in zip(shapes.axes, (replay, base), strict=True):
        outlines = ax.get_lines()[::2]  # each step: the ray, then a dot at its root
        assert len(outlines) == 3
        for outline, step in zip(outlines, (2, 3, 4), strict=True):
            assert np.allclose(outline.get_ydata(), (r.shapes[step][:, 1] - y0) / length)


def test_replay_refuses_an_episode_it_does_not_reproduce(finray_run, tmp_path):
    """A run folder from another solver revision (here: doctored thrust) is not silently redrawn."""
    from aptrl.cli import main

    copy = tmp_path / "doctored"
    shutil.copytree(finray_run, copy)
    path = fa.episode_files(load_run(copy))[max(fa.episode_files(load_run(copy)))]
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    physics = arrays["ep0_physics"].copy()
    physics[2:] *= 1.01  # from control step 3 on
    arrays["ep0_physics"] = physics
    np.savez_compressed(path, **arrays)
    with pytest.raises(RuntimeError, match="does not reproduce.*from control step 3"):
        replay_figures(copy, snapshot_steps=(4,))
    assert replay_figures(copy, snapshot_steps=(4,), tolerance=0.1)[1] < 0.1  # a looser tolerance takes it
    assert main(["replay", str(copy), "--snapshots", "4"]) == 2
    assert main(["replay", str(finray_run), "--snapshots", "9"]) == 2  # outside the 4-step episode
    with pytest.raises(SystemExit) as bad:
        main(["replay", str(finray_run), "--tolerance", "-1"])
    assert bad.value.code == 2


def test_replay_names_a_stored_episode_that_diverged(finray_run, tmp_path):
    copy = tmp_path / "diverged"
    shutil.copytree(finray_run, copy)
    files = fa.episode_files(load_run(copy))
    path = files[max(files)]
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    for key in ("actions", "rewards", "physics"):
        arrays[f"ep0_{key}"] = arrays[f"ep0_{key}"][:2]
    arrays["ep0_obs"] = arrays["ep0_obs"][:3]
    arrays["ep0_failed"] = np.array("SimulationDiverged: cfl")
    np.savez_compressed(path, **arrays)
    with pytest.raises(ValueError, match=r"outside the episode's control steps 1..2 \(the stored episode diverged: "
                                         r"SimulationDiverged: cfl\)"):
        replay_figures(copy, snapshot_steps=(4,))
    # and the trajectory figures leave it out
    assert max(files) not in fa.trajectory_matrix(load_run(copy))[1]


def test_replay_rejects_runs_of_other_envs(tmp_path):
    out = tmp_path / "ks"
    out.mkdir()
    (out / "config.json").write_text(json.dumps({"config": {"env": "aptrl/Target-v0", "env_kwargs": {}}}))
    from aptrl.analysis.replay import make_env

    with pytest.raises(ValueError, match="needs a FinRay-v0 run"):
        make_env(load_run(out))


def test_vorticity_snapshot_of_a_simulation(tmp_path, figure_of):
    """``python -m aptrl.solvers.fsi.plotting`` (docs/finray_vorticity.png) draws through the same helper."""
    from dataclasses import replace

    from aptrl.solvers.fsi.plotting import plot_vorticity
    from aptrl.solvers.fsi.simulation import FinRayConfig, FinRaySimulation

    sim = FinRaySimulation(replace(FinRayConfig(), cells_per_length=16, n_elements=16))
    for _ in range(5):
        sim.step(0.001)
    fig = figure_of(lambda: plot_vorticity(sim, str(tmp_path / "w.png")))
    ax = fig.axes[0]
    fields, (x0, y0), length = sim.fields(), sim.config.motion.root, sim.config.length
    assert np.allclose(np.ravel(ax.collections[0].get_array()), np.ravel(fields.vorticity.T))
    assert np.allclose(ax.get_lines()[0].get_xdata(), (sim.ray.positions[:, 0] - x0) / length)
    assert np.allclose(ax.get_lines()[0].get_ydata(), (sim.ray.positions[:, 1] - y0) / length)
    assert ax.get_title().startswith(f"vorticity, t = {sim.time:.3f} s")
    assert fig.axes[1].get_ylabel() == "vorticity (1/s)"  # the colour bar


def test_sinusoid_offsets_at_the_numerical_steps():
    """Case.offset: epsilon0 sin(2 pi f t + phi) at the end of each numerical step of control step i."""
    import math

    from aptrl.baselines.sinusoid import Case
    from aptrl.envs.finray import FinRayEnv

    env = FinRayEnv(**FAST)
    c = Case(0.002, 45.0)
    omega, dt, n = 2 * math.pi * env.config.motion.frequency, env.config.dt, env.n
    assert np.allclose(c.offset(env, 0), [0.002 * math.sin(math.radians(45))])
    assert np.allclose(c.offset(env, 2), 0.002 * np.sin(omega * (n + np.arange(1, n + 1)) * dt + math.radians(45)))


def test_trajectory_figure_has_the_papers_tsne_map(finray_run, tmp_path, figure_of):
    run = load_run(finray_run)
    x, index, eta = fa.trajectory_matrix(run)
    xy = fa.tsne_embedding(x)
    assert xy.shape == (len(index), 2) and np.allclose(fa.tsne_embedding(x), xy)  # seeded: reproducible
    fig = figure_of(lambda: fa.trajectory_figure(run, tmp_path / "t.png", data=(x, index, eta)))
    top_pca, top_tsne, gs_panel, lf_panel, eta_panel = fig.axes[1], fig.axes[2], fig.axes[3], fig.axes[4], fig.axes[5]
    # PCA stays beside the t-SNE map
    _, proj = fa.principal_components(x)
    assert np.allclose(top_pca.collections[0].get_offsets(), proj[:, :2])
    # 12d: the map coloured by reward stage; 12e-g: by the order chosen, over contours of r_GS, r_LF, eta
    stages = fa.eval_stages(run)
    legend = [t.get_text() for t in top_tsne.get_legend().get_texts()]
    assert legend == list(dict.fromkeys(stages[int(i)] for i in index))
    for panel, name in ((gs_panel, "r_GS"), (lf_panel, "r_LF"), (eta_panel, "efficiency eta")):
        assert name in panel.get_title()
        dots = panel.collections[-1]
        assert np.allclose(dots.get_offsets(), xy) and np.array_equal(dots.get_array(), np.arange(len(index)))
    contours = dict(fa.tsne_contours(run, index, eta))
    gs = np.array([run.evals["test_return_gs"][list(run.evals["eval_index"]).index(i)] for i in index])
    assert np.allclose(contours["r_GS"], (gs - gs.min()) / (gs.max() - gs.min()))
    with pytest.raises(ValueError, match="at least three"):
        fa.tsne_embedding(x[:2])


def test_paper_table_from_run_folders(finray_run, baseline_dir, tmp_path, figures_of):
    """``aptrl paper``: per task, the last evaluations' total thrust and efficiency from rest
    (and over all test starts) against the baseline's best sinusoids."""
    from aptrl.analysis.paper import outcome, paper_table
    from aptrl.cli import main

    thrust_run = tmp_path / "thrust"  # the same episodes read as a thrust run: the other task's row
    shutil.copytree(finray_run, thrust_run)
    meta = json.loads((thrust_run / "config.json").read_text())
    meta["config"]["reward"] = "thrust"
    (thrust_run / "config.json").write_text(json.dumps(meta))

    drawn = []
    figs = figures_of(lambda: drawn.extend(
        paper_table([finray_run, thrust_run], baseline_dir, last=3, out=tmp_path / "table")))
    text, rows, figure = drawn
    assert [r["task"] for r in rows] == ["thrust", "efficiency"]
    files = fa.episode_files(load_run(finray_run))
    last3 = [load_episodes(files[i]) for i in sorted(files)[-3:]]
    rest_thrust = np.mean([eps[0]["physics"]["thrust"].sum() for eps in last3])
    periodic_eta = np.mean([eps[1]["physics"]["efficiency"][-1] for eps in last3])
    best = fa.read_baseline(baseline_dir)
    thrust_row, eff_row = rows
    assert thrust_row["rest"]["mean"] == pytest.approx(rest_thrust) and thrust_row["rest"]["n"] == 1
    assert thrust_row["gain"]["mean"] == pytest.approx(rest_thrust / best.cases["thrust"]["total_thrust"] - 1)
    assert thrust_row["sinusoid"] == best.cases["thrust"]["total_thrust"]
    assert eff_row["sinusoid"] == best.cases["efficiency"]["efficiency"]
    run0 = eff_row["per_run"][0]
    assert run0["starts"] == ["rest", "periodic 0.01"] and run0["dropped_evaluations"] == 0
    assert eff_row["per_run"][0]["efficiency"][1] == pytest.approx(periodic_eta)
    assert "| max thrust: total thrust | 3.268e+04 N s (+86.6 %)" in text and "29.84 %" in text
    assert (tmp_path / "table" / "paper_table.md").read_text() == text
    # the learning figure: per task, seed 0's total thrust (sum C_T) and final efficiency (%) from
    # rest per evaluation, from the episode files, against the best sinusoid and the unactuated ray
    thrust_ax, eff_ax = figs[tmp_path / "table" / "paper_learning.png"].axes
    every = [load_episodes(files[i])[0]["physics"] for i in sorted(files)]
    for ax, task, key, y, scale in ((thrust_ax, "thrust", "total_thrust", [p["thrust"].sum() for p in every], 1.0),
                                    (eff_ax, "efficiency", "efficiency", [p["efficiency"][-1] for p in every], 100.0)):
        lines = {str(line.get_label()): line for line in ax.get_lines()}
        assert np.allclose(lines["seed 0"].get_ydata(), np.array(y) * scale, rtol=1e-5)
        assert np.allclose(lines[f"best {task} sinusoid"].get_ydata(), best.cases[task][key] * scale)
        assert np.allclose(lines["unactuated"].get_ydata(), best.cases["unactuated"][key] * scale)
    assert json.loads((tmp_path / "table" / "paper_table.json").read_text())[0]["task"] == "thrust"
    assert figure == tmp_path / "table" / "paper_learning.png"
    assert main(["paper", str(finray_run), "--baseline", str(baseline_dir)]) == 0

    # every evaluation of every run, as eval.csv's means over the starts: sum C_T and sum C_P
    # from the episode files, the stage return and stage from eval.csv
    evaluations = (tmp_path / "table" / "paper_evaluations.md").read_text()
    gslf = outcome(load_run(finray_run), last=3)
    ev = gslf.run.evals
    assert gslf.thrust.mean(axis=1) == pytest.approx(ev["test_thrust_sum"], rel=1e-5)
    assert gslf.power.mean(axis=1) == pytest.approx(ev["test_power_sum"], rel=1e-5)
    assert gslf.returns == pytest.approx(list(ev["test_return"]))
    assert gslf.stages == [str(s) for s in ev["stage"]] and set(gslf.stages) == {"gs", "lf"}
    lines = evaluations.splitlines()
    assert lines.index("max thrust: per evaluation, mean over the test starts") < lines.index(
        "max efficiency (GSLF): per evaluation, mean over the test starts")
    header = next(line for line in lines if line.startswith("| interactions |"))
    assert header.count("|") == len(gslf.scheduled) + 2
    assert "| seed 0: reward stage | " + " | ".join(gslf.stages) + " |" in lines
    power_row = "| seed 0: sum C_P | " + " | ".join(f"{x:.1f}" for x in gslf.power.mean(axis=1)) + " |"
    assert lines.count(power_row) == 2  # the GSLF run and its copy read as a thrust run

    # an alternative reward schedule gets its own row and panel, after the paper's GSLF, whose
    # seeds it never joins; the paper's columns stay empty for it
    alt = tmp_path / "effinc"
    shutil.copytree(finray_run, alt)
    meta["config"]["reward"] = "efficiency_increment"
    (alt / "config.json").write_text(json.dumps(meta))
    text, rows, figure = paper_table([alt, finray_run, thrust_run], baseline_dir, last=3, out=tmp_path / "alt")
    assert [(r["task"], r["variant"], len(r["runs"])) for r in rows] == [
        ("thrust", "thrust", 1), ("efficiency", "gslf", 1), ("efficiency", "efficiency_increment", 1)]
    assert rows[2]["paper"] is None and rows[2]["rest"]["mean"] == pytest.approx(eff_row["rest"]["mean"])
    assert "| max efficiency, reward efficiency_increment: efficiency | - | - |" in text
    assert "| efficiency, efficiency_increment | " in text and figure is not None

    # seeds are averaged at the evaluations' scheduled counts, not their exact ones (an
    # evaluation due at 54,000 may run at 54,004)
    from aptrl.analysis.paper import _mean_series

    due = outcome(load_run(finray_run), last=3)
    late = outcome(load_run(thrust_run), last=3)
    late.interactions = [i + 3 for i in late.interactions]
    assert int(load_run(finray_run).config["eval"]["every"]) == 8
    assert late.scheduled == due.scheduled == [round(i / 8) * 8 for i in due.interactions]
    at, mean = _mean_series([due, late], "thrust")
    assert at == due.scheduled and mean == pytest.approx(list(due.series("thrust")))  # the same episodes

    # fewer complete evaluations than asked for: the mean is over those there are
    assert outcome(load_run(finray_run), last=100).used == outcome(load_run(finray_run), last=100).interactions
    # a folder of another env, or with no complete evaluation, is refused by name
    bare = tmp_path / "no_episodes"
    shutil.copytree(finray_run, bare)
    shutil.rmtree(bare / "episodes")
    (bare / "episodes").mkdir()
    with pytest.raises(ValueError, match="no complete test evaluation"):
        outcome(load_run(bare))
    assert main(["paper", str(bare), "--baseline", str(baseline_dir)]) == 2


def test_paper_table_names_each_seeds_machine_when_they_differ():
    """Seeds run on different CPUs get their own wall time and machine in the table; seeds on
    one CPU share the mean time ("each"); a run that recorded no CPU says so."""
    from aptrl.analysis.paper import _where

    one = {"per_run": [{"seed": 0, "wall_time": 7200.0, "cpu": "AMD EPYC"},
                       {"seed": 1, "wall_time": 8000.0, "cpu": "AMD EPYC"}]}
    assert _where(one) == "2.1 h each, AMD EPYC"
    assert _where({"per_run": one["per_run"][:1]}) == "2.0 h, AMD EPYC"
    two = {"per_run": [{"seed": 0, "wall_time": 7200.0, "cpu": "host vm, CPU not recorded"},
                       {"seed": 1, "wall_time": float("nan"), "cpu": "AMD EPYC"}]}
    assert _where(two) == "seed 0: 2.0 h, host vm, CPU not recorded; seed 1: ?, AMD EPYC"
    one["per_run"][1]["wall_time"] = float("nan")  # a time missing: each seed's own, not a mean
    assert _where(one) == "seed 0: 2.0 h, AMD EPYC; seed 1: ?, AMD EPYC"


def test_a_run_with_options_beyond_the_papers_setup_is_its_own_variant():
    """The paper's GSLF row pools only runs of its setup: the extended observation, an action
    filter, another or a decaying target entropy, a fixed temperature or an actor started from
    a policy each make a run a variant of its own, named by them."""
    from types import SimpleNamespace

    from aptrl.analysis.paper import PAPER_VARIANTS, Outcome, options_of

    paper = {"reward": "gslf", "env_kwargs": {}, "agent": {"autotune_alpha": True, "target_entropy_per_dim": -1.0,
                                                           "target_entropy_final": -1.0, "init_actor": ""}}
    assert options_of(paper) == []
    ext = {**paper, "env_kwargs": {"observation": "extended",
                                   "action_filter": {"kind": "lowpass", "beta": 0.1}},
           "agent": {**paper["agent"], "target_entropy_per_dim": -3.0,
                     "init_actor": "/x/benchmarks/results/finray_clone_actor_extended.pt", "actor_warmup_updates": 500}}
    assert options_of(ext) == ["observation extended", "action filter lowpass beta 0.1",
                               "target entropy -3 per dim", "actor from finray_clone_actor_extended.pt",
                               "actor warm-up 500 updates"]
    decaying = {**paper, "agent": {**paper["agent"], "target_entropy_final": -4.0, "target_entropy_decay_updates": 600}}
    assert options_of(decaying) == ["target entropy -1 to -4 per dim over 600 updates"]
    assert options_of({**paper, "agent": {"autotune_alpha": False, "alpha": 0.01}}) == ["fixed alpha 0.01"]

    def variant(config):  # Outcome.variant reads the loaded run's config only
        return Outcome.variant.fget(SimpleNamespace(run=SimpleNamespace(config=config)))

    assert variant(paper) == "gslf" and variant(paper) in PAPER_VARIANTS
    assert variant(ext) == ("gslf; observation extended, action filter lowpass beta 0.1, target entropy -3 per dim, "
                            "actor from finray_clone_actor_extended.pt, actor warm-up 500 updates")
    assert variant(ext) not in PAPER_VARIANTS


def test_a_baseline_serves_runs_that_differ_only_in_observation_action_filter_or_reward():
    """The sinusoid baseline prescribes the offset, so a run with the extended observation, an
    action filter or another reward is compared with it; a run on another grid is refused."""
    from types import SimpleNamespace

    from aptrl.analysis.finray import Baseline, check_baseline

    baseline = Baseline(Path("base"), {}, {"solver": {"cells_per_length": 32}}, "?")

    def run(env_kwargs):
        return SimpleNamespace(config={"env_kwargs": env_kwargs}, path=Path("run"))

    check_baseline(run({"solver": {"cells_per_length": 32}, "observation": "extended", "reward": "dinkelbach",
                        "action_filter": {"kind": "lowpass", "beta": 0.1}}), baseline)
    with pytest.raises(ValueError, match="differing: solver"):
        check_baseline(run({"solver": {"cells_per_length": 48}, "observation": "extended"}), baseline)
