"""Execution modes of the fast world (paper Sec. VI, design.md §7): when a plan computed from the state at
``t_obs`` becomes active, and when its planner observes next.

* ``sync``  — the clock stops while planners compute: a plan is active at ``t_obs``.
* ``delay`` — as ``sync``, but player ``i``'s plan becomes active a fixed ``delay[i]`` seconds later.
* ``async`` — a plan becomes active ``c`` seconds after ``t_obs``, ``c`` its measured compute time (thread CPU
  time, times ``compute_scale`` for slower target hardware); the planner observes again when it is done, but
  not more often than its replanning period.

Times are quantised to the world's step: a plan is picked up at the first step at or after its activation
time, and observations happen at steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass(frozen=True)
class ExecutionMode:
    kind: str                                  # "sync" | "delay" | "async"
    delays_s: tuple[float, ...] = field(default=(0.0, 0.0))
    compute_scale: float = 1.0

    def __post_init__(self):
        if self.kind not in ("sync", "delay", "async"):
            raise ValueError(f"execution mode must be sync, delay or async, got {self.kind!r}")
        if any(d < 0 for d in self.delays_s):
            raise ValueError(f"delays must be >= 0 s, got {self.delays_s}")
        if self.compute_scale <= 0:
            raise ValueError(f"compute scale must be positive, got {self.compute_scale}")

    def activation_delay(self, player: int, compute_time_s: float) -> float:
        """Seconds between the observation and the plan taking effect."""
        if self.kind == "sync":
            return 0.0
        if self.kind == "delay":
            return self.delays_s[player] if player < len(self.delays_s) else 0.0
        return compute_time_s * self.compute_scale

    def next_observation(self, t_obs: float, activation: float, period: float) -> float:
        """When the planner observes again."""
        if self.kind == "async":
            return max(activation, t_obs + period)
        return t_obs + period


def quantise_up(t: float, dt: float) -> float:
    """The first multiple of ``dt`` at or after ``t`` (with a tolerance for rounding)."""
    return math.ceil(t / dt - 1e-9) * dt
