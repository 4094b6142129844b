"""The config loader and the command line's handling of bad input: file, field and reason; exit code 2."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from typing import Literal

import pytest
import yaml

import configs
from planners.config import ConfigError, from_mapping, load_config, require, to_mapping
from planners.planner_config import PlannerConfig, load_planner_config
from planners.rules import load_rules
from sim_hil.world_config import load_world_config


@dataclass(frozen=True)
class Inner:
    gain: float
    mode: Literal["a", "b"] = "a"

    def __post_init__(self):
        require(self.gain > 0, "gain", "must be positive")


@dataclass(frozen=True)
class Outer:
    name: str
    inner: Inner
    points: tuple[tuple[float, float], ...] = ()
    limit: int | None = None


def test_builds_nested_typed_frozen_configs():
    cfg = from_mapping(Outer, {"name": "x", "inner": {"gain": 2, "mode": "b"}, "points": [[1, 2], [3, 4.5]]})
    assert cfg == Outer("x", Inner(2.0, "b"), ((1.0, 2.0), (3.0, 4.5)), None)
    assert isinstance(cfg.inner.gain, float)
    assert to_mapping(cfg)["points"] == [[1.0, 2.0], [3.0, 4.5]]
    with pytest.raises(AttributeError):
        cfg.name = "y"  # frozen


@pytest.mark.parametrize(
    ("data", "field", "reason"),
    [
        ({"name": "x", "inner": {"gain": 1}, "extra": 1}, "extra", "unknown key"),
        ({"name": "x"}, "inner", "missing required key"),
        ({"name": "x", "inner": {"gain": "big"}}, "inner.gain", "expected a number"),
        ({"name": "x", "inner": {"gain": True}}, "inner.gain", "expected a number"),
        ({"name": "x", "inner": {"gain": -1}}, "inner.gain", "must be positive"),
        ({"name": "x", "inner": {"gain": 1, "mode": "c"}}, "inner.mode", "must be one of"),
        ({"name": "x", "inner": {"gain": 1}, "points": [[1, 2, 3]]}, "points[0]", "2 values"),
        ({"name": "x", "inner": {"gain": 1}, "limit": 1.5}, "limit", "expected an integer"),
        ({"name": "x", "inner": {"gain": float("nan")}}, "inner.gain", "finite"),
        ([1, 2], "<top>", "expected a mapping"),
    ],
)
def test_errors_name_the_field_and_the_reason(data, field, reason):
    with pytest.raises(ConfigError) as info:
        from_mapping(Outer, data, file="f.yaml")
    assert info.value.field == field and reason in info.value.reason
    assert str(info.value).startswith(f"f.yaml: {field}: ")


def test_shipped_configs_load_and_a_bad_yaml_file_is_reported(tmp_path):
    load_planner_config()
    load_world_config()
    assert load_rules("low").attacker_max_speed_mps == 2.0 and load_rules("high").defender_max_speed_mps == 2.0
    bad = tmp_path / "bad.yaml"
    bad.write_text("model: [unclosed\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_config(PlannerConfig, bad)


def _groundstation(*args, cwd):
    return subprocess.run([sys.executable, "-m", "groundstation.cli", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


def test_cli_bad_planner_config_exits_2_naming_file_and_field(tmp_path):
    data = yaml.safe_load((configs.CONFIG_DIR / "planner.yaml").read_text())
    data["cost"]["q_c"] = -3.0
    path = tmp_path / "planner.yaml"
    path.write_text(yaml.safe_dump(data))
    proc = _groundstation("race", "--players", "mpc_cvel", "--planner-config", str(path), "--laps", "1",
                          "--out", str(tmp_path / "o"), cwd=tmp_path)
    assert proc.returncode == 2
    assert str(path) in proc.stderr and "cost.q_c" in proc.stderr and "must be positive" in proc.stderr


def test_cli_bad_track_unknown_planner_and_bad_arguments_exit_2(tmp_path):
    track = tmp_path / "t.yaml"
    track.write_text(yaml.safe_dump({"name": "t", "waypoints": [[0, 0, 1], [1, 0, 1], [0, 1, 1]], "gates": [],
                                     "track_limit": 2.0, "start": {"s": 0.0}}))
    proc = _groundstation("race", "--players", "mpc_cvel", "--track", str(track), cwd=tmp_path)
    assert proc.returncode == 2 and "waypoints" in proc.stderr and "at least 4" in proc.stderr
    proc = _groundstation("race", "--players", "warp_drive", cwd=tmp_path)
    assert proc.returncode == 2 and "known planners" in proc.stderr
    proc = _groundstation("race", "--players", "mpc_cvel", "--track", "atlantis", cwd=tmp_path)
    assert proc.returncode == 2 and "no tracks named" in proc.stderr
    proc = _groundstation("race", "--world", "fast", "--players", "mpc_cvel", "mpc_cvel", "--mode", "delay",
                          "--delay", "0=abc", cwd=tmp_path)
    assert proc.returncode == 2 and "not a number" in proc.stderr
    proc = _groundstation("race", "--players", "mpc_cvel", "--speed", "warp", cwd=tmp_path)
    assert proc.returncode == 2 and "no rules named" in proc.stderr
    proc = _groundstation("race", "--players", "mpc_cvel", "--mode", "async", cwd=tmp_path)   # the hil world
    assert proc.returncode == 2 and "--mode apply to the fast world" in proc.stderr and "--world fast" in proc.stderr
