"""A race on the wall clock with every node a process: ``groundstation race --world hil`` (and ``live``).

``hil``: the emulator (:mod:`sim_hil.emulator`) and one ``onboard`` process per drone on loopback, each with
free ports and the stack's Zenoh config. ``live``: the drones and the mocap are already running; the
groundstation connects to the Zenoh endpoints it is given. Then, the same for both:

1. wait for every drone's liveliness token and a fresh estimate; start the planner processes meanwhile;
2. arm, take off, fly every drone to its start position (a minimum-jerk transfer) and wait until all hover
   there;
3. wait for the planners' liveliness (each announces itself after a warm-up solve), start the referee node:
   its roles say RUNNING and the planners race, each publishing its plans when it is done;
4. the race ends when the referee says so (R7, R8, a violation; rule NP when a planner hangs or dies and its
   drone's last reference runs out), or when a drone crashes, leaves the race (its safety took over) or loses
   its liveliness token, when another process dies, or at the rules' time limit;
5. land everyone, stop every process this groundstation started (also on Ctrl-C and on errors: the
   :class:`groundstation.processes.ProcessGroup` context), collect their metrics.

The result has the fast world's form (:class:`groundstation.race.RaceOutcome`), with the HIL figures
(per-process CPU, onboard loop and latency metrics, crashes) in ``hil``.

Recording (``HilOptions.recorder``, a :class:`groundstation.recording.RaceRecorder`): the recipe of
:class:`groundstation.recording.zenoh_io.ZenohTap`. The recorder gets the setup before any process starts,
every judged sample from the referee node's thread (its ``on_sample`` hook), and the outcome; a tap on the
groundstation's session records the wire traffic of the race (mocap, estimates, references, commands, roles,
the emulator's truth and events) as raw bytes, on the referee's race clock, from ``referee.start()`` (t = 0)
until every drone has landed. Plans reach the file as the planners publish them: raw ``race/<drone>/reference``.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

import configs
from groundstation.hil_link import DroneLink
from groundstation.hil_world import DronePlacement, Mesh, start_hil
from groundstation.processes import ProcessGroup, niceness, realtime_threads
from groundstation.race import PlayerLog, RaceLog, RaceOutcome, RaceSetup
from groundstation.referee_node import RefereeNode
from onboard import protocol as P
from planners.config import load_config, require
from planners.planner_config import load_planner_config
from planners.rules import load_rules
from planners.track import load_track
from sim_hil.fast_world import start_grid
from sim_hil.hil_config import load_emulator_config, load_vehicle
from sim_hil.world_config import load_world_config


@dataclass(frozen=True)
class HilRaceSettings:
    """``configs/hil.yaml``, section ``groundstation``."""

    takeoff_height_m: float
    goto_speed_mps: float
    start_tolerance_m: float
    start_speed_mps: float
    land_timeout_s: float
    startup_timeout_s: float
    stage_timeout_s: float
    process_stop_timeout_s: float
    planner_nice: int
    groundstation_nice: int
    groundstation_priority: int
    state_timeout_s: float
    referee_max_state_age_s: float
    referee_max_lag_s: float
    max_clock_gap_s: float

    def __post_init__(self):
        for name in ("takeoff_height_m", "goto_speed_mps", "start_tolerance_m", "start_speed_mps",
                     "land_timeout_s", "startup_timeout_s", "stage_timeout_s", "process_stop_timeout_s",
                     "state_timeout_s", "referee_max_state_age_s", "referee_max_lag_s", "max_clock_gap_s"):
            require(getattr(self, name) > 0, name, "must be positive")
        require(-20 <= self.planner_nice <= 19, "planner_nice", "must be in -20..19")
        require(-20 <= self.groundstation_nice <= 19, "groundstation_nice", "must be in -20..19")
        require(0 <= self.groundstation_priority <= 98, "groundstation_priority", "must be in 0..98 (0: none)")


def load_hil_race_settings(path: str | Path | None = None) -> HilRaceSettings:
    return load_config(HilRaceSettings, path if path is not None else configs.CONFIG_DIR / "hil.yaml",
                       "groundstation")


@dataclass
class HilOptions:
    """What a HIL/live race needs beyond :class:`RaceSetup`."""

    world: str = "hil"                          # "hil" or "live"
    out_dir: Path = Path("runs/hil")            # logs and metrics of every process
    drones: tuple[str, ...] = ("d0", "d1")
    zenoh_connect: tuple[str, ...] = ()         # live: the endpoints of the running drones
    hil_config: str | None = None               # default configs/hil.yaml
    onboard_config: str | None = None           # default configs/onboard.yaml
    mocap_latency_s: float | None = None
    zenoh_secure_dir: str | None = None         # per-node Zenoh configs with credentials (tools/zenoh_secure.py)
    on_tick: object = None                      # callable(t, referee, link) every second of race time
    recorder: object = None                     # a RaceRecorder (start/sample/finish, write_raw): records the race
    timings: dict = field(default_factory=dict)


class RaceAborted(RuntimeError):
    pass


def run_hil_race(setup: RaceSetup, options: HilOptions) -> RaceOutcome:
    """Run one race on the wall clock; every process it started is gone when it returns or raises."""
    if options.world not in ("hil", "live"):
        raise ValueError(f"world must be hil or live, got {options.world!r}")
    track = load_track(setup.track)
    rules = load_rules(setup.speed)
    if setup.laps is not None:
        rules = replace(rules, laps=setup.laps)
    settings = load_hil_race_settings(options.hil_config)
    # a bad planner, emulator or vehicle file fails here, before any process starts (exit 2, file and field)
    load_planner_config(setup.planner_config)
    if options.world == "hil":
        load_vehicle(load_emulator_config(options.hil_config).vehicle)
    wcfg = load_world_config(setup.world_config)
    n = len(setup.players)
    drones = list(options.drones[:n])
    if len(drones) < n:
        raise ValueError(f"{n} players need {n} drone names, got {len(drones)}")
    grid = start_grid(track, wcfg.start, np.random.default_rng(setup.seed), n, setup.swap)
    starts = grid.states[:, 0:3]
    recorder = options.recorder
    if recorder is not None:   # metadata (git revision, checkpoints' hashes) before anything runs
        from groundstation.race import RaceStart

        recorder.start(RaceStart(setup, track, rules, load_planner_config(setup.planner_config), wcfg,
                                 grid.attacker0, grid.progress.copy(), 1.0 / REFEREE_RATE_HZ))
        busy0 = getattr(recorder, "busy_s", 0.0)
    out = Path(options.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    timings = options.timings
    wall0 = time.monotonic()
    with ProcessGroup(out / "logs", settings.process_stop_timeout_s) as group:
        mesh = Mesh(list(options.zenoh_connect),
                    Path(options.zenoh_secure_dir).expanduser() if options.zenoh_secure_dir else None)
        listen, connect = mesh.next()
        session = P.open_session(listen, connect, mesh.config("groundstation"))
        link = DroneLink(session, drones)
        referee = None
        ref_session = None
        tap = None
        try:
            if options.world == "hil":
                pads = [DronePlacement(d, (float(s[0]), float(s[1]), 0.0)) for d, s in zip(drones, starts, strict=True)]
                start_hil(group, mesh, pads, setup.seed, options.hil_config, options.onboard_config, out,
                          options.mocap_latency_s)
            planners = _start_planners(group, mesh, setup, drones, grid.progress, out, settings.planner_nice)
            link.wait_alive(drones, settings.startup_timeout_s)
            try:
                link.wait_states(lambda s: s.has(P.StateFlag.ESTIMATE_FRESH), settings.startup_timeout_s,
                                 "fresh estimates from every drone")
            except TimeoutError as exc:
                if unsynced := link.unsynced():   # a drone fuses no pose before it knows its clock's offset
                    raise TimeoutError(f"{exc}: {', '.join(unsynced)} never synchronised its clock with this "
                                       f"computer's ({link.clock_diagnosis(unsynced)})") from None
                raise
            link.check_clocks(settings.max_clock_gap_s)  # before anything arms
            timings["startup_s"] = round(time.monotonic() - wall0, 3)
            _to_start(link, drones, starts, settings, group)
            timings["to_start_s"] = round(time.monotonic() - wall0 - timings["startup_s"], 3)
            link.wait_for(lambda: all(f"{d}-planner" in link.alive for d in drones) or _dead(group),
                          settings.startup_timeout_s, "the planners to be ready")
            group.check_alive()
            listen_r, connect_r = mesh.next()
            ref_session = P.open_session(listen_r, connect_r, mesh.config("groundstation"))
            referee = RefereeNode(ref_session, track, rules, drones, grid.attacker0, grid.progress, REFEREE_RATE_HZ,
                                  on_sample=recorder.sample if recorder is not None else None,
                                  no_plan_timeout_s=wcfg.no_plan_timeout_s,
                                  max_state_age_s=settings.referee_max_state_age_s,
                                  max_lag_s=settings.referee_max_lag_s)
            if recorder is not None:
                tap = _tap(session, recorder, referee)
            cpu0 = {c.name: c.cpu_seconds() for c in group.children}
            own0 = time.process_time()   # this process: the referee node's thread and the drone link
            race_wall0 = time.monotonic()
            # the race itself with this process (its Zenoh threads, the referee's) as far ahead of the machine's
            # other work as the planners: at nice 0 it once got 3 % of a core behind them and lost a drone's state;
            # groundstation_priority > 0 puts it ahead of them (configs/hil.yaml: what that costs them)
            with (niceness(settings.groundstation_nice) as warning,
                  realtime_threads(settings.groundstation_priority) as rt_warning):
                for w in (warning, rt_warning):
                    if w:
                        print(f"groundstation: warning: {w}", file=sys.stderr)
                referee.start()
                _watch(link, referee, drones, group, rules, options, settings)
            race_wall = time.monotonic() - race_wall0
            cpu = {c.name: _cpu_percent(cpu0.get(c.name), c.cpu_seconds(), race_wall) for c in group.children}
            cpu["groundstation"] = _cpu_percent(own0, time.process_time(), race_wall)
            timings["race_s"] = round(race_wall, 3)
            land_wall0 = time.monotonic()
            landed = _land_all(link, drones, settings)
            timings["land_s"] = round(time.monotonic() - land_wall0, 3)
        except BaseException:
            # an error or a Ctrl-C: land everyone before the processes stop (a second Ctrl-C cuts this short)
            _land_all(link, drones, settings)
            raise
        finally:
            # Zenoh runs each subscriber's callbacks in a non-daemon thread that ends only when the
            # subscriber or its session is closed: close them on every path, or the interpreter cannot exit.
            if referee is not None:
                referee.stop()
            if tap is not None:
                tap.close()
            crashes = link.crashes()
            link.close()
            for s in (ref_session, session):
                if s is not None:
                    s.close()
        codes = group.stop_all()
        timings["total_s"] = round(time.monotonic() - wall0, 3)
    result = referee.referee.result()
    log = RaceLog(np.asarray(referee.log_t), np.asarray(referee.log_p).reshape(-1, n, 3),
                  np.asarray(referee.log_v).reshape(-1, n, 3), np.asarray(referee.log_a).reshape(-1, n, 3),
                  np.asarray(referee.log_progress).reshape(-1, n), np.asarray(referee.log_attacker, dtype=np.int8))
    logs = []
    for i, name in enumerate(setup.players):
        path = out / f"planner-{drones[i]}-metrics.json"
        pl = PlayerLog(name)
        if path.exists():
            m = json.loads(path.read_text())
            pl.solve_times_s, pl.cpu_times_s, pl.iterations = m["solve_times_s"], m["cpu_times_s"], m["iterations"]
            pl.statuses.update(m["statuses"])
            pl.messages.update(m["messages"])
            pl.guarded = int(m.get("guarded", 0))
            pl.projected = int(m.get("projected", 0))
        logs.append(pl)
    outcome = RaceOutcome(setup, track, rules, result, log, logs, timings.get("race_s", 0.0), grid.attacker0)
    outcome.hil = {"world": options.world, "drones": drones, "crashes": crashes, "landed": landed,
                   "cpu_percent": cpu, "exit_codes": codes, "timings_s": dict(timings),
                   "metrics": _read_metrics(out, drones), "planners_started": planners,
                   "planner_cpu_share": planner_cpu_shares(logs), "referee": referee.timing()}
    if recorder is not None:
        # what recording cost the judging thread (the sample hook, wall s) and what the tap recorded
        hook_s = getattr(recorder, "busy_s", 0.0) - busy0
        outcome.hil["recording"] = {"samples": len(referee.log_t), "sample_hook_s": round(hook_s, 4),
                                    "wire_messages": tap.count}
        recorder.finish(outcome)
    return outcome


def planner_cpu_shares(players: list[PlayerLog]) -> dict[str, float]:
    """Per player (``P<i> <planner>``): its planner's CPU time over its wall time, summed over its solves (1: it
    never waited for a core). A HIL planner shares the machine with the emulator and the onboard processes, which
    run at real-time priority: on 2 cores it gets 0.2-0.4."""
    out = {}
    for i, pl in enumerate(players):
        wall = float(sum(pl.solve_times_s))
        if wall > 0:
            out[f"P{i} {pl.planner}"] = round(float(sum(pl.cpu_times_s)) / wall, 3)
    return out


#: The referee node's judging rate (Hz), also the recording's sample period.
REFEREE_RATE_HZ = 100.0


def _tap(session, recorder, referee: RefereeNode):
    """The recorder's tap on the wire protocol's key space, stamped with the referee's race clock (nothing is
    recorded before ``referee.start()``). The referee's own events are left out: the recorder writes them,
    decoded, on the same topic (``/race/referee/events``)."""
    from groundstation.recording.zenoh_io import HIL_KEYS, ZenohTap

    def clock_ns() -> int:
        return -1 if referee.state is P.RaceState.WAITING else time.monotonic_ns() - referee.race_t0_ns

    return ZenohTap(session, [k for k in HIL_KEYS if k != P.EVENTS_KEY], recorder.write_raw, clock_ns)


def _start_planners(group: ProcessGroup, mesh: Mesh, setup: RaceSetup, drones: list[str], progress, out: Path,
                    nice: int = 0):
    names = []
    for i, planner in enumerate(setup.players):
        listen, connect = mesh.next()
        args = ["--planner", planner, "--drones", *drones, "--index", str(i), "--track", setup.track,
                "--speed", setup.speed, "--progress", *[str(float(s)) for s in progress],
                "--metrics", str(out / f"planner-{drones[i]}-metrics.json"), "--nice", str(nice),
                *Mesh.args(listen, connect), *mesh.config_args(f"planner-{drones[i]}")]
        if setup.laps is not None:
            args += ["--laps", str(setup.laps)]
        if setup.planner_config is not None:
            args += ["--planner-config", setup.planner_config]
        group.python(f"planner-{drones[i]}", "groundstation.planner_node", args)
        names.append(f"planner-{drones[i]}")
    return names


def _dead(group: ProcessGroup) -> bool:
    return any(not c.alive() for c in group.children)


def _to_start(link: DroneLink, drones: list[str], starts: np.ndarray, s: HilRaceSettings,
              group: ProcessGroup) -> None:
    """Arm, take off and fly each drone to its start; wait until all hover there."""
    for d in drones:
        result = link.command(d, P.CommandKind.ARM)
        if result is not P.CommandResult.ACCEPTED:
            raise RaceAborted(f"{d} refused to arm: {result.name}")
    for d in drones:
        result = link.command(d, P.CommandKind.TAKEOFF, target=(0.0, 0.0, s.takeoff_height_m))
        if result is not P.CommandResult.ACCEPTED:
            raise RaceAborted(f"{d} refused to take off: {result.name}")
    link.wait_states(lambda st: st.mode is P.FlightMode.HOVER, s.stage_timeout_s, "every drone to hover after "
                     "takeoff")
    group.check_alive()
    for d, start in zip(drones, starts, strict=True):
        here = link.state[d].p
        duration = max(1.0, 1.875 * float(np.linalg.norm(start - here)) / s.goto_speed_mps)
        result = link.command(d, P.CommandKind.GOTO, target=tuple(float(x) for x in start), duration_s=duration)
        if result is not P.CommandResult.ACCEPTED:
            raise RaceAborted(f"{d} refused to fly to its start: {result.name}")
    targets = dict(zip(drones, starts, strict=True))

    def at_start(d):
        st = link.state[d]
        return (st.mode is P.FlightMode.HOVER and np.linalg.norm(st.p - targets[d]) <= s.start_tolerance_m
                and np.linalg.norm(st.v) <= s.start_speed_mps)

    link.wait_for(lambda: all(link.state[d] is not None and at_start(d) for d in drones), s.stage_timeout_s,
                  "every drone to hover at its start position")
    group.check_alive()


def _watch(link: DroneLink, referee: RefereeNode, drones: list[str], group: ProcessGroup, rules, options,
           settings: HilRaceSettings) -> None:
    """Until the race ends: the referee's verdict, a crash, a drone that left the race or went silent (no state
    for ``state_timeout_s``: a cut link is seen long before Zenoh's lease expires), a dead process."""
    deadline = time.monotonic() + rules.max_race_time_s + 10.0
    next_tick = time.monotonic()
    while not referee.finished:
        time.sleep(0.02)
        if link.crashes():
            referee.finish("crash: " + ", ".join(f"{d} at {v:.2f} m/s" for d, v in link.crashes().items()))
        for d in drones:
            st = link.state[d]
            if st is not None and st.mode not in (P.FlightMode.HOVER, P.FlightMode.TRACKING):
                referee.finish(f"{d} left the race (mode {st.mode.name}, flags {st.flags!r})")
            if d not in link.alive:          # its liveliness token is gone: the drone's Zenoh peer is lost
                referee.finish(f"{d} lost (its liveliness token disappeared)")
            silent = link.silent_s(d)        # the referee must not judge (extrapolate) a stale state for long
            if silent is not None and silent > settings.state_timeout_s:
                referee.finish(f"{d} lost (no state for {silent:.2f} s)")
        dead = [c.name for c in group.children if not c.alive()]
        for i, d in enumerate(drones):   # a dead planner: its drone flies its last reference out, rule NP decides
            if f"planner-{d}" in dead:
                dead.remove(f"planner-{d}")
                referee.planner_lost(i)
        if dead:
            referee.finish("a process died: " + ", ".join(dead))
        if time.monotonic() > deadline:
            referee.finish("wall-clock limit")
        if options.on_tick is not None and time.monotonic() >= next_tick:
            next_tick += 1.0
            options.on_tick(referee, link)
    # let the planners see FINISHED before the drones are told to land
    time.sleep(0.1)


def _land_all(link: DroneLink, drones: list[str], s: HilRaceSettings) -> dict[str, bool]:
    """Tell every airborne drone to land (and an armed one on the ground to disarm), wait until each is OFF;
    which ones made it."""
    for d in drones:
        st = link.state.get(d)
        if st is None:
            continue
        kind = (P.CommandKind.LAND if st.mode in (P.FlightMode.TAKEOFF, P.FlightMode.HOVER, P.FlightMode.TRACKING)
                else P.CommandKind.DISARM if st.mode is P.FlightMode.ARMED else None)
        if kind is not None:
            try:
                link.command(d, kind, timeout=1.0)
            except TimeoutError:
                pass
    landed = {}
    for d in drones:
        try:
            link.wait_for(lambda d=d: link.state[d] is None or link.state[d].mode is P.FlightMode.OFF,
                          s.land_timeout_s, f"{d} to land")
            landed[d] = True
        except TimeoutError:
            landed[d] = False
    return landed


def _cpu_percent(start: float | None, end: float | None, wall: float) -> float | None:
    if start is None or end is None or wall <= 0:
        return None
    return round(100.0 * (end - start) / wall, 1)


def _read_metrics(out: Path, drones: list[str]) -> dict:
    metrics = {}
    for path in sorted(out.glob("*-metrics.json")):
        if path.name.startswith("planner-"):
            continue
        try:
            metrics[path.name.removesuffix("-metrics.json")] = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            pass
    return metrics
