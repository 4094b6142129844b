"""The referee: rules R1-R8 of paper Table I, applied to positions and velocities only.

One implementation serves both forms: the streaming :class:`Referee` a race feeds sample by sample, and the
pure function :func:`judge` that replays a whole recorded trajectory through it.

Progress ``theta`` (arc length, unwrapped) comes from projecting each position on the centre line with the
previous progress as hint; ``theta - start_s`` is the distance past the start line, so lap ``n`` is complete
when it reaches ``n * length``.

* R1/R2 — roles: the starting attacker is given; when the attacker's progress exceeds the defender's by the
  overtake margin, they swap (events ``overtake`` and ``role_switch``).
* R3 — the attacker closer than ``r_col`` to the defender violates.
* R4 — every gate, every lap, must be flown through: crossing its plane within ``gate_window_m`` of its
  progress, inside the frame. Crossing that plane outside the frame, or getting ``gate_window_m`` past the
  gate without having crossed it (flying around it), violates.
* R5 — a player further than the track limit from the centre line violates.
* R6 — a player faster than its role's limit violates; a player who just lost the attacker role is held to
  the defender's limit only ``speed_limit_grace_s`` after the switch.
* R7 — the race ends when a player completes ``laps`` laps (or at ``max_race_time_s``).
* R8 — the winner is the player with most time as defender; a violation (R3-R6) ends the race at once and
  loses it for the offender (both at once: a draw).

Rule thresholds are strict: exactly at a limit is allowed, past it is a violation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from planners.rules import Rules
from planners.track import Track

RULE_REASONS = {"R3": "opponent_collision", "R4": "opponent_gate", "R5": "opponent_track_limit",
                "R6": "opponent_speed_limit", "NP": "opponent_no_valid_plan"}


@dataclass(frozen=True)
class Violation:
    player: int
    rule: str        # "R3" .. "R6", or "NP": left without a valid plan
    t: float
    detail: str

    def to_dict(self) -> dict:
        return {"player": self.player, "rule": self.rule, "t": round(self.t, 4), "detail": self.detail}


#: The finish details of the races the referee ends itself from the states it judges (other than by laps, whose
#: finish names its player): every other finish came from outside, through :meth:`Referee.finish`.
VIOLATION_FINISH = "race ended by a violation"
TIME_LIMIT_FINISH = "race time limit {} s reached"


@dataclass(frozen=True)
class RaceEvent:
    t: float
    kind: str        # start, gate, lap, overtake, role_switch, violation, finish
    player: int | None
    detail: str

    def to_dict(self) -> dict:
        return {"t": round(self.t, 4), "kind": self.kind, "player": self.player, "detail": self.detail}

    @property
    def external_finish(self) -> bool:
        """A finish handed to :meth:`Referee.finish` from outside (a crash, a lost drone, a referee that fell
        behind, a wall-clock limit): not one the referee rules from the states it judges."""
        return (self.kind == "finish" and self.player is None and self.detail != VIOLATION_FINISH
                and not self.detail.startswith(TIME_LIMIT_FINISH.partition("{")[0]))


@dataclass
class RaceResult:
    """A race's verdict. ``winner`` is a player index or None (a draw)."""

    winner: int | None
    reason: str                          # lead_time, opponent_<...>, both_violated, equal_lead_time, ...
    time_as_defender: list[float]
    laps: list[int]
    violations: list[Violation]
    duration: float
    lap_times: list[list[float]]
    overtakes: int
    rule: str | None = None              # the rule whose violation decided the race, if one did
    events: list[RaceEvent] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "winner": self.winner,
            "reason": self.reason,
            "rule": self.rule,
            "time_as_defender": [round(x, 4) for x in self.time_as_defender],
            "laps": list(self.laps),
            "violations": [v.to_dict() for v in self.violations],
            "duration": round(self.duration, 4),
            "lap_times": [[round(x, 4) for x in lt] for lt in self.lap_times],
            "overtakes": self.overtakes,
            "events": [e.to_dict() for e in self.events],
        }


@dataclass
class _GateCheck:
    """A gate occurrence a player must pass: gate index and its progress past the start line, m."""

    gate: int
    at: float


class Referee:
    """Streaming referee: call :meth:`update` with every sample of both players' positions and velocities."""

    def __init__(self, track: Track, rules: Rules, attacker0: int = 0, n_players: int = 2,
                 start_progress: Sequence[float] | None = None):
        if n_players not in (1, 2):
            raise ValueError(f"a race has one or two players, got {n_players}")
        if attacker0 not in range(n_players):
            raise ValueError(f"attacker0 must be a player index, got {attacker0}")
        self.track = track
        self.rules = rules
        self.n = n_players
        self.attacker = attacker0
        self._start_progress = None if start_progress is None else np.asarray(start_progress, dtype=float)
        self.progress = np.zeros(n_players)
        self.time_as_defender = np.zeros(n_players)
        self.violations: list[Violation] = []
        self.events: list[RaceEvent] = []
        self.finished = False
        self.finish_reason = ""
        self.overtakes = 0
        self._t_prev: float | None = None
        self._p_prev: np.ndarray | None = None
        self._demoted_at: dict[int, float] = {}
        self._line_crossings: list[list[float]] = [[] for _ in range(n_players)]
        self._gate_queue: list[list[_GateCheck]] = []
        self.t = 0.0

    # ------------------------------------------------------------------ public
    @property
    def defender(self) -> int | None:
        return None if self.n < 2 else 1 - self.attacker

    def laps_completed(self, player: int) -> int:
        return max(0, len(self._line_crossings[player]) - 1)

    def progress_past_start(self, player: int) -> float:
        return float(self.progress[player] - self.track.start_s)

    def update(self, t: float, p: np.ndarray, v: np.ndarray) -> list[RaceEvent]:
        """Judge the sample at time ``t``: positions ``p`` and velocities ``v``, each (n_players, 3)."""
        if self.finished:
            return []
        p = np.asarray(p, dtype=float).reshape(self.n, 3)
        v = np.asarray(v, dtype=float).reshape(self.n, 3)
        new: list[RaceEvent] = []
        if self._t_prev is None:
            self._first_sample(t, p, new)
            self._t_prev, self._p_prev, self.t = t, p.copy(), t
            self._check_state(t, p, v, new)
            self._finish_if_violated(t, new)
            self.events.extend(new)
            return new
        theta_prev = self.progress.copy()
        for i in range(self.n):
            self.progress[i] = self.track.project(p[i], self.progress[i])
        for i in range(self.n):
            self._check_gates(i, t, self._p_prev[i], p[i], theta_prev[i], new)
            self._count_line_crossings(i, t, theta_prev[i], new)
        self._check_state(t, p, v, new)
        # R8 bookkeeping: the interval since the last sample counts for the defender of that interval.
        if self.n == 2:
            self.time_as_defender[1 - self.attacker] += t - self._t_prev
        if not self._finish_if_violated(t, new):
            self._check_overtake(t, new)
            self._check_finish(t, new)
        self._t_prev, self._p_prev, self.t = t, p.copy(), t
        self.events.extend(new)
        return new

    def no_valid_plan(self, t: float, player: int, detail: str) -> list[RaceEvent]:
        """End the race: ``player`` is left without a valid plan (its last one ran out), which loses it (win
        reason ``opponent_no_valid_plan``; rule "NP", ours — the paper counts it among its win reasons)."""
        if self.finished:
            return []
        new: list[RaceEvent] = []
        self._violate(player, "NP", t, detail, new)
        self._finish_if_violated(t, new)
        self.events.extend(new)
        return new

    def finish(self, t: float, reason: str) -> None:
        """End the race from outside (e.g. the race clock's limit)."""
        if not self.finished:
            self.finished = True
            self.finish_reason = reason
            self.events.append(RaceEvent(t, "finish", None, reason))

    def result(self) -> RaceResult:
        rule = self.violations[0].rule if self.violations else None
        if self.n == 1:
            if self.violations:
                winner, reason = None, "violation"
            else:
                winner, reason = 0, "completed" if self.laps_completed(0) >= self.rules.laps else "not_completed"
        else:
            offenders = {v.player for v in self.violations}
            if len(offenders) == 2:
                winner, reason = None, "both_violated"
            elif len(offenders) == 1:
                (offender,) = offenders
                winner = 1 - offender
                first = next(v for v in self.violations if v.player == offender)
                reason = RULE_REASONS[first.rule]
            else:
                a, b = self.time_as_defender
                if abs(a - b) < 1e-9:
                    winner, reason = None, "equal_lead_time"
                else:
                    winner, reason = (0 if a > b else 1), "lead_time"
        lap_times = [list(np.diff(c)) for c in self._line_crossings]
        return RaceResult(winner, reason, list(map(float, self.time_as_defender)),
                          [self.laps_completed(i) for i in range(self.n)], list(self.violations),
                          float(self.t), lap_times, self.overtakes, rule, list(self.events))

    # ------------------------------------------------------------------ rules
    def _first_sample(self, t: float, p: np.ndarray, new: list[RaceEvent]) -> None:
        track = self.track
        for i in range(self.n):
            if self._start_progress is not None:
                s = track.project(p[i], float(self._start_progress[i]))
            else:
                s = track.project(p[i])
                s = track.start_s + (s - track.start_s + 0.5 * track.length) % track.length - 0.5 * track.length
            self.progress[i] = s
            if s >= track.start_s:  # starting on or past the line: that counts as the lap-0 crossing
                self._line_crossings[i].append(t)
        self._gate_queue = [self._gate_schedule(self.progress[i] - track.start_s, p[i]) for i in range(self.n)]
        role = "" if self.n == 1 else f"; player {self.attacker} starts as attacker"
        new.append(RaceEvent(t, "start", None, f"race start on {track.name}{role}"))

    def _gate_schedule(self, rel0: float, p0: np.ndarray) -> list[_GateCheck]:
        """Gate occurrences still ahead of a player starting at ``p0``, ``rel0`` metres past the start line.

        A gate within ``gate_window_m`` of the start counts only if the player starts before its plane: one it
        starts on or past can no longer be crossed (a crossing goes from before the plane to on or past it).
        """
        track, laps, window = self.track, self.rules.laps, self.rules.gate_window_m
        out = []
        for lap in range(laps):
            for g in track.gates:
                at = (g.s - track.start_s) % track.length + lap * track.length
                if at > rel0 + window or (at > rel0 - window and (p0 - g.center) @ g.normal < 0.0):
                    out.append(_GateCheck(g.index, at))
        return sorted(out, key=lambda c: c.at)

    def _check_gates(self, i: int, t: float, p0: np.ndarray, p1: np.ndarray, theta0: float,
                     new: list[RaceEvent]) -> None:
        queue = self._gate_queue[i]
        rel = self.progress[i] - self.track.start_s
        window = self.rules.gate_window_m
        while queue:
            check = queue[0]
            gate = self.track.gates[check.gate]
            if abs(rel - check.at) <= window:
                d0 = (p0 - gate.center) @ gate.normal
                d1 = (p1 - gate.center) @ gate.normal
                if d0 < 0.0 <= d1:
                    frac = d0 / (d0 - d1)
                    hit = p0 + frac * (p1 - p0)
                    queue.pop(0)
                    lap = int(check.at // self.track.length) + 1
                    if gate.contains(hit):
                        new.append(RaceEvent(t, "gate", i, f"gate {gate.index} passed (lap {lap})"))
                        continue
                    _, w, h = gate.local(hit)
                    self._violate(i, "R4", t, f"crossed gate {gate.index}'s plane outside its frame (lap {lap}, "
                                  f"{w:+.2f} m across, {h:+.2f} m up)", new)
                    return
                return
            if rel > check.at + window:
                queue.pop(0)
                lap = int(check.at // self.track.length) + 1
                self._violate(i, "R4", t, f"missed gate {gate.index} (lap {lap}): passed it without flying "
                              "through", new)
                return
            return

    def _count_line_crossings(self, i: int, t: float, theta0: float, new: list[RaceEvent]) -> None:
        track = self.track
        n_done = len(self._line_crossings[i])  # crossings of the line so far: lap n_done - 1 is complete
        target = track.start_s + n_done * track.length
        if theta0 < target <= self.progress[i]:
            self._line_crossings[i].append(t)
            if n_done >= 1:
                lap_time = t - self._line_crossings[i][-2]
                new.append(RaceEvent(t, "lap", i, f"lap {n_done} completed in {lap_time:.2f} s"))

    def _check_state(self, t: float, p: np.ndarray, v: np.ndarray, new: list[RaceEvent]) -> None:
        track, rules = self.track, self.rules
        for i in range(self.n):
            off = track.distance(p[i], self.progress[i])
            if off > track.track_limit:
                self._violate(i, "R5", t, f"{off:.2f} m from the centre line (limit {track.track_limit} m)", new)
        for i in range(self.n):
            attacker = i == self.attacker
            limit = rules.max_speed(attacker)
            demoted = self._demoted_at.get(i)
            if not attacker and demoted is not None and t - demoted < rules.speed_limit_grace_s:
                limit = rules.max_speed(True)
            speed = float(np.linalg.norm(v[i]))
            if speed > limit:
                role = "attacker" if attacker else "defender"
                self._violate(i, "R6", t, f"speed {speed:.2f} m/s over the {role} limit {limit} m/s", new)
        if self.n == 2:
            gap = float(np.linalg.norm(p[self.attacker] - p[1 - self.attacker]))
            if gap < rules.collision_radius_m:
                self._violate(self.attacker, "R3", t, f"attacker {gap:.2f} m from the defender "
                              f"(r_col {rules.collision_radius_m} m)", new)

    def _check_overtake(self, t: float, new: list[RaceEvent]) -> None:
        if self.n < 2:
            return
        a, d = self.attacker, 1 - self.attacker
        lead = self.progress[a] - self.progress[d]
        if lead > self.rules.overtake_margin_m:
            self.overtakes += 1
            self.attacker = d
            self._demoted_at[a] = t
            new.append(RaceEvent(t, "overtake", a, f"player {a} overtook player {d} (lead {lead:.2f} m)"))
            new.append(RaceEvent(t, "role_switch", d, f"player {d} is now the attacker"))

    def _check_finish(self, t: float, new: list[RaceEvent]) -> None:
        for i in range(self.n):
            if self.laps_completed(i) >= self.rules.laps:
                self.finished = True
                self.finish_reason = f"player {i} completed {self.rules.laps} laps"
                new.append(RaceEvent(t, "finish", i, self.finish_reason))
                return
        if t >= self.rules.max_race_time_s:
            self.finished = True
            self.finish_reason = TIME_LIMIT_FINISH.format(self.rules.max_race_time_s)
            new.append(RaceEvent(t, "finish", None, self.finish_reason))

    def _violate(self, i: int, rule: str, t: float, detail: str, new: list[RaceEvent]) -> None:
        if any(v.player == i for v in self.violations):
            return  # one violation per player is enough to decide
        self.violations.append(Violation(i, rule, t, detail))
        new.append(RaceEvent(t, "violation", i, f"{rule}: {detail}"))

    def _finish_if_violated(self, t: float, new: list[RaceEvent]) -> bool:
        if self.violations and not self.finished:
            self.finished = True
            self.finish_reason = "violation"
            new.append(RaceEvent(t, "finish", None, VIOLATION_FINISH))
            return True
        return False


def judge(track: Track, rules: Rules, t: np.ndarray, p: np.ndarray, v: np.ndarray, attacker0: int = 0,
          start_progress: Sequence[float] | None = None) -> RaceResult:
    """Referee a recorded race: ``t`` (N,), ``p`` and ``v`` (N, n_players, 3), ``attacker0`` the starting attacker.

    Samples after the race has ended (a finish or a violation) are ignored. If the recording ends before the
    race does, the verdict is the one at its last sample.
    """
    t = np.asarray(t, dtype=float)
    p = np.asarray(p, dtype=float)
    v = np.asarray(v, dtype=float)
    if p.ndim != 3 or p.shape[2] != 3 or p.shape != v.shape or p.shape[0] != t.shape[0]:
        raise ValueError(f"expected t (N,), p and v (N, n_players, 3); got {t.shape}, {p.shape}, {v.shape}")
    ref = Referee(track, rules, attacker0, p.shape[1], start_progress)
    for k in range(len(t)):
        ref.update(float(t[k]), p[k], v[k])
        if ref.finished:
            break
    return ref.result()
