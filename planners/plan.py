"""What a planner sees (:class:`Observation`) and what it answers (:class:`Plan`), and the planner interface.

Times are race-clock seconds. States use the planner model's layout (``planners.dynamics``): a plan is a
timed trajectory of ``K + 1`` knots ``t0 + k dt`` with the piecewise-constant inputs between them, so it can
be sampled exactly at any time in ``[t0, t0 + K dt]`` (:meth:`Plan.sample`).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from planners.dynamics import NX


@dataclass(frozen=True)
class PlayerState:
    """One drone as every player sees it (paper Sec. III-A: full knowledge of states). World ENU, SI."""

    p: np.ndarray         # position (3,), m
    v: np.ndarray         # velocity (3,), m/s
    a: np.ndarray         # acceleration (3,), m/s^2
    progress: float       # theta: arc length along the track, unwrapped across laps, m


@dataclass(frozen=True)
class Observation:
    """The input of one planning step for player ``ego``."""

    t: float                            # race time of the observed state, s
    ego: int                            # index of the planning player in ``players``
    players: tuple[PlayerState, ...]    # one (time trial) or two drones
    attacker: int                       # index of the current attacker (R1), announced by the referee

    @property
    def opponent(self) -> int | None:
        return None if len(self.players) < 2 else 1 - self.ego

    @property
    def ego_is_attacker(self) -> bool:
        return self.attacker == self.ego


class PlanStatus(enum.Enum):
    """How a planning step ended; ``.value`` is the short name, ``describe()`` a sentence."""

    OK = "ok"
    MAX_ITER = "max_iter"
    TIME_LIMIT = "time_limit"
    FALLBACK = "fallback"
    FAILED = "failed"

    @property
    def has_new_plan(self) -> bool:
        """Whether the step produced a new trajectory (converged or not) rather than reusing an old one."""
        return self in (PlanStatus.OK, PlanStatus.MAX_ITER, PlanStatus.TIME_LIMIT)

    def describe(self) -> str:
        return {
            PlanStatus.OK: "converged",
            PlanStatus.MAX_ITER: "stopped at the iteration limit with a feasible plan",
            PlanStatus.TIME_LIMIT: "stopped at the time budget with a feasible plan",
            PlanStatus.FALLBACK: "solve failed: kept the previous plan, shifted",
            PlanStatus.FAILED: "solve failed and there is no previous plan",
        }[self]


@dataclass
class Plan:
    """A planner's answer: its trajectory from ``t0`` and its prediction of the opponent."""

    t0: float                           # time of the knot states[0], s
    dt: float                           # knot spacing, s
    states: np.ndarray                  # (K + 1, 11)
    inputs: np.ndarray                  # (K, 4)
    status: PlanStatus
    opponent: np.ndarray | None = None  # predicted opponent states (K + 1, 11), if the planner makes one
    iterations: int = 0
    solve_time_s: float = 0.0           # wall time of the solve
    cost: float = float("nan")
    message: str = ""
    extras: dict = field(default_factory=dict)
    checked_s: float | None = None      # the planner vouches for the plan this long from t0 (None: all of it)

    @property
    def horizon(self) -> int:
        return self.inputs.shape[0]

    @property
    def t_end(self) -> float:
        return self.t0 + self.horizon * self.dt

    def sample(self, t) -> np.ndarray:
        """Exact planned state(s) at time(s) ``t`` in ``[t0, t_end]`` (clamped there): (11,) or (n, 11)."""
        ts = np.atleast_1d(np.asarray(t, dtype=float))
        rel = np.clip(ts - self.t0, 0.0, self.horizon * self.dt)
        k = np.minimum((rel / self.dt + 1e-9).astype(np.int64), self.horizon - 1)
        tau = (rel - k * self.dt)[:, None]
        x = self.states[k]
        u = self.inputs[k]
        out = np.empty_like(x)
        j, a, v = u[:, 0:3], x[:, 6:9], x[:, 3:6]
        # Exact solution of the chain of integrators under the held input (planners.dynamics.zoh).
        out[:, 0:3] = x[:, 0:3] + tau * (v + tau * (0.5 * a + tau * j / 6.0))
        out[:, 3:6] = v + tau * (a + 0.5 * tau * j)
        out[:, 6:9] = a + tau * j
        tau1 = tau[:, 0]
        out[:, 9] = x[:, 9] + tau1 * (x[:, 10] + 0.5 * tau1 * u[:, 3])
        out[:, 10] = x[:, 10] + tau1 * u[:, 3]
        return out[0] if np.ndim(t) == 0 else out

    def input_at(self, t) -> np.ndarray:
        """The planned input held at time(s) ``t`` (clamped to the horizon)."""
        ts = np.atleast_1d(np.asarray(t, dtype=float))
        k = np.clip(((ts - self.t0) / self.dt + 1e-9).astype(np.int64), 0, self.horizon - 1)
        out = self.inputs[k]
        return out[0] if np.ndim(t) == 0 else out

    def shifted_inputs(self, t0: float, horizon: int, x0: np.ndarray | None = None) -> np.ndarray:
        """Warm start: inputs on the new knots ``t0 + k dt`` that reproduce this plan's accelerations and
        ``v_theta`` at those knots (starting from ``x0``'s, if given); zero past this plan's end.

        Resampling the piecewise-constant inputs directly would misplace every jerk step by the fraction of a
        stage that has elapsed, and the error integrates up the chain; matching the integrated quantities at
        the knots keeps the warm-started trajectory on the old one.
        """
        times = t0 + self.dt * np.arange(horizon + 1)
        inside = times <= self.t_end + 1e-9
        ref = self.sample(np.minimum(times, self.t_end))[:, [6, 7, 8, 10]]
        if x0 is not None:
            ref[0] = x0[[6, 7, 8, 10]]
        out = np.diff(ref, axis=0) / self.dt
        out[~inside[1:]] = 0.0
        return out


class Planner(Protocol):
    """Every planner: ``plan(observation) -> Plan``. Planners keep their own warm start between calls."""

    name: str

    def reset(self) -> None:
        """Forget warm starts (a new race)."""

    def plan(self, obs: Observation) -> Plan:
        """Answer one planning step. Must not raise on a failed solve: return a FALLBACK/FAILED plan."""


def initial_state(player: PlayerState, tangent: np.ndarray, v_theta_max: float) -> np.ndarray:
    """Planner-model state of a drone: progress from the observation, ``v_theta`` from the tangent speed."""
    x = np.zeros(NX)
    x[0:3], x[3:6], x[6:9] = player.p, player.v, player.a
    x[9] = player.progress
    x[10] = float(np.clip(tangent @ player.v, 0.0, v_theta_max))
    return x
