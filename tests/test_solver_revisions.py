"""Run folders record the solvers' revisions, and a run made by an earlier one is resumed,
forked and replayed with the numerics it had (FSI revision 4: fractional sub-steps)."""

from pathlib import Path

from aptrl.analysis.replay import make_env
from aptrl.analysis.runs import Run
from aptrl.envs.spec import recorded_kwargs
from aptrl.provenance import provenance
from aptrl.solvers import revisions
from aptrl.solvers.fsi import REVISION
from aptrl.training.trainer import continued_values

COARSE = {"cells_per_length": 16, "n_elements": 16}


def test_the_revision_is_recorded_with_every_result():
    assert REVISION == revisions.FSI == 4
    assert provenance()["solver_revisions"] == {"fsi": 4}


def test_a_fin_ray_run_before_revision_4_keeps_the_whole_split():
    old = recorded_kwargs("aptrl/FinRay-v0", {"cycles": 1.0}, None)  # no record: made before revisions were
    assert old == {"cycles": 1.0, "solver": {"substep_split": "whole"}}
    assert recorded_kwargs("aptrl/FinRay-v0", {"solver": COARSE}, {"fsi": 3})["solver"] == {
        **COARSE, "substep_split": "whole"}
    explicit = {"solver": {"substep_split": "fractional"}}
    assert recorded_kwargs("aptrl/FinRay-v0", explicit, None) == explicit  # the run's own choice wins
    assert recorded_kwargs("aptrl/FinRay-v0", {"cycles": 1.0}, {"fsi": 4}) == {"cycles": 1.0}
    assert recorded_kwargs("aptrl/KS-v0", {"nu": 1.0}, None) == {"nu": 1.0}


def test_resume_and_fork_carry_the_recorded_numerics():
    saved = {"env": "aptrl/FinRay-v0", "env_kwargs": {}, "interactions": 100, "reward": "thrust"}
    assert continued_values(saved, "out")["env_kwargs"] == {"solver": {"substep_split": "whole"}}
    assert continued_values(saved, "out", revisions={"fsi": 4})["env_kwargs"] == {}
    assert saved["env_kwargs"] == {}  # the saved config is not changed in place


def test_replay_rebuilds_the_environment_a_run_had(tmp_path: Path):
    config = {"env": "aptrl/FinRay-v0", "env_kwargs": {"cycles": 0.05, "steps_per_control": 10, "solver": COARSE}}
    old = make_env(Run(tmp_path, {"config": config}))
    assert old.config.substep_split == "whole" and old.config.cells_per_length == 16
    new = make_env(Run(tmp_path, {"config": config, "solver_revisions": {"fsi": 4}}))
    assert new.config.substep_split == "fractional"
