"""Bring up the HIL world on loopback: the emulator and one onboard process per drone, each with its own
free ports (MAVLink UDP pairs, a Zenoh TCP listener per process) and the stack's Zenoh peer config.

Zenoh topology: every process listens on its own ``tcp/127.0.0.1:PORT`` and connects to every process
started before it (a full mesh without scouting): the groundstation first, then the emulator, the onboard
processes and the planner nodes. ``--world live`` skips the emulator and onboard: the drones and the mocap
are already running and the groundstation connects to the endpoints it is given.
"""

from __future__ import annotations

import socket
from dataclasses import dataclass, field
from pathlib import Path

from groundstation.processes import ProcessGroup, free_ports
from onboard import protocol as P


@dataclass(frozen=True)
class DronePlacement:
    name: str
    pad: tuple[float, float, float]      # where it stands before takeoff, m ENU
    yaw: float = 0.0


@dataclass
class Mesh:
    """Zenoh endpoints handed out so far; ``next()`` gives a new node its listen and connect lists.
    ``secure_dir``: a folder of per-node configs with credentials (``tools/zenoh_secure.py``); ``config(name)``
    is the file node ``name`` opens its session with (None: the stack's default peer config). A folder with
    certificates (``--tls``: it holds ``ca.pem``) makes the endpoints ``tls/127.0.0.1:PORT``."""

    endpoints: list[str] = field(default_factory=list)
    secure_dir: Path | None = None

    def config(self, name: str) -> Path | None:
        if self.secure_dir is None:
            return None
        path = Path(self.secure_dir) / f"{name}.json5"
        if not path.is_file():
            raise FileNotFoundError(f"no Zenoh config for node {name!r} in {self.secure_dir} "
                                    f"(python -m tools.zenoh_secure --out {self.secure_dir} --drones ...)")
        return path

    def config_args(self, name: str) -> list[str]:
        path = self.config(name)
        return [] if path is None else ["--zenoh-config", str(path)]

    def next(self) -> tuple[list[str], list[str]]:
        (port,) = free_ports(1)
        tls = self.secure_dir is not None and (Path(self.secure_dir) / "ca.pem").is_file()
        mine = P.loopback_endpoint(port, "tls" if tls else "tcp")
        connect = list(self.endpoints)
        self.endpoints.append(mine)
        return [mine], connect

    @staticmethod
    def args(listen: list[str], connect: list[str]) -> list[str]:
        out = []
        for e in listen:
            out += ["--zenoh-listen", e]
        for e in connect:
            out += ["--zenoh-connect", e]
        return out


def start_emulator(group: ProcessGroup, mesh: Mesh, drones: list[DronePlacement], seed: int,
                   config: str | Path | None = None, metrics_dir: Path | None = None,
                   mocap_latency_s: float | None = None) -> dict[str, tuple[int, int]]:
    """Start ``sim_hil run`` for these drones; returns each drone's (fc_port, companion_port)."""
    ports = free_ports(2 * len(drones), socket.SOCK_DGRAM)
    mav = {d.name: (ports[2 * i], ports[2 * i + 1]) for i, d in enumerate(drones)}
    listen, connect = mesh.next()
    args = ["run", "--seed", str(seed), *Mesh.args(listen, connect), *mesh.config_args("emulator")]
    for d in drones:
        fc, comp = mav[d.name]
        args += ["--drone", f"{d.name}:{d.pad[0]},{d.pad[1]},{d.pad[2]},{d.yaw}:{fc}:{comp}"]
    if config is not None:
        args += ["--config", str(config)]
    if metrics_dir is not None:
        args += ["--metrics", str(Path(metrics_dir) / "emulator-metrics.json")]
    if mocap_latency_s is not None:
        args += ["--mocap-latency", str(mocap_latency_s)]
    group.python("emulator", "sim_hil", args)
    return mav


def start_onboard(group: ProcessGroup, mesh: Mesh, drone: str, fc_port: int, companion_port: int,
                  config: str | Path | None = None, metrics_dir: Path | None = None, clock_offset_s: float = 0.0,
                  clock_rate_ppm: float = 0.0):
    """``clock_offset_s``, ``clock_rate_ppm``: the process runs on a clock this far from the machine's and this much
    faster (a drone computer's own)."""
    listen, connect = mesh.next()
    args = ["run", "--drone", drone, "--fc-port", str(fc_port), "--port", str(companion_port),
            *Mesh.args(listen, connect), *mesh.config_args(drone)]
    if clock_offset_s:
        args += ["--clock-offset-s", repr(float(clock_offset_s))]
    if clock_rate_ppm:
        args += ["--clock-rate-ppm", repr(float(clock_rate_ppm))]
    if config is not None:
        args += ["--config", str(config)]
    if metrics_dir is not None:
        args += ["--metrics", str(Path(metrics_dir) / f"onboard-{drone}-metrics.json")]
    return group.python(f"onboard-{drone}", "onboard", args)


def start_hil(group: ProcessGroup, mesh: Mesh, drones: list[DronePlacement], seed: int = 0,
              emulator_config: str | Path | None = None, onboard_config: str | Path | None = None,
              metrics_dir: Path | None = None, mocap_latency_s: float | None = None,
              clock_offsets_s: dict[str, float] | None = None,
              clock_rates_ppm: dict[str, float] | None = None) -> None:
    """Emulator plus one onboard process per drone (``clock_offsets_s``, ``clock_rates_ppm``: drones on clocks of
    their own)."""
    mav = start_emulator(group, mesh, drones, seed, emulator_config, metrics_dir, mocap_latency_s)
    for d in drones:
        start_onboard(group, mesh, d.name, *mav[d.name], onboard_config, metrics_dir,
                      (clock_offsets_s or {}).get(d.name, 0.0), (clock_rates_ppm or {}).get(d.name, 0.0))
