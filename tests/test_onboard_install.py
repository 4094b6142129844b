"""The drone computer's install (design.md §2): the wheel of ``tools/build_onboard.py`` depends on numpy, filterpy,
eclipse-zenoh and pymavlink only, and the installed onboard runs on them alone.

The wheel is installed with ``pip install --no-deps --target`` into a temporary directory and exercised in a
fresh interpreter run ``-I -S`` (isolated, no site: no PYTHONPATH, no current directory, no ``.pth`` files, so
neither this checkout's editable install nor anything else of the venv is on the path). A bootstrap puts the
install directory first and the venv's site-packages after it (the four dependencies and what they pull in),
and installs a meta-path finder that refuses, and records, any import of our other packages or of the ground
computer's dependencies. Then it loads the onboard config and vehicle model, parses ``onboard run --help`` and
opens and closes a Zenoh session on a free loopback port, and reports what it imported.
"""

from __future__ import annotations

import json
import subprocess
import sys
import sysconfig
import zipfile
from email.parser import Parser
from pathlib import Path

import pytest

from tools import build_onboard

DEPENDENCIES = {"numpy", "filterpy", "eclipse-zenoh", "pymavlink"}
# Ours (everything but onboard) and the ground computer's dependencies: none may be imported on the drone.
FORBIDDEN = ["planners", "groundstation", "sim_hil", "configs", "tools", "tests", "casadi", "proxsuite", "torch",
             "yaml", "mcap", "mcap_protobuf", "foxglove_schemas_protobuf", "google", "matplotlib", "threadpoolctl"]
# Top-level packages (of the install and the venv's site-packages) the installed onboard may load: itself, the four
# dependencies and what they pull in at import time: filterpy.kalman -> scipy (a filterpy dependency), pymavlink's
# CRC -> fastcrc (a pymavlink dependency). Not matplotlib: filterpy lists it, but what onboard uses never imports it.
ALLOWED = {"onboard", "numpy", "filterpy", "zenoh", "pymavlink", "scipy", "fastcrc"}
# Optional imports of those packages (``try: import X except ImportError``), hidden as if not installed, as on the
# drone: numpy.f2py (imported by scipy) tries charset_normalizer, which this venv has for requests.
ABSENT = ["charset_normalizer"]

BOOTSTRAP = r'''
import importlib.abc, json, sys
target, *deps = sys.argv[1:-1]
lists = json.loads(sys.argv[-1])
forbidden, absent = set(lists["forbidden"]), set(lists["absent"])
refused, hidden = [], []

class Guard(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        top = name.partition(".")[0]
        if top in forbidden or top in absent:
            (refused if top in forbidden else hidden).append(name)
            raise ImportError(f"import guard: {name} is not part of the drone computer's install")
        return None

sys.meta_path.insert(0, Guard())
sys.path[:0] = [target]
sys.path.extend(deps)

import io, contextlib, socket
from onboard import config, protocol
from onboard.cli import build_parser, main
from onboard.settings import load_onboard_config, load_vehicle_model

cfg = load_onboard_config()
vehicle = load_vehicle_model(cfg.vehicle)
help_text = io.StringIO()
with contextlib.redirect_stdout(help_text):
    try:
        main(["run", "--help"])
    except SystemExit as exc:
        help_code = exc.code
args = build_parser().parse_args(["run", "--drone", "d0", "--fc-port", "14550", "--port", "14551"])
with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
session = protocol.open_session(listen=[protocol.loopback_endpoint(port)])
zid = str(session.info.zid())
session.close()
import onboard.estimator, onboard.mavlink_link, onboard.node  # noqa: the whole loop, as `onboard run` imports it
imported = set()  # the top-level package of every module loaded from the install or the venv
for module in list(sys.modules.values()):
    file = getattr(module, "__file__", None) or ""
    for root in (target, *deps):
        if file.startswith(root.rstrip("/") + "/"):
            imported.add(file[len(root.rstrip("/")) + 1:].split("/")[0].removesuffix(".py"))
print(json.dumps({
    "onboard": onboard.__file__ if (onboard := sys.modules["onboard"]) else None,
    "config_dir": str(config.CONFIG_DIR), "zenoh_config": str(protocol.ZENOH_CONFIG),
    "vehicle": cfg.vehicle, "mass_kg": vehicle.mass_kg, "help_code": help_code, "help": help_text.getvalue(),
    "drone": args.drone, "zid": zid, "refused": refused, "hidden": hidden,
    "imported": sorted(imported),
}))
'''


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    return build_onboard.build(tmp_path_factory.mktemp("dist"))


def test_wheel_metadata(wheel):
    version, extra = build_onboard.onboard_metadata()
    assert wheel.name == f"racing_stack_onboard-{version}-py3-none-any.whl"
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
        meta = Parser().parsestr(zf.read(f"racing_stack_onboard-{version}.dist-info/METADATA").decode())
        entry_points = zf.read(f"racing_stack_onboard-{version}.dist-info/entry_points.txt").decode()
    requires = meta.get_all("Requires-Dist")
    assert sorted(requires) == sorted(extra)  # the main pyproject's onboard extra, pins and all
    assert {r.split("=")[0].split(">")[0].split("<")[0].strip() for r in requires} == DEPENDENCIES
    assert meta["Name"] == "racing-stack-onboard" and meta["Version"] == version
    assert "onboard = onboard.cli:main" in entry_points
    assert {n.split("/")[0] for n in names} == {"onboard", f"racing_stack_onboard-{version}.dist-info"}
    for cfg in ("onboard.yaml", "vehicles/agilicious.yaml", "zenoh/peer.json5"):
        assert f"onboard/_configs/{cfg}" in names
    print(f"\nwheel {wheel.name}: {wheel.stat().st_size / 1024:.0f} KiB, {len(names)} files")


def test_installed_onboard_runs_on_its_four_dependencies(wheel, tmp_path):
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-index", "--target",
                    str(target), str(wheel)], check=True, capture_output=True, text=True)
    assert (target / "bin" / "onboard").is_file()
    script = tmp_path / "bootstrap.py"
    script.write_text(BOOTSTRAP)
    deps = sorted({sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]})
    lists = json.dumps({"forbidden": FORBIDDEN, "absent": ABSENT})
    proc = subprocess.run([sys.executable, "-I", "-S", str(script), str(target), *deps, lists],
                          capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.splitlines()[-1])
    assert out["refused"] == []
    assert set(out["imported"]) <= ALLOWED, set(out["imported"]) - ALLOWED
    # The installed code, and the configs packaged with it: not this checkout's.
    assert Path(out["onboard"]).is_relative_to(target)
    assert Path(out["config_dir"]) == target / "onboard" / "_configs"
    assert Path(out["zenoh_config"]) == target / "onboard" / "_configs" / "zenoh" / "peer.json5"
    assert out["vehicle"] == "agilicious" and out["mass_kg"] > 0
    assert out["help_code"] == 0 and "--drone" in out["help"] and "--zenoh-config" in out["help"]
    assert out["drone"] == "d0" and out["zid"]
    print(f"\ninstalled onboard imported (non-stdlib): {', '.join(out['imported'])}; optional imports hidden: "
          f"{', '.join(sorted(set(out['hidden']))) or 'none'}")


def test_checkout_reads_the_repository_configs():
    from onboard import config, protocol

    repo = Path(build_onboard.ROOT) / "configs"
    assert config.config_dir() == repo and config.CONFIG_DIR == repo
    assert protocol.ZENOH_CONFIG == repo / "zenoh" / "peer.json5"
