"""One race in the fast world: planners, referee and the point-mass world on one simulated clock.

Each world step (100 Hz): the referee judges the current sample; every planner whose turn it is observes the
current state (with the referee's progress and roles) and plans; the plan is handed to the world with the
activation time its execution mode gives (:mod:`sim_hil.execution`); the world steps. Planning is measured
in wall time and in thread CPU time (the latter drives the ``async`` mode).
"""

from __future__ import annotations

import os
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
from threadpoolctl import threadpool_limits

from groundstation.referee import RaceEvent, RaceResult, Referee
from planners.plan import Observation, Plan, PlanStatus, PlayerState
from planners.planner_config import PlannerConfig, load_planner_config
from planners.registry import PlannerContext, make_planner
from planners.rules import Rules, load_rules
from planners.track import Track, load_track
from sim_hil.execution import ExecutionMode, quantise_up
from sim_hil.fast_world import FastWorld, start_grid
from sim_hil.world_config import WorldConfig, load_world_config


@dataclass(frozen=True)
class RaceSetup:
    """Everything that defines a race; the same setup and seed give the same race (sync and delay modes)."""

    players: tuple[str, ...]
    track: str = "lemniscate"
    speed: str = "high"
    mode: ExecutionMode = field(default_factory=lambda: ExecutionMode("sync"))
    seed: int = 0
    swap: bool = False
    laps: int | None = None               # overrides the rules' lap count (R7)
    noise: float | None = None            # overrides the world's input noise, m/s^3
    planner_config: str | None = None     # path; default configs/planner.yaml
    world_config: str | None = None       # path; default configs/world.yaml

    def __post_init__(self):
        if not 1 <= len(self.players) <= 2:
            raise ValueError(f"a race has one or two players, got {len(self.players)}")


@dataclass
class PlayerLog:
    """Per-player planning record."""

    planner: str
    solve_times_s: list[float] = field(default_factory=list)
    cpu_times_s: list[float] = field(default_factory=list)
    iterations: list[int] = field(default_factory=list)
    statuses: Counter = field(default_factory=Counter)
    messages: Counter = field(default_factory=Counter)
    guarded: int = 0          # plans a planner's guard repaired (lmpg: Plan.extras["guarded"])
    projected: int = 0        # ... of which by projecting the policy's reference (Plan.extras["repair"])

    @property
    def failures(self) -> int:
        return self.statuses[PlanStatus.FALLBACK.value] + self.statuses[PlanStatus.FAILED.value]


@dataclass
class RaceLog:
    """Sampled states at every world step: ``t`` (N,), ``p``/``v``/``a`` (N, n, 3), ``progress`` (N, n),
    ``attacker`` (N,), and where plans became active."""

    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    progress: np.ndarray
    attacker: np.ndarray

    def save(self, path: Path) -> None:
        from groundstation.outputs import atomic_path

        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.savez_compressed(fh, t=self.t, p=self.p, v=self.v, a=self.a, progress=self.progress,
                                attacker=self.attacker)

    @classmethod
    def load(cls, path: Path) -> RaceLog:
        with np.load(path) as data:
            return cls(*(data[k] for k in ("t", "p", "v", "a", "progress", "attacker")))


@dataclass
class RaceOutcome:
    setup: RaceSetup
    track: Track
    rules: Rules
    result: RaceResult
    log: RaceLog
    players: list[PlayerLog]
    wall_time_s: float
    attacker0: int
    # the machine's 1-minute load average as the race ended: async mode charges the planners' measured compute,
    # so its results move with the load (the same model and code won 57 % at load ~6 and 82-90 % at ~2)
    machine_load_1min: float = field(default_factory=lambda: round(os.getloadavg()[0], 2))

    @property
    def real_time_factor(self) -> float:
        return self.result.duration / self.wall_time_s if self.wall_time_s > 0 else float("inf")


@dataclass(frozen=True)
class RaceStart:
    """What a race is, once set up (handed to a recorder): start progress per player in m, world step in s."""

    setup: RaceSetup
    track: Track
    rules: Rules
    planner_config: PlannerConfig
    world_config: WorldConfig
    attacker0: int
    start_progress: np.ndarray
    sim_dt_s: float


class RaceRecorderHook(Protocol):
    """What :func:`run_race` tells a recorder (``groundstation.recording.RaceRecorder``). Times are race seconds;
    ``p``, ``v``, ``a`` are (n, 3) in world ENU, SI."""

    def start(self, race: RaceStart) -> None: ...

    def sample(self, t: float, p: np.ndarray, v: np.ndarray, a: np.ndarray, referee: Referee,
               events: list[RaceEvent]) -> None: ...

    def plan(self, t: float, player: int, plan: Plan, wall_s: float, cpu_s: float, activation_s: float) -> None: ...

    def finish(self, outcome: RaceOutcome) -> None: ...


def run_race(setup: RaceSetup, *, on_tick=None, planner_config: PlannerConfig | None = None,
             world_config: WorldConfig | None = None, recorder: RaceRecorderHook | None = None) -> RaceOutcome:
    """Run one race to its end. ``on_tick(t, referee, world, events)`` is called after every step's judging.
    ``recorder`` (optional) sees the setup, every judged sample, every plan and the outcome.

    Numerics run on one BLAS thread: multi-threaded BLAS sums in a varying order, which would make the same
    seed give (slightly) different races, and would hide compute from the thread CPU time async mode uses.
    """
    with threadpool_limits(limits=1):
        return _run_race(setup, on_tick, planner_config, world_config, recorder)


def _run_race(setup: RaceSetup, on_tick, planner_config: PlannerConfig | None,
              world_config: WorldConfig | None, recorder: RaceRecorderHook | None = None) -> RaceOutcome:
    track = load_track(setup.track)
    rules = load_rules(setup.speed)
    if setup.laps is not None:
        from dataclasses import replace

        if setup.laps < 1:
            raise ValueError(f"laps must be >= 1, got {setup.laps}")
        rules = replace(rules, laps=setup.laps)
    pcfg = planner_config or load_planner_config(setup.planner_config)
    wcfg = world_config or load_world_config(setup.world_config)
    n = len(setup.players)
    rng = np.random.default_rng(setup.seed)
    grid = start_grid(track, wcfg.start, rng, n, setup.swap)
    ctx = PlannerContext(track, rules, pcfg, timed=setup.mode.kind == "async")
    planners = [make_planner(name, ctx) for name in setup.players]
    for planner in planners:
        planner.reset()
    limits = pcfg.actuation_limits(rules)
    world = FastWorld(wcfg, limits, grid.states, rng, setup.noise)
    referee = Referee(track, rules, grid.attacker0, n, grid.progress)
    logs = [PlayerLog(name) for name in setup.players]
    period = pcfg.model.replan_period_s
    dt = world.dt
    next_obs = [0.0] * n
    plan_ran_out: list[float | None] = [None] * n  # when each player's last plan ran out, if it has
    max_steps = int(np.ceil(rules.max_race_time_s / dt)) + 2
    buf_t = np.zeros(max_steps)
    buf_x = np.zeros((max_steps, n, 9))
    buf_prog = np.zeros((max_steps, n))
    buf_att = np.zeros(max_steps, dtype=np.int8)
    if recorder is not None:
        recorder.start(RaceStart(setup, track, rules, pcfg, wcfg, grid.attacker0, grid.progress.copy(), dt))
    wall0 = time.perf_counter()
    k = 0
    while True:
        t = world.t
        events: list[RaceEvent] = referee.update(t, world.positions, world.velocities)
        for i in range(n):  # a drone whose last plan ran out flies on nothing: it loses (win reason no valid plan)
            if world.active[i] is None or world.has_valid_plan(i):
                plan_ran_out[i] = None
            elif plan_ran_out[i] is None:
                plan_ran_out[i] = t
            elif t - plan_ran_out[i] >= wcfg.no_plan_timeout_s - 1e-9:
                events += referee.no_valid_plan(t, i, f"no valid plan for {t - plan_ran_out[i]:.2f} s "
                                                      f"({logs[i].statuses.get('failed', 0)} failed planning steps)")
        buf_t[k], buf_x[k], buf_prog[k], buf_att[k] = t, world.states, referee.progress, referee.attacker
        k += 1
        if on_tick is not None:
            on_tick(t, referee, world, events)
        if recorder is not None:
            recorder.sample(t, world.positions, world.velocities, world.accelerations, referee, events)
        if referee.finished or k >= max_steps:
            break
        states = tuple(PlayerState(world.positions[i].copy(), world.velocities[i].copy(),
                                   world.accelerations[i].copy(), float(referee.progress[i])) for i in range(n))
        for i in range(n):
            if t < next_obs[i] - 1e-9:
                continue
            obs = Observation(t, i, states, referee.attacker)
            cpu0, wall_start = time.thread_time(), time.perf_counter()
            plan = planners[i].plan(obs)
            wall = time.perf_counter() - wall_start
            cpu = time.thread_time() - cpu0
            log = logs[i]
            log.solve_times_s.append(wall)
            log.cpu_times_s.append(cpu)
            log.iterations.append(plan.iterations)
            log.statuses[plan.status.value] += 1
            log.guarded += bool(plan.extras.get("guarded", False))
            log.projected += plan.extras.get("repair") == "projection"
            if plan.message and not plan.status.has_new_plan:
                log.messages[plan.message] += 1
            activation = quantise_up(t + setup.mode.activation_delay(i, cpu), dt)
            if recorder is not None:
                recorder.plan(t, i, plan, wall, cpu, activation)
            if plan.status is not PlanStatus.FAILED:
                world.submit(i, plan, activation)
            next_obs[i] = quantise_up(setup.mode.next_observation(t, activation, period), dt)
        world.step()
    wall = time.perf_counter() - wall0
    log = RaceLog(buf_t[:k].copy(), buf_x[:k, :, 0:3].copy(), buf_x[:k, :, 3:6].copy(), buf_x[:k, :, 6:9].copy(),
                  buf_prog[:k].copy(), buf_att[:k].copy())
    outcome = RaceOutcome(setup, track, rules, referee.result(), log, logs, wall, grid.attacker0)
    if recorder is not None:
        recorder.finish(outcome)
    return outcome
