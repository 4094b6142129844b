"""A long HIL hover with injected faults (issue 8): one emulated drone and its onboard process on loopback, real
Zenoh and MAVLink, for ``--minutes``; the faults come in turn and the drone is re-armed and flown again after
every landing. At the end it reports what the drone survived (JSON with ``--out``).

    python -m tools.soak_hil --minutes 10 --out runs/soak_hil.json

Faults, in a loop: a short mocap gap (below the pose timeout: it must keep hovering), a malformed flood on the
pose, reference and command keys (it must keep hovering), a planner-like reference stream that stops (hover at its
end, then land), a long mocap outage (land on inertial data). Judged by the emulator's truth and events.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

from groundstation.hil_link import DroneLink
from groundstation.hil_world import DronePlacement, Mesh, start_hil
from groundstation.outputs import write_json_atomic
from groundstation.processes import ProcessGroup
from onboard import protocol as P
from tools.bench_hil import _circle_reference

HOVER = np.array([0.0, 0.0, 1.0])


class Soak:
    def __init__(self, link: DroneLink, session, rng: np.random.Generator):
        self.link, self.session, self.rng = link, session, rng
        self.results: list[dict] = []
        self.pubs = {k: P.reliable_publisher(session, k) for k in
                     (P.mocap_pose_key("d0"), P.reference_key("d0"), P.command_key("d0"))}
        self.flood_sent = 0

    def _state(self) -> P.StateEstimate:
        return self.link.state["d0"]

    def _hover_error(self, seconds: float) -> float:
        k = len(self.link.truth_log["d0"])
        time.sleep(seconds)
        p = np.array([m.p for m in self.link.truth_log["d0"][k:]])
        return float(np.linalg.norm(p - HOVER, axis=1).max()) if len(p) else float("nan")

    def fly(self) -> None:
        """From the ground: wait for a fresh estimate, arm, take off to the hover point."""
        self.link.wait_states(lambda s: s.mode is P.FlightMode.OFF and s.has(P.StateFlag.ESTIMATE_FRESH), 20,
                              "a fresh estimate on the ground")
        time.sleep(0.3)
        for kind, target in ((P.CommandKind.ARM, (0, 0, 0)), (P.CommandKind.TAKEOFF, (0, 0, 1.0))):
            result = self.link.command("d0", kind, target=target)
            if result is not P.CommandResult.ACCEPTED:
                raise RuntimeError(f"{kind.name} refused: {result.name}")
        self.link.wait_states(lambda s: s.mode is P.FlightMode.HOVER, 20, "hover")
        if np.linalg.norm(self._state().p - HOVER) > 0.1:
            self.link.command("d0", P.CommandKind.GOTO, target=tuple(HOVER), duration_s=3.0)
            time.sleep(3.5)

    def _landed(self, timeout: float = 20.0) -> float:
        t0 = time.monotonic()
        self.link.wait_states(lambda s: s.mode is P.FlightMode.OFF, timeout, "landing")
        return time.monotonic() - t0

    def record(self, name: str, ok: bool, **detail) -> None:
        self.results.append({"fault": name, "ok": bool(ok), "t": round(time.monotonic(), 3), **detail})
        print(f"  {name:<22} {'ok' if ok else 'FAILED'}  {detail}", flush=True)

    # ------------------------------------------------------------------------------------------- faults
    def short_mocap_gap(self) -> None:
        self.link.inject_fault("d0", P.FaultKind.MOCAP_OUTAGE, 0.05)
        err = self._hover_error(1.0)
        st = self._state()
        self.record("mocap gap 0.05 s", st.mode is P.FlightMode.HOVER and err < 0.05, hover_error_m=round(err, 4))

    def malformed_flood(self, n: int = 3000) -> None:
        k = len(self.link.truth_log["d0"])
        for i in range(n):
            for pub in self.pubs.values():
                raw = self.rng.bytes(int(self.rng.integers(0, 300)))
                if P.Decoder(P.Command)(raw) is None and P.Decoder(P.Reference)(raw) is None and \
                        P.Decoder(P.MocapPose)(raw) is None:
                    pub.put(raw)
                    self.flood_sent += 1
            if i % 200 == 199:
                time.sleep(0.005)
        time.sleep(0.5)
        p = np.array([m.p for m in self.link.truth_log["d0"][k:]])
        err = float(np.linalg.norm(p - HOVER, axis=1).max())
        self.record("malformed flood", self._state().mode is P.FlightMode.HOVER and err < 0.05,
                    messages=3 * n, hover_error_m=round(err, 4))

    def reference_stops(self) -> None:
        pub = self.pubs[P.reference_key("d0")]
        t0 = time.monotonic_ns()
        last = None
        start = time.monotonic()
        while time.monotonic() - start < 3.0:
            t_from = (time.monotonic_ns() - t0) * 1e-9
            last = _circle_reference(t0, t_from, 1.0, 0.8, 1.5, 1.0)
            pub.put(last.encode())
            time.sleep(0.05)
        self.link.wait_for(lambda: self._state().has(P.StateFlag.REFERENCE_LOST), 5, "the reference to run out")
        lag = (self._state().stamp_ns - last.t_end_ns) * 1e-9
        hovering = self._state().mode is P.FlightMode.HOVER
        land_s = self._landed()
        self.record("reference stops", hovering and lag <= 0.2 + 0.01, hover_after_end_s=round(lag, 3),
                    landed_after_s=round(land_s, 2))
        self.fly()

    def long_mocap_outage(self) -> None:
        t0 = time.monotonic_ns()
        self.link.inject_fault("d0", P.FaultKind.MOCAP_OUTAGE, 0.5)
        self.link.wait_states(lambda s: s.has(P.StateFlag.ESTIMATE_STALE), 2, "a stale estimate")
        detect = (self._state().stamp_ns - t0) * 1e-9
        mode = self._state().mode
        land_s = self._landed()
        self.record("mocap outage 0.5 s", mode is P.FlightMode.LAND, stale_after_s=round(detect, 3),
                    landed_after_s=round(land_s, 2))
        self.fly()


def run(minutes: float, work: Path, seed: int) -> dict:
    group = ProcessGroup(work / "logs", stop_timeout_s=5.0)
    mesh = Mesh()
    listen, connect = mesh.next()
    session = P.open_session(listen, connect)
    link = None
    soak = None
    error = None
    t_start = time.monotonic()
    try:
        start_hil(group, mesh, [DronePlacement("d0", (0.0, 0.0, 0.0))], seed, metrics_dir=work)
        link = DroneLink(session, ["d0"], record_truth=True)
        link.wait_alive(["d0"], 60)
        soak = Soak(link, session, np.random.default_rng(seed))
        soak.fly()
        faults = [soak.short_mocap_gap, soak.malformed_flood, soak.reference_stops, soak.long_mocap_outage]
        k = 0
        while time.monotonic() - t_start < 60.0 * minutes:
            faults[k % len(faults)]()
            k += 1
            if len(link.truth_log["d0"]) > 50_000:
                del link.truth_log["d0"][:25_000]
        link.command("d0", P.CommandKind.LAND)
        soak._landed()
    except (TimeoutError, RuntimeError) as exc:
        error = str(exc)
        print(f"soak stopped: {exc}", file=sys.stderr)
    finally:
        events = list(link.events["d0"]) if link is not None else []
        if link is not None:
            link.close()
        group.stop_all()
        session.close()
    onboard = json.loads((work / "onboard-d0-metrics.json").read_text())
    touchdowns = [e.value for e in events if e.kind is P.SimEventKind.TOUCHDOWN]
    results = soak.results if soak is not None else []
    return {"minutes": round((time.monotonic() - t_start) / 60.0, 2), "error": error,
            "faults": dict(Counter(r["fault"] for r in results)),
            "failed": [r for r in results if not r["ok"]],
            "crashes": [e.value for e in events if e.kind is P.SimEventKind.CRASH],
            "watchdog_cuts": sum(e.kind is P.SimEventKind.WATCHDOG_CUT for e in events),
            "touchdown_mps": {"n": len(touchdowns), "max": round(max(touchdowns), 3) if touchdowns else None},
            "flood_sent": soak.flood_sent if soak is not None else 0,
            "onboard_rejected": onboard["rejected_messages"], "loop_rate_hz": onboard["loop_rate_hz"],
            "period_jitter_ms": onboard["period_jitter_ms"], "results": results}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="soak_hil", description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="write the report as JSON here")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="soak_hil_") as tmp:
        report = run(args.minutes, Path(tmp), args.seed)
    print(f"\nSoak of {report['minutes']} min: faults injected {report['faults']}; failed {len(report['failed'])}; "
          f"crashes {len(report['crashes'])}; watchdog cuts {report['watchdog_cuts']}; touchdowns "
          f"{report['touchdown_mps']}; malformed messages sent {report['flood_sent']}, rejected by the onboard "
          f"{ {k: sum(v.values()) for k, v in report['onboard_rejected'].items()} }; loop {report['loop_rate_hz']} Hz, "
          f"period jitter p99 {report['period_jitter_ms'].get('p99')} ms" + (f"; stopped: {report['error']}"
                                                                             if report["error"] else ""))
    if args.out:
        write_json_atomic(args.out, report)
        print(f"Wrote {args.out}")
    return 0 if not report["failed"] and not report["crashes"] and not report["error"] else 1


if __name__ == "__main__":
    sys.exit(main())
