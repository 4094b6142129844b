"""Statistics of tournaments: win rates with their uncertainty, against the 50 % of two equal planners."""

from __future__ import annotations

import math
from dataclasses import dataclass

from scipy.stats import binomtest


def wilson_interval(wins: float, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``wins / n`` (a draw counts half a win)."""
    if n <= 0:
        return (0.0, 1.0)
    from scipy.stats import norm

    z = float(norm.ppf(0.5 + confidence / 2.0))
    p = wins / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def binomial_p_value(wins: int, n: int, p: float = 0.5) -> float:
    """Two-sided exact binomial test of ``wins`` successes in ``n`` against success probability ``p``."""
    if n <= 0:
        return 1.0
    return float(binomtest(int(wins), int(n), p, alternative="two-sided").pvalue)


@dataclass(frozen=True)
class WinRate:
    """Player A's record against player B: ``wins`` of A, ``losses``, ``draws`` over ``n`` races."""

    wins: int
    losses: int
    draws: int

    @property
    def n(self) -> int:
        return self.wins + self.losses + self.draws

    @property
    def rate(self) -> float:
        """Draws count half."""
        return (self.wins + 0.5 * self.draws) / self.n if self.n else float("nan")

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.wins + 0.5 * self.draws, self.n)

    @property
    def p_value(self) -> float:
        """Two-sided binomial test against 50 %, draws left out (a draw favours neither)."""
        return binomial_p_value(self.wins, self.wins + self.losses)

    def to_dict(self) -> dict:
        lo, hi = self.interval
        return {"wins": self.wins, "losses": self.losses, "draws": self.draws, "n": self.n,
                "win_rate": round(self.rate, 4) if self.n else None,
                "ci95": [round(lo, 4), round(hi, 4)], "p_value_vs_50pct": round(self.p_value, 6)}
