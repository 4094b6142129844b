"""The fast world: both drones as point masses (the planner model) in one process, stepped at 100 Hz.

Each drone's plant is the triple integrator ``[p, v, a]`` driven by jerk, integrated exactly over a step;
its jerk comes from the low-level tracker (:mod:`sim_hil.tracker`) following the drone's active plan, plus
optional Gaussian input noise. A drone whose plan has run out (or that never had one) gets no new input
(zero jerk) and drifts, as in the paper. Plans arrive with an activation time (see
:mod:`sim_hil.execution`) and take effect at the first step at or after it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planners.dynamics import ActuationLimits
from planners.plan import Plan
from planners.track import Track
from sim_hil.tracker import NXT, LinearMPCTracker, translational_zoh
from sim_hil.world_config import StartSettings, WorldConfig


@dataclass(frozen=True)
class StartGrid:
    """Initial plant states (n, 9) (at rest), the starting attacker, and each start's progress hint."""

    states: np.ndarray
    attacker0: int
    progress: np.ndarray


def start_grid(track: Track, start: StartSettings, rng: np.random.Generator, n_players: int = 2,
               swap: bool = False) -> StartGrid:
    """Draw the starts: the attacker's and the defender's points behind the start line, each jittered
    uniformly in a ball of ``start.radius_m``. Player 0 is the attacker unless ``swap``, which exchanges
    roles and start positions (the same draw). A single player starts at the attacker's point.
    """
    spec = track.spec.start
    behind = {
        "attacker": spec.attacker_behind if spec.attacker_behind is not None else start.attacker_behind_m,
        "defender": spec.defender_behind if spec.defender_behind is not None else start.defender_behind_m,
    }
    points = {}
    for role in ("attacker", "defender"):  # fixed draw order: the same seed gives the same two points
        s = track.start_s - behind[role]
        direction = rng.normal(size=3)
        direction /= max(np.linalg.norm(direction), 1e-12)
        radius = start.radius_m * rng.uniform() ** (1.0 / 3.0)
        points[role] = (track.position(s) + radius * direction, s)
    roles = ["attacker", "defender"][:n_players]
    if swap and n_players == 2:
        roles = roles[::-1]
    states = np.zeros((n_players, NXT))
    progress = np.zeros(n_players)
    for i, role in enumerate(roles):
        states[i, 0:3], progress[i] = points[role]
    return StartGrid(states, roles.index("attacker"), progress)


class FastWorld:
    """Point-mass plants, trackers and plan activation for ``n`` drones; ``step()`` advances one ``sim_dt_s``."""

    def __init__(self, config: WorldConfig, limits: ActuationLimits, initial_states: np.ndarray,
                 rng: np.random.Generator, input_noise_std: float | None = None):
        self.config = config
        self.dt = config.sim_dt_s
        self.states = np.array(initial_states, dtype=float).reshape(-1, NXT)
        self.n = self.states.shape[0]
        self.t = 0.0
        self.steps = 0
        self.rng = rng
        self.noise = config.input_noise_std if input_noise_std is None else input_noise_std
        self._a, self._b = translational_zoh(self.dt)
        self.trackers = [LinearMPCTracker(config.tracker, limits) for _ in range(self.n)]
        self.active: list[Plan | None] = [None] * self.n
        self.pending: list[list[tuple[float, Plan]]] = [[] for _ in range(self.n)]
        self.last_jerk = np.zeros((self.n, 3))
        self.drift_steps = np.zeros(self.n, dtype=int)

    def submit(self, player: int, plan: Plan, activation_time: float) -> None:
        """Queue a plan to take effect at ``activation_time`` (race seconds)."""
        self.pending[player].append((activation_time, plan))
        self.pending[player].sort(key=lambda item: item[0])

    def has_valid_plan(self, player: int) -> bool:
        plan = self.active[player]
        return plan is not None and self.t < plan.t_end - 1e-9

    def step(self) -> None:
        t = self.t
        for i in range(self.n):
            queue = self.pending[i]
            while queue and queue[0][0] <= t + 1e-9:
                self.active[i] = queue.pop(0)[1]
            if self.has_valid_plan(i):
                jerk = self.trackers[i].command(self.states[i], self.active[i], t)
            else:
                jerk = np.zeros(3)  # no plan: no new input, the drone drifts
                self.drift_steps[i] += 1
            if self.noise > 0.0:
                jerk = jerk + self.rng.normal(scale=self.noise, size=3)
            self.last_jerk[i] = jerk
            self.states[i] = self._a @ self.states[i] + self._b @ jerk
        self.steps += 1
        self.t = self.steps * self.dt

    @property
    def positions(self) -> np.ndarray:
        return self.states[:, 0:3]

    @property
    def velocities(self) -> np.ndarray:
        return self.states[:, 3:6]

    @property
    def accelerations(self) -> np.ndarray:
        return self.states[:, 6:9]
