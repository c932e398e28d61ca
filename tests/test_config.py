"""Typed configs: docstrings become CLI help, files and flags override defaults, bad values are named."""

from __future__ import annotations

import json

import pytest

from aptrl.config import ConfigError, field_docs, from_dict, load_file, to_dict
from aptrl.training.config import ScheduleConfig, TrainConfig, parse_utd


def test_every_field_has_a_docstring():
    from aptrl.agents import DDPGConfig, SACConfig, TD3Config
    from aptrl.training.config import EvalConfig

    for cls in (TrainConfig, ScheduleConfig, EvalConfig, SACConfig, TD3Config, DDPGConfig):
        docs = field_docs(cls)
        import dataclasses

        missing = [
            f.name for f in dataclasses.fields(cls) if not dataclasses.is_dataclass(f.type) and f.name not in docs
        ]
        missing = [m for m in missing if m not in ("schedule", "eval")]
        assert not missing, f"{cls.__name__} fields without docstring: {missing}"


def test_round_trip_through_dict_and_json():
    cfg = from_dict(TrainConfig, {"strategy": "spt", "workers": 3, "schedule": {"max_utd": "0:0.5,100:2"}})
    again = from_dict(TrainConfig, json.loads(json.dumps(to_dict(cfg))))
    assert again == cfg
    assert cfg.schedule.utd_pieces == ((0, 0.5), (100, 2.0))


def test_aliases_resolve():
    assert from_dict(TrainConfig, {"env": "ks"}).env == "aptrl/KS-v0"
    assert from_dict(TrainConfig, {"env": "finray"}).env == "aptrl/FinRay-v0"


@pytest.mark.parametrize(
    "data, needle",
    [
        ({"strategy": "fast"}, "strategy"),
        ({"workers": 0}, "workers"),
        ({"workers": "two"}, "workers"),
        ({"interactions": 1.5}, "interactions"),
        ({"strategy": "st", "workers": 4}, "workers"),
        ({"step_cost": -1.0}, "step_cost"),
        ({"algo": "ppo"}, "algo"),
        ({"schedule": {"max_utd": "abc"}}, "max_utd"),
        ({"schedule": {"max_utd": "5:1"}}, "max_utd"),
        ({"schedule": {"collect_steps": 0}}, "collect_steps"),
        ({"eval": {"episodes": 0}}, "eval.episodes"),
        ({"colour": "red"}, "colour"),
        ({"schedule": {"speed": 1}}, "schedule.speed"),
    ],
)
def test_bad_values_are_named(data, needle):
    with pytest.raises(ConfigError, match=needle.replace(".", r"\.")):
        from_dict(TrainConfig, data)


def test_parse_utd_forms():
    assert parse_utd("1") == ((0, 1.0),)
    assert parse_utd("inf") == ((0, float("inf")),)
    assert parse_utd("0:0.125,20000:12.5") == ((0, 0.125), (20000, 12.5))


@pytest.mark.parametrize("suffix", [".yaml", ".toml", ".json"])
def test_config_files(tmp_path, suffix):
    text = {
        ".yaml": "strategy: spt\nworkers: 2\nschedule:\n  collect_steps: 4\n",
        ".toml": 'strategy = "spt"\nworkers = 2\n[schedule]\ncollect_steps = 4\n',
        ".json": '{"strategy": "spt", "workers": 2, "schedule": {"collect_steps": 4}}',
    }[suffix]
    path = tmp_path / f"c{suffix}"
    path.write_text(text)
    cfg = from_dict(TrainConfig, load_file(path))
    assert (cfg.strategy, cfg.workers, cfg.schedule.collect_steps) == ("spt", 2, 4)


def test_bad_config_file(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_file(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("strategy: [unclosed\n")
    with pytest.raises(ConfigError, match="could not be parsed"):
        load_file(bad)
    (tmp_path / "c.ini").write_text("x=1")
    with pytest.raises(ConfigError, match="unknown format"):
        load_file(tmp_path / "c.ini")


def test_agent_overrides_are_validated():
    from aptrl.agents import config_class

    cfg = from_dict(config_class("sac"), {"hidden": "64,64", "lr_actor": "1e-3"}, prefix="agent.")
    assert cfg.hidden == (64, 64) and cfg.lr_actor == 1e-3
    with pytest.raises((ConfigError, ValueError), match="lr_actor"):
        from_dict(config_class("sac"), {"lr_actor": -1.0}, prefix="agent.")


def test_mapping_fields_take_a_json_file(tmp_path):
    """``--reward-constants calibration.json``: the file `aptrl calibrate` writes."""
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps({"c1": 3.0, "c2": 1.0, "c3": 240.0, "c4": 1.0}))
    cfg = from_dict(TrainConfig, {"reward": "gslf", "reward_constants": str(path)})
    assert cfg.reward_constants == {"c1": 3.0, "c2": 1.0, "c3": 240.0, "c4": 1.0}
    assert from_dict(TrainConfig, {"reward_constants": '{"c1": 2}'}).reward_constants == {"c1": 2}
    with pytest.raises(ConfigError, match="no such JSON file"):
        from_dict(TrainConfig, {"reward_constants": str(tmp_path / "missing.json")})


def test_eval_reset_options_from_a_json_list_on_the_command_line():
    cfg = from_dict(TrainConfig, {"eval": {"episodes": 3,
                                           "reset_options": '[{}, {"start": "periodic", "periodic_cycles": 1}]'}})
    assert cfg.eval.reset_options == ({}, {"start": "periodic", "periodic_cycles": 1})
    assert [cfg.eval.options_of(j) for j in range(3)] == [{}, {"start": "periodic", "periodic_cycles": 1}, {}]
    with pytest.raises(ConfigError, match=r"eval.reset_options\[1\]: expected a mapping"):
        from_dict(TrainConfig, {"eval": {"reset_options": '[{}, 3]'}})
    with pytest.raises(ConfigError, match="eval.reset_options: expected a JSON list"):
        from_dict(TrainConfig, {"eval": {"reset_options": '[{"start": }]'}})
    with pytest.raises(ConfigError, match="3 entries for eval.episodes=2"):
        from_dict(TrainConfig, {"eval": {"episodes": 2, "reset_options": '[{}, {}, {}]'}})
