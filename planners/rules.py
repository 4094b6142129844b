"""The racing rules' numbers (paper Table I), per speed setting: ``load_rules("low" | "high" | path)``.

The referee (``groundstation/referee.py``) enforces them; planners read them because every player knows the
rules (paper Sec. III-A): its speed limit by role and the collision radius it must keep as attacker. The
track limit (R5) belongs to the track file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import configs
from planners.config import load_config, require


@dataclass(frozen=True)
class Rules:
    """Rule numbers, SI units. Field comments name the rule of Table I each serves."""

    speed: str                     # name of the speed setting ("low", "high", ...)
    overtake_margin_m: float       # R2: the attacker must lead by this much for a valid overtake
    collision_radius_m: float      # R3: r_col, the distance the attacker must keep from the defender
    attacker_max_speed_mps: float  # R6
    defender_max_speed_mps: float  # R6
    speed_limit_grace_s: float     # R6: after a role switch, the new defender's limit applies only after this
    laps: int                      # R7: the race ends when a player completes this many laps
    max_race_time_s: float         # R7: a race still running then ends, judged by time as defender (R8)
    gate_window_m: float           # R4: a gate counts if crossed within this progress distance of it

    def __post_init__(self):
        require(self.overtake_margin_m > 0, "overtake_margin_m", "must be positive")
        require(self.collision_radius_m > 0, "collision_radius_m", "must be positive")
        require(self.defender_max_speed_mps > 0, "defender_max_speed_mps", "must be positive")
        require(self.attacker_max_speed_mps >= self.defender_max_speed_mps, "attacker_max_speed_mps",
                "must be at least the defender's limit")
        require(self.speed_limit_grace_s >= 0, "speed_limit_grace_s", "must be >= 0")
        require(self.laps >= 1, "laps", "must be at least 1")
        require(self.max_race_time_s > 0, "max_race_time_s", "must be positive")
        require(self.gate_window_m > 0, "gate_window_m", "must be positive")

    def max_speed(self, attacker: bool) -> float:
        """R6 speed limit of a player in the given role, m/s."""
        return self.attacker_max_speed_mps if attacker else self.defender_max_speed_mps


def load_rules(name_or_path: str | Path = "high") -> Rules:
    """Rules of a speed setting by name (``configs/rules/<name>.yaml``) or from a file."""
    return load_config(Rules, configs.resolve("rules", name_or_path))
