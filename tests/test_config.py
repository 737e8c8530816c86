"""Planner configuration: unknown keys and out-of-range values are errors naming the key; TOML
loading (with and without a ``[planner]`` table) and the ``to_dict`` round trip."""

from __future__ import annotations

import dataclasses
import math

import pytest

from cilqr_agent.config import PlannerConfig, as_config
from cilqr_agent.errors import CilqrError, ConfigError


def test_defaults_are_valid_and_frozen():
    cfg = PlannerConfig()
    assert cfg == PlannerConfig.from_dict({}) == PlannerConfig.from_dict(None)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.horizon = 10  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.weights.velocity = 3.0  # type: ignore[misc]


def test_from_dict_sets_nested_values():
    cfg = PlannerConfig.from_dict({"horizon": 40, "dt": 0.1, "weights": {"velocity": 2},
                                   "bounds": {"steering": [-0.3, 0.2]}, "solver": {"time_budget_s": 0.05}})
    assert cfg.horizon == 40 and cfg.dt == 0.1
    assert cfg.weights.velocity == 2.0 and isinstance(cfg.weights.velocity, float)
    assert cfg.weights.offset == PlannerConfig().weights.offset  # untouched keys keep their defaults
    assert cfg.bounds.steering == (-0.3, 0.2)
    assert cfg.solver.time_budget_s == 0.05


@pytest.mark.parametrize("data,key", [
    ({"horizn": 30}, "horizn"),
    ({"weights": {"velocty": 1}}, "velocty"),
    ({"barrier": {"q3": 1.0}}, "q3"),
    ({"solver": {"max_iter": 5}}, "max_iter"),
    ({"safety": {"ego_circles": 3, "tsafe": 0.5}}, "tsafe"),
])
def test_unknown_keys_raise_config_error_naming_the_key(data, key):
    with pytest.raises(ConfigError, match=key) as info:
        PlannerConfig.from_dict(data)
    assert isinstance(info.value, CilqrError) and isinstance(info.value, ValueError)
    if len(data) == 1 and isinstance(next(iter(data.values())), dict):
        assert next(iter(data)) in str(info.value)  # names the section too


@pytest.mark.parametrize("data,key", [
    ({"horizon": 0}, "horizon"),
    ({"horizon": -5}, "horizon"),
    ({"dt": -1}, "dt"),
    ({"dt": 0.0}, "dt"),
    ({"dt": math.nan}, "dt"),
    ({"substeps": 0}, "substeps"),
    ({"model": "unicycle"}, "model"),
    ({"ego_length": 0}, "ego_length"),
    ({"weights": {"offset": -1.0}}, "weights.offset"),
    ({"weights": {"terminal": math.inf}}, "weights.terminal"),
    ({"bounds": {"acceleration": [3.0, -5.0]}}, "bounds.acceleration"),
    ({"bounds": {"steering": [0.25, 0.25]}}, "bounds.steering"),
    ({"bounds": {"speed": [0.0, math.inf]}}, "bounds.speed"),
    ({"safety": {"lateral_factor": 1.0}}, "safety.lateral_factor"),
    ({"safety": {"ego_circles": 0}}, "safety.ego_circles"),
    ({"barrier": {"q2": 0.0}}, "barrier.q2"),
    ({"barrier": {"growth": 0.5}}, "barrier.growth"),
    ({"barrier": {"level_sharpness": 0.5}}, "barrier.level_sharpness"),
    ({"barrier": {"motion_tolerance": -0.01}}, "barrier.motion_tolerance"),
    ({"barrier": {"motion_tolerance": math.nan}}, "barrier.motion_tolerance"),
    ({"solver": {"max_iterations": 0}}, "solver.max_iterations"),
    ({"solver": {"armijo": 1.5}}, "solver.armijo"),
    ({"solver": {"time_budget_s": -1.0}}, "solver.time_budget_s"),
    ({"solver": {"cold_start_retries": -1}}, "solver.cold_start_retries"),
    ({"solver": {"cold_start_retries": 1.5}}, "solver.cold_start_retries"),
])
def test_out_of_range_values_raise_config_error_naming_the_key(data, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        PlannerConfig.from_dict(data)


@pytest.mark.parametrize("data,key", [
    ({"horizon": "30"}, "horizon"),
    ({"horizon": 30.5}, "horizon"),
    ({"horizon": True}, "horizon"),
    ({"dt": "0.1"}, "dt"),
    ({"model": 3}, "model"),
    ({"bounds": {"acceleration": [1.0]}}, "bounds.acceleration"),
    ({"bounds": {"acceleration": 3.0}}, "bounds.acceleration"),
    ({"weights": 1.0}, "weights"),
])
def test_wrong_types_raise_config_error_naming_the_key(data, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        PlannerConfig.from_dict(data)


def test_replace_validates_again():
    cfg = PlannerConfig()
    assert cfg.replace(horizon=50).horizon == 50
    with pytest.raises(ConfigError, match="horizon"):
        cfg.replace(horizon=0)


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def _to_toml(data: dict, root: str = "") -> str:
    """A tiny TOML writer for the config's nested dict (``None`` means "key absent")."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict) and v is not None]
    for k, v in data.items():
        if isinstance(v, dict):
            name = f"{root}.{k}" if root else k
            lines += ["", f"[{name}]", _to_toml(v, name)]
    return "\n".join(lines)


def _custom_config():
    return PlannerConfig.from_dict({
        "horizon": 45, "dt": 0.1, "model": "paper", "substeps": 2, "lane_change_cost": 5.0,
        "weights": {"velocity": 2.5, "steering_change": 50.0},
        "safety": {"ego_circles": 4, "lateral_factor": 1.5},
        "bounds": {"acceleration": [-6.0, 2.0], "yaw_rate": [-0.4, 0.6]},
        "barrier": {"q1": 0.5, "max_updates": 3},
        "solver": {"max_iterations": 80, "time_budget_s": 0.02},
    })


def test_to_dict_round_trips():
    for cfg in (PlannerConfig(), _custom_config()):
        data = cfg.to_dict()
        assert isinstance(data["weights"], dict) and isinstance(data["bounds"]["speed"], tuple)
        assert PlannerConfig.from_dict(data) == cfg


@pytest.mark.parametrize("with_table", [True, False])
def test_from_toml_reads_a_file_and_round_trips(tmp_path, with_table):
    cfg = _custom_config()
    path = tmp_path / "planner.toml"
    body = _to_toml(cfg.to_dict(), "planner" if with_table else "")
    text = "[planner]\n" + body if with_table else body
    if with_table:
        text = "[evaluation]\nseeds = 20\n\n" + text  # other tables of the file are not the planner's
    path.write_text(text)
    loaded = PlannerConfig.from_toml(path)
    assert loaded == cfg
    assert loaded.to_dict() == cfg.to_dict()
    assert PlannerConfig.from_toml(str(path)) == cfg
    assert as_config(path) == cfg and as_config(str(path)) == cfg and as_config(cfg.to_dict()) == cfg


def test_from_toml_partial_file_and_errors(tmp_path):
    path = tmp_path / "partial.toml"
    path.write_text("[planner]\nhorizon = 20\n\n[planner.weights]\noffset = 2.0\n")
    cfg = PlannerConfig.from_toml(path)
    assert cfg.horizon == 20 and cfg.weights.offset == 2.0 and cfg.dt == PlannerConfig().dt
    bad = tmp_path / "bad.toml"
    bad.write_text("[planner]\nhorizon = 20\n[planner.weights]\nvelocty = 1.0\n")
    with pytest.raises(ConfigError, match="velocty"):
        PlannerConfig.from_toml(bad)
    broken = tmp_path / "broken.toml"
    broken.write_text("horizon = = 3\n")
    with pytest.raises(ConfigError, match="broken.toml"):
        PlannerConfig.from_toml(broken)
    with pytest.raises(ConfigError, match="missing.toml"):
        PlannerConfig.from_toml(tmp_path / "missing.toml")
    with pytest.raises(ConfigError):
        as_config(42)  # type: ignore[arg-type]


def test_shipped_configs_load_and_default_toml_is_the_defaults():
    from pathlib import Path

    configs = Path(__file__).resolve().parent.parent / "configs"
    assert PlannerConfig.from_toml(configs / "default.toml") == PlannerConfig()
    precise = PlannerConfig.from_toml(configs / "precise.toml")
    assert precise.barrier.q2_final == 640.0 and precise.barrier.q1 == 1.0
