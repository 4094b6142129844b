"""The onboard's own config loader: its YAML subset parses every config the onboard reads exactly as PyYAML
does; bad files and fields fail with file, field and reason; the command lines exit with code 2."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass

import pytest
import yaml

from onboard.config import ConfigError, from_mapping, load, parse_yaml_subset, require
from onboard.settings import OnboardConfig, load_onboard_config, load_vehicle_model
from sim_hil.hil_config import load_emulator_config, load_vehicle

SHIPPED = ["configs/onboard.yaml", "configs/hil.yaml", "configs/vehicles/agilicious.yaml",
           "configs/rules/high.yaml", "configs/world.yaml", "configs/planner.yaml"]


@pytest.mark.parametrize("path", SHIPPED)
def test_subset_parser_agrees_with_pyyaml(path):
    text = open(path).read()
    assert parse_yaml_subset(text, path) == yaml.safe_load(text)


def test_subset_parser_edge_cases():
    text = """
# comment
a: 1            # int
b: -2.5e-3
c: [1, [2, 3.5], -4]
d:
  e: "x # not a comment"
  f: true
  g: null
h:
  - 1.5
  - [0, 1]
i: word
"""
    assert parse_yaml_subset(text) == yaml.safe_load(text)
    for bad, reason in (("a: {b: 1}", "flow mappings"), ("a: [1, 2", "unterminated"), ("a 1", "key: value"),
                        ("a: 1\na: 2", "duplicate")):
        with pytest.raises(ValueError, match=reason):
            parse_yaml_subset(bad)


@dataclass(frozen=True)
class _Gains:
    kp: tuple[float, float, float]
    rate: float

    def __post_init__(self):
        require(self.rate > 0, "rate", "must be positive")


def test_errors_name_file_field_and_reason(tmp_path):
    with pytest.raises(ConfigError, match=r"<mapping>: kp\[1\]: expected a number"):
        from_mapping(_Gains, {"kp": [1, "x", 3], "rate": 1})
    with pytest.raises(ConfigError, match="rate: must be positive"):
        from_mapping(_Gains, {"kp": [1, 2, 3], "rate": -1})
    with pytest.raises(ConfigError, match="unknown key"):
        from_mapping(_Gains, {"kp": [1, 2, 3], "rate": 1, "extra": 0})
    bad = tmp_path / "onboard.yaml"
    text = open("configs/onboard.yaml").read().replace("land_speed_mps: 0.4", "land_speed_mps: 1.5")
    bad.write_text(text)
    with pytest.raises(ConfigError) as info:
        load(OnboardConfig, bad)
    assert info.value.file == str(bad) and info.value.field == "safety.land_speed_mps"
    assert "a touchdown at 1 m/s is a crash" in info.value.reason
    # across sections: a clock synchronisation looser than the pose-lead tolerance would refuse every pose
    bad.write_text(open("configs/onboard.yaml").read().replace("max_rtt_s: 0.01 ", "max_rtt_s: 0.05 "))
    with pytest.raises(ConfigError) as info:
        load(OnboardConfig, bad)
    assert info.value.field == "clock_sync.max_rtt_s" and "max_pose_lead_s" in info.value.reason


def test_shipped_configs_load():
    cfg = load_onboard_config()
    model = load_vehicle_model(cfg.vehicle)
    assert load_vehicle(cfg.vehicle) == model            # the emulator's truth: the same class, the same loader
    assert load_emulator_config().substeps == 2


def test_a_bad_vehicle_file_names_file_and_field_for_the_emulator_and_the_onboard(tmp_path):
    from onboard.config import ConfigError as OnboardConfigError
    from planners.config import ConfigError as GroundConfigError

    text = open("configs/vehicles/agilicious.yaml").read()
    heavy = tmp_path / "heavy.yaml"
    heavy.write_text(text.replace("mass_kg: 0.752", "mass_kg: 7.52"))
    for loader, error in ((load_vehicle, GroundConfigError), (load_vehicle_model, OnboardConfigError)):
        with pytest.raises(error) as info:
            loader(str(heavy))
        assert info.value.file == str(heavy.resolve()) and info.value.field == "omega_max_radps"
        assert "cannot lift" in info.value.reason


def test_command_lines_exit_2_on_bad_config(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(open("configs/onboard.yaml").read().replace("gate_sigma: 6.0", "gate_sigma: -1"))
    proc = subprocess.run([sys.executable, "-m", "onboard", "run", "--drone", "d0", "--fc-port", "20000", "--port",
                           "20001", "--config", str(bad)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "estimator.gate_sigma: must be positive" in proc.stderr and str(bad) in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "onboard", "run", "--drone", "Bad/Name", "--fc-port", "20000",
                           "--port", "20001"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "invalid drone/body name" in proc.stderr
    emu = tmp_path / "hil.yaml"
    emu.write_text(open("configs/hil.yaml").read().replace("physics_dt_s: 0.001", "physics_dt_s: 0.01"))
    proc = subprocess.run([sys.executable, "-m", "sim_hil", "run", "--config", str(emu), "--drone",
                           "d0:0,0,0:20000:20001"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "emulator.physics_dt_s" in proc.stderr and "1 kHz or finer" in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "sim_hil", "run", "--drone", "d0:0,0:20000:20001"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "X,Y,Z" in proc.stderr


def test_groundstation_hil_exits_2_on_a_bad_hil_config(tmp_path):
    for old, new, field in (("goto_speed_mps: 1.0", "goto_speed_mps: -1.0", "groundstation.goto_speed_mps"),
                            ("crash_speed_mps: 1.0", "crash_speed_mps: fast", "emulator.crash_speed_mps")):
        bad = tmp_path / "hil.yaml"
        bad.write_text(open("configs/hil.yaml").read().replace(old, new))
        proc = subprocess.run([sys.executable, "-m", "groundstation.cli", "race", "--world", "hil", "--players",
                               "mpc_cvel", "--hil-config", str(bad), "--out", str(tmp_path / "out"), "--quiet"],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, proc.stderr[-2000:]
        assert field in proc.stderr and str(bad) in proc.stderr
        assert not (tmp_path / "out" / "logs").exists() or not any((tmp_path / "out" / "logs").iterdir())


ONBOARD_MODULES = ["onboard.protocol", "onboard.config", "onboard.settings", "onboard.rotations", "onboard.estimator",
                   "onboard.controller", "onboard.supervisor", "onboard.trajectories", "onboard.mavlink_link",
                   "onboard.node", "onboard.cli"]


def _top_level_modules(imports: str) -> set[str]:
    code = f"import json, sys\n{imports}\nprint(json.dumps(sorted({{n.split('.')[0] for n in sys.modules}})))"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    import json

    return set(json.loads(proc.stdout))


def test_onboard_needs_only_numpy_filterpy_zenoh_and_pymavlink():
    """Importing every onboard module (and zenoh, which it imports lazily) loads nothing beyond what numpy,
    filterpy, eclipse-zenoh and pymavlink load by themselves: none of our other packages, no PyYAML, no solver."""
    onboard = _top_level_modules("\n".join(f"import {m}" for m in ONBOARD_MODULES) + "\nimport zenoh")
    alone = _top_level_modules("import numpy, filterpy.kalman, zenoh\nimport os\n"
                               "os.environ.setdefault('MAVLINK20', '1')\nfrom pymavlink.dialects.v20 import common")
    assert onboard - alone == {"onboard"}
    assert not onboard & {"groundstation", "planners", "sim_hil", "configs", "yaml", "casadi", "torch", "proxsuite"}
