"""Scenario presets: TOML files (the repository's ``envs/`` folder) naming an env id, its config and the
planner settings a case needs.

    >>> from cilqr_agent.scenarios.presets import load_preset
    >>> load_preset("lane_change").env_id
    'cilqr-lane-change-v0'
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from ..config import PlannerConfig
from ..errors import ConfigError


@dataclass(frozen=True)
class Preset:
    """A scenario preset of ``envs/``: the env id, its config and the planner settings the case needs."""

    name: str
    env_id: str
    env_config: dict
    planner: dict
    path: Path


def _presets_dir() -> Path:
    """Where the presets are: the installed ``cilqr_agent.presets`` package (the repository's ``envs/``
    folder, mapped into the package at install time), else ``envs/`` beside a source checkout."""
    try:
        return Path(str(resources.files("cilqr_agent.presets")))
    except ModuleNotFoundError:
        return Path(__file__).resolve().parents[2] / "envs"


PRESETS_DIR = _presets_dir()


def load_preset(path_or_name: str | Path) -> Preset:
    """Read a preset TOML (``[env] id``, ``[env.config]``, ``[planner]``); a bare name is looked up in ``envs/``."""
    path = Path(path_or_name)
    if not path.exists() and path.parent == Path("."):
        path = PRESETS_DIR / (path.name if path.suffix == ".toml" else f"{path.name}.toml")
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        known = sorted(p.stem for p in PRESETS_DIR.glob("*.toml")) if PRESETS_DIR.exists() else []
        raise ConfigError(f"no preset {str(path_or_name)!r}; presets in {PRESETS_DIR}: {known}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"preset {str(path)!r} is not valid TOML: {exc}") from None
    unknown = sorted(set(data) - {"env", "planner"})
    env = data.get("env")
    if unknown or not isinstance(env, dict) or "id" not in env:
        raise ConfigError(f"preset {str(path)!r} needs an [env] table with an id (and optionally [env.config] and "
                          f"[planner]); unknown tables: {unknown}")
    extra = sorted(set(env) - {"id", "config"})
    if extra:
        raise ConfigError(f"preset {str(path)!r}: unknown key(s) {extra} in [env]; allowed: id, config")
    planner = data.get("planner", {})
    command = PlannerConfig.from_dict(planner).behaviour.target_lane  # validates now, naming a bad key
    config = env.get("config", {})
    if "target_lane" in config and command != config["target_lane"]:
        raise ConfigError(f"preset {str(path)!r}: [env.config] target_lane = {config['target_lane']} (where the scene "
                          f"puts its traffic) but [planner.behaviour] target_lane = {command} (the command the "
                          "planner gets); set both to the same lane")
    return Preset(name=path.stem, env_id=env["id"], env_config=dict(env.get("config", {})), planner=planner, path=path)
