"""The referee (``groundstation/referee.py``): rules R1-R8 of paper Table I on scripted trajectories.

Every trajectory is built from the track geometry and sampled at 100 Hz, so the right verdict follows from the
rule itself: a point ``c(s) + w * side(s) + h * up(s)``, offset from the centre line ``c`` perpendicular to
its tangent, has progress ``s`` (it lies in the normal plane at ``s``) and is ``hypot(w, h)`` from the centre
line there. Expected times, leads and distances are computed from the script, never read back from the referee.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from groundstation.referee import Referee, judge
from planners.rules import load_rules
from planners.track import load_track

DT = 0.01
HIGH = load_rules("high")
LOW = load_rules("low")


@pytest.fixture(scope="module")
def oval():
    return load_track("train_oval")


@pytest.fixture(scope="module")
def lemniscate():
    return load_track("lemniscate")


# ---------------------------------------------------------------------------------------------- scripting
def clock(duration: float) -> np.ndarray:
    """Sample times 0, DT, ..., duration."""
    return DT * np.arange(round(duration / DT) + 1)


def frame(track, s):
    """Unit tangent, horizontal side axis ``z_up x tangent`` (a gate's width axis) and ``tangent x side``."""
    tan = track.tangent(s)
    side = np.cross([0.0, 0.0, 1.0], tan)
    side /= np.linalg.norm(side, axis=-1, keepdims=True)
    return tan, side, np.cross(tan, side)


def integrate(t, speed, s0: float) -> np.ndarray:
    """Progress from a speed profile (scalar or per sample), trapezoid rule, starting at ``s0``."""
    speed = np.broadcast_to(np.asarray(speed, dtype=float), t.shape)
    return s0 + np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(t))])


def path(track, t, s, side=0.0, up=0.0):
    """One player at progress ``s`` (N,), offset ``side``/``up`` metres (scalars, (N,) or functions of s).

    Returns ``(s, p, v)``; ``v`` is the time derivative of ``p`` (central differences).
    """
    s = np.asarray(s, dtype=float)
    w = np.broadcast_to(np.asarray(side(s) if callable(side) else side, dtype=float), s.shape)
    h = np.broadcast_to(np.asarray(up(s) if callable(up) else up, dtype=float), s.shape)
    _, ax_w, ax_h = frame(track, s)
    p = track.position(s) + w[:, None] * ax_w + h[:, None] * ax_h
    return s, p, np.gradient(p, t, axis=0)


def stack(*players):
    """(N, n_players, 3) positions and velocities of several ``path`` results."""
    return np.stack([pl[1] for pl in players], axis=1), np.stack([pl[2] for pl in players], axis=1)


def bump(centre: float, height: float, flat: float = 0.5, ramp: float = 1.0):
    """An offset profile over progress: ``height`` within ``flat`` m of ``centre``, 0 beyond a cosine ramp."""

    def f(s):
        x = np.clip((np.abs(np.asarray(s) - centre) - flat) / ramp, 0.0, 1.0)
        return height * 0.5 * (1.0 + np.cos(np.pi * x))

    return f


def first(mask) -> int:
    """Index of the first True sample (the scenario must have one)."""
    mask = np.asarray(mask)
    assert mask.any(), "scenario error: the condition never holds"
    return int(np.argmax(mask))


def stream(track, rules, t, p, v, attacker0=0, start_progress=None):
    """Feed a Referee sample by sample; return it with the per-sample progress and attacker (until it ends)."""
    ref = Referee(track, rules, attacker0, p.shape[1], start_progress)
    progress, attacker = [], []
    for k in range(len(t)):
        ref.update(float(t[k]), p[k], v[k])
        progress.append(ref.progress.copy())
        attacker.append(ref.attacker)
        if ref.finished:
            break
    return ref, np.array(progress), np.array(attacker)


def top_speed(v, player: int) -> float:
    return float(np.linalg.norm(v[:, player], axis=-1).max())


def events(result, kind):
    return [e for e in result.events if e.kind == kind]


def centre_line_distance(track, points) -> np.ndarray:
    """Distance of each point to the centre line by brute force on a 1 mm grid (independent of projection)."""
    grid = track.position(np.arange(0.0, track.length, 0.001))
    return np.array([np.min(np.linalg.norm(grid - q, axis=1)) for q in np.atleast_2d(points)])


def gate_occurrences(track, laps):
    """(gate index, progress past the start line) of every gate passage of a ``laps``-lap race, in order."""
    occ = [(g.index, (g.s - track.start_s) % track.length + lap * track.length)
           for lap in range(laps) for g in track.gates]
    return sorted(occ, key=lambda x: x[1])


# ---------------------------------------------------------------------------------------------- R1 / R2
@pytest.mark.parametrize("attacker0", [0, 1])
@pytest.mark.parametrize("lead_end, overtakes", [(0.74, False), (0.76, True)])
def test_overtake_needs_the_margin(oval, attacker0, lead_end, overtakes):
    rules = HIGH
    assert rules.overtake_margin_m == 0.75
    t = clock(3.0)
    s_def = 2.0 + 1.5 * t
    lead = np.interp(t, [0.0, 2.5, 3.0], [-1.0, lead_end, lead_end])  # attacker starts 1 m behind
    s_att = s_def + lead
    att = path(oval, t, s_att, up=0.5)  # passes 0.5 m above the defender: never within r_col
    dfd = path(oval, t, s_def)
    players = (att, dfd) if attacker0 == 0 else (dfd, att)
    p, v = stack(*players)
    d = 1 - attacker0
    ref, _, attacker = stream(oval, rules, t, p, v, attacker0)
    res = ref.result()
    assert res.violations == []
    if not overtakes:
        assert events(res, "overtake") == [] and events(res, "role_switch") == []
        assert res.overtakes == 0 and ref.attacker == attacker0 and (attacker == attacker0).all()
        assert res.time_as_defender[d] == pytest.approx(3.0) and res.time_as_defender[attacker0] == 0.0
        assert res.winner == d and res.reason == "lead_time"
        return
    k = first(s_att - s_def > rules.overtake_margin_m)
    (ov,) = events(res, "overtake")
    (sw,) = events(res, "role_switch")
    assert res.overtakes == 1
    assert ov.player == attacker0 and sw.player == d
    assert ov.t == pytest.approx(t[k]) and sw.t == pytest.approx(t[k])
    assert ref.attacker == d and ref.defender == attacker0
    assert (attacker[:k] == attacker0).all() and (attacker[k:] == d).all()
    # R8 bookkeeping: up to the switch the old defender, after it the overtaker.
    assert res.time_as_defender[d] == pytest.approx(t[k])
    assert res.time_as_defender[attacker0] == pytest.approx(3.0 - t[k])


# ---------------------------------------------------------------------------------------------- R3
@pytest.mark.parametrize("attacker0", [0, 1])
@pytest.mark.parametrize("mover", ["attacker", "defender"])
@pytest.mark.parametrize("gap", [0.36, 0.34])
def test_collision_radius_is_the_attackers_responsibility(oval, attacker0, mover, gap):
    rules = HIGH
    assert rules.collision_radius_m == 0.35
    t = clock(1.2)
    s = 5.5 + 1.5 * t  # same progress, stacked vertically: the distance is the height difference
    separation = np.interp(t, [0.0, 0.6], [1.0, gap])
    if mover == "attacker":  # the attacker descends onto the defender
        h_att, h_def = separation, np.zeros_like(t)
    else:  # the defender climbs towards the attacker
        h_att, h_def = np.ones_like(t), 1.0 - separation
    att, dfd = path(oval, t, s, up=h_att), path(oval, t, s, up=h_def)
    p, v = stack(*((att, dfd) if attacker0 == 0 else (dfd, att)))
    res = judge(oval, rules, t, p, v, attacker0)
    d = 1 - attacker0
    gap_true = np.linalg.norm(p[:, 0] - p[:, 1], axis=1)
    if gap > rules.collision_radius_m:
        assert res.violations == []
        assert res.winner == d and res.reason == "lead_time"
        return
    k = first(gap_true < rules.collision_radius_m)
    (viol,) = res.violations  # the defender is never blamed, whoever closed the gap
    assert viol.player == attacker0 and viol.rule == "R3" and viol.t == pytest.approx(t[k])
    assert res.winner == d and res.reason == "opponent_collision" and res.rule == "R3"
    assert res.duration == pytest.approx(t[k])


# ---------------------------------------------------------------------------------------------- R5
@pytest.mark.parametrize("offender", [0, 1])
@pytest.mark.parametrize("direction", ["outward", "up"])
@pytest.mark.parametrize("excess", [-0.01, 0.01])
def test_track_limit(oval, offender, direction, excess):
    rules = HIGH
    limit = oval.track_limit
    assert limit == 2.0
    gate1, gate2 = oval.gates[1].s, oval.gates[2].s
    t = clock(4.5)
    # The offender flies s = 4.0 .. 8.5 at 1 m/s: through gate 1 on the centre line, then drifts off over
    # 2.5 m and stays there; the recording ends before gate 2's plane.
    s_off = 4.0 + 1.0 * t
    assert s_off[-1] < gate2
    offset = limit + excess
    drift = np.interp(s_off, [gate1 + 0.2, gate1 + 2.7], [0.0, offset])
    # The oval runs anticlockwise: the side axis (z x tangent) points inwards.
    off = path(oval, t, s_off, side=-drift) if direction == "outward" else path(oval, t, s_off, up=drift)
    other_s0 = 2.0 if offender == 1 else 6.0  # the attacker 2 m behind, or the defender 2 m ahead
    other = path(oval, t, other_s0 + 1.0 * t)
    p, v = stack(*((off, other) if offender == 0 else (other, off)))
    assert max(top_speed(v, 0), top_speed(v, 1)) < rules.defender_max_speed_mps
    res = judge(oval, rules, t, p, v, attacker0=0)
    # Independently of any projection: the offender ends ``offset`` from the centre line.
    assert centre_line_distance(oval, p[-1, offender])[0] == pytest.approx(offset, abs=1e-3)
    if excess < 0:
        assert res.violations == [] and res.overtakes == 0
        # Player 0 flies through gate 1; player 1 through gate 1 as the offender, else gate 2 ahead of it.
        assert sorted((e.player, e.detail) for e in events(res, "gate")) == [
            (0, "gate 1 passed (lap 1)"), (1, f"gate {1 if offender == 1 else 2} passed (lap 1)")]
        return
    k = first(drift > limit)
    (viol,) = res.violations
    assert viol.player == offender and viol.rule == "R5" and viol.t == pytest.approx(t[k])
    assert res.winner == 1 - offender and res.reason == "opponent_track_limit" and res.rule == "R5"


# ---------------------------------------------------------------------------------------------- R6
@pytest.mark.parametrize("rules", [HIGH, LOW], ids=["high", "low"])
@pytest.mark.parametrize("role", ["attacker", "defender"])
@pytest.mark.parametrize("delta", [-0.01, 0.01])
def test_speed_limit_by_role(oval, rules, role, delta):
    limit = rules.max_speed(role == "attacker")
    t = clock(1.5)
    fast = integrate(t, np.where(t < 0.5, 0.5, limit + delta), 0.0)  # 0.5 m/s, then just under / over the limit
    slow_speed = rules.defender_max_speed_mps - 0.5
    if role == "attacker":
        subject, other = path(oval, t, 1.0 + fast), path(oval, t, 4.0 + slow_speed * t)
    else:
        subject, other = path(oval, t, 4.0 + fast), path(oval, t, 1.0 + slow_speed * t)
    index = 0 if role == "attacker" else 1
    p, v = stack(*((subject, other) if index == 0 else (other, subject)))
    s_att, s_def = (subject[0], other[0]) if index == 0 else (other[0], subject[0])
    assert (s_att - s_def < -1.0).all()  # the attacker stays behind: no overtake, no collision
    res = judge(oval, rules, t, p, v, attacker0=0)
    speed = np.linalg.norm(v[:, index], axis=1)
    if delta < 0:
        assert speed.max() == pytest.approx(limit - 0.01, abs=1e-4)
        assert res.violations == []
        return
    k = first(speed > limit)
    (viol,) = res.violations
    assert viol.player == index and viol.rule == "R6" and viol.t == pytest.approx(t[k])
    assert res.winner == 1 - index and res.reason == "opponent_speed_limit" and res.rule == "R6"


@pytest.mark.parametrize("rules", [HIGH, LOW], ids=["high", "low"])
def test_speed_between_the_limits_is_legal_only_for_the_attacker(oval, rules):
    assert rules.defender_max_speed_mps < rules.attacker_max_speed_mps
    mid = 0.5 * (rules.defender_max_speed_mps + rules.attacker_max_speed_mps)
    t = clock(1.0)
    slow = 0.5 * rules.defender_max_speed_mps
    # Attacker at the in-between speed behind a slow defender: legal.
    p, v = stack(path(oval, t, 1.0 + mid * t), path(oval, t, 4.0 + slow * t))
    assert judge(oval, rules, t, p, v, attacker0=0).violations == []
    # The same speeds with the roles the other way round: the defender (player 0, ahead) is too fast.
    p, v = stack(path(oval, t, 4.0 + mid * t), path(oval, t, 1.0 + slow * t))
    res = judge(oval, rules, t, p, v, attacker0=1)
    assert [(x.player, x.rule, x.t) for x in res.violations] == [(0, "R6", 0.0)]


def _overtake_then_hold(track, rules, duration, after_speed=None, after_from=0.0):
    """Player 0 (attacker, 0.5 m up) at 2.5 m/s passes player 1 (defender, 1.5 m/s); returns t, p, v, t_switch.

    With ``after_speed``, player 0 changes to that speed ``after_from`` s after the switch.
    """
    t_long = clock(duration + 2.0)
    s_def = 2.023 + 1.5 * t_long
    s_att = 1.0 + 2.5 * t_long
    k_sw = first(s_att - s_def > rules.overtake_margin_m)
    t_sw = t_long[k_sw]
    t = clock(duration)
    if after_speed is None:
        s_att = 1.0 + 2.5 * t
    else:
        s_att = integrate(t, np.where(t < t_sw + after_from, 2.5, after_speed), 1.0)
    p, v = stack(path(track, t, s_att, up=0.5), path(track, t, 2.023 + 1.5 * t))
    return t, p, v, t_sw


def test_demoted_defender_keeps_the_attacker_limit_during_the_grace(oval):
    rules = HIGH
    grace = rules.speed_limit_grace_s
    assert rules.defender_max_speed_mps < 2.5 < rules.attacker_max_speed_mps
    _, _, _, t_sw = _overtake_then_hold(oval, rules, 1.0)
    t, p, v, t_sw2 = _overtake_then_hold(oval, rules, t_sw + grace - 0.05)
    assert t_sw2 == t_sw
    res = judge(oval, rules, t, p, v, attacker0=0)
    assert res.overtakes == 1 and events(res, "role_switch")[0].t == pytest.approx(t_sw)
    assert res.violations == []  # 2.5 m/s as the new defender, inside the grace


def test_demoted_defender_is_held_to_the_defender_limit_after_the_grace(oval):
    rules = HIGH
    grace = rules.speed_limit_grace_s
    _, _, _, t_sw = _overtake_then_hold(oval, rules, 1.0)
    t, p, v, _ = _overtake_then_hold(oval, rules, t_sw + grace + 0.3)
    res = judge(oval, rules, t, p, v, attacker0=0)
    assert res.overtakes == 1
    (viol,) = res.violations
    assert viol.player == 0 and viol.rule == "R6"
    assert t_sw + grace - 1e-9 <= viol.t <= t_sw + grace + DT + 1e-9
    assert f"defender limit {rules.defender_max_speed_mps}" in viol.detail
    assert res.winner == 1 and res.reason == "opponent_speed_limit"


def test_grace_gives_the_attacker_limit_not_more(oval):
    rules = HIGH
    _, _, _, t_sw = _overtake_then_hold(oval, rules, 1.0)
    over = rules.attacker_max_speed_mps + 0.01
    t, p, v, _ = _overtake_then_hold(oval, rules, t_sw + 0.8, after_speed=over, after_from=0.3)
    res = judge(oval, rules, t, p, v, attacker0=0)
    k = first(np.linalg.norm(v[:, 0], axis=1) > rules.attacker_max_speed_mps)
    assert t[k] > t_sw  # the violation happens inside the grace
    (viol,) = res.violations
    assert viol.player == 0 and viol.rule == "R6" and viol.t == pytest.approx(t[k])


def test_the_initial_defender_has_no_grace(oval):
    rules = HIGH
    t = clock(0.5)
    p, v = stack(path(oval, t, 1.0 + 1.0 * t), path(oval, t, 4.0 + (rules.defender_max_speed_mps + 0.01) * t))
    res = judge(oval, rules, t, p, v, attacker0=0)
    assert [(x.player, x.rule, x.t) for x in res.violations] == [(1, "R6", 0.0)]


# ---------------------------------------------------------------------------------------------- R4
def _one_player_past_gate(track, gate_index, side=0.0, up=0.0, speed=1.0, before=2.503, after=2.5):
    """One player flying from ``before`` m ahead of a gate to ``after`` m past it, with offsets."""
    g = track.gates[gate_index]
    t = clock((before + after) / speed)
    s, p, v = path(track, t, g.s - before + speed * t, side=side, up=up)
    assert top_speed(v[:, None], 0) < HIGH.attacker_max_speed_mps
    return t, s, p[:, None], v[:, None]


def test_centre_line_lap_passes_every_gate(oval):
    rules = dataclasses.replace(HIGH, laps=1)
    speed = 2.0
    t = clock((oval.length + 1.5) / speed + 0.5)
    s, p, v = path(oval, t, oval.start_s - 1.537 + speed * t)  # starts ~1.5 m behind the start line
    res = judge(oval, rules, t, p[:, None], v[:, None])
    assert res.violations == []
    gates = events(res, "gate")
    assert [e.player for e in gates] == [0] * len(oval.gates)
    assert [e.detail for e in gates] == [f"gate {g.index} passed (lap 1)" for g in oval.gates]
    for e, g in zip(gates, oval.gates, strict=True):
        assert e.t == pytest.approx(t[first(s - oval.start_s >= (g.s - oval.start_s) % oval.length)])


@pytest.mark.parametrize("side", [1.2, -1.2])
def test_detour_around_a_gate_violates(oval, side):
    gate = oval.gates[1]
    assert gate.width == 1.6 and abs(side) > gate.width / 2
    t, s, p, v = _one_player_past_gate(oval, 1, side=bump(gate.s, side, ramp=1.5))
    assert centre_line_distance(oval, p[:, 0]).max() < oval.track_limit  # within the track limit all along
    res = judge(oval, HIGH, t, p, v)
    (viol,) = res.violations
    assert viol.player == 0 and viol.rule == "R4"
    assert "gate 1" in viol.detail and "outside its frame" in viol.detail and f"{side:+.2f} m across" in viol.detail
    assert viol.t == pytest.approx(t[first(s >= gate.s)])
    assert events(res, "gate") == []
    assert res.winner is None and res.reason == "violation" and res.rule == "R4"


def test_flying_over_a_gate_violates(oval):
    gate = oval.gates[2]
    t, s, p, v = _one_player_past_gate(oval, 2, up=bump(gate.s, 1.0, ramp=1.5))
    assert gate.height / 2 < 1.0 < oval.track_limit
    res = judge(oval, HIGH, t, p, v)
    (viol,) = res.violations
    assert viol.rule == "R4" and "gate 2" in viol.detail and "+1.00 m up" in viol.detail
    assert viol.t == pytest.approx(t[first(s >= gate.s)])


@pytest.mark.parametrize("axis", ["side", "up"])
@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("excess", [-0.01, 0.01])
def test_gate_frame_edges(oval, axis, sign, excess):
    gate = oval.gates[1]
    half = (gate.width if axis == "side" else gate.height) / 2
    offset = bump(gate.s, sign * (half + excess), ramp=1.5)
    t, s, p, v = _one_player_past_gate(oval, 1, **{axis: offset})
    res = judge(oval, HIGH, t, p, v)
    if excess < 0:
        assert res.violations == []
        (e,) = events(res, "gate")
        assert e.detail == "gate 1 passed (lap 1)" and e.t == pytest.approx(t[first(s >= gate.s)])
    else:
        (viol,) = res.violations
        assert viol.rule == "R4" and "gate 1" in viol.detail
        assert events(res, "gate") == []


def test_gate_skipped_across_a_gap_in_the_recording(oval):
    """A detour seen only before and after the gate (samples lost in between) is still a missed gate."""
    gate = oval.gates[1]
    t, s, p, v = _one_player_past_gate(oval, 1, side=bump(gate.s, 1.2, flat=1.0, ramp=1.2))
    keep = (s < gate.s - 0.6) | (s > gate.s + 1.3)
    res = judge(oval, HIGH, t[keep], p[keep], v[keep])
    (viol,) = res.violations
    assert viol.rule == "R4" and "gate 1" in viol.detail


@pytest.mark.parametrize("behind", [-0.3, 0.0, 0.3, 1.5])
def test_start_near_the_start_gate_is_legal(oval, behind):
    """A start on the start line (where gate 0 sits), or just past it, requires no gate already behind the
    player; a start behind it requires the gate. Either way no R4, and the lap counts from the line."""
    rules = dataclasses.replace(HIGH, laps=1)
    t = clock((oval.length + behind) / 2.0 + 0.2)
    _, p, v = path(oval, t, oval.start_s - behind + 2.0 * t)
    res = judge(oval, rules, t, p[:, None], v[:, None])
    assert res.violations == [] and res.reason == "completed" and res.laps == [1]
    assert res.lap_times[0] == pytest.approx([(oval.length - max(0.0, -behind)) / 2.0], abs=DT + 1e-9)
    passed = [e.detail for e in events(res, "gate")]
    expect = [f"gate {g} passed (lap 1)" for g, at in gate_occurrences(oval, 1) if at > -behind]
    assert passed == expect


# ---------------------------------------------------------------------------------------------- R7 / R8
def test_full_race_finishes_after_the_laps(oval):
    rules = HIGH
    speed = 1.8
    assert rules.laps == 5 and speed < rules.defender_max_speed_mps
    L = oval.length
    t = clock((rules.laps * L + 0.5) / speed + 1.0)  # the recording goes on 1 s past the finish
    att = path(oval, t, -1.5 + speed * t)  # start grid: attacker 1.5 m, defender 0.5 m behind the line
    dfd = path(oval, t, -0.5 + speed * t)
    p, v = stack(att, dfd)
    res = judge(oval, rules, t, p, v, attacker0=0)
    k = first(dfd[0] >= rules.laps * L)  # the defender completes the laps first
    assert res.violations == []
    assert res.duration == pytest.approx(t[k])
    fin = res.events[-1]
    assert fin.kind == "finish" and fin.player == 1 and fin.t == pytest.approx(t[k])
    assert res.events[0].kind == "start"
    assert res.laps == [int(att[0][k] // L), rules.laps] == [rules.laps - 1, rules.laps]
    for i, lt in enumerate(res.lap_times):
        assert len(lt) == res.laps[i]
        assert np.allclose(lt, L / speed, atol=DT + 1e-9)
    assert [e.detail for e in events(res, "lap") if e.player == 1] == [
        f"lap {n} completed in {lt:.2f} s" for n, lt in enumerate(res.lap_times[1], start=1)]
    # Every gate occurrence each player reached, in order; none at the finish line itself.
    for i, pl in enumerate((att, dfd)):
        expect = [g for g, at in gate_occurrences(oval, rules.laps) if at <= pl[0][k]]
        got = [int(e.detail.split()[1]) for e in events(res, "gate") if e.player == i]
        assert got == expect
    assert len(events(res, "gate")) == 2 * rules.laps * len(oval.gates)
    # R8: no overtake, so the defender was defender all race.
    assert sum(res.time_as_defender) == pytest.approx(res.duration)
    assert res.time_as_defender == pytest.approx([0.0, t[k]])
    assert res.winner == 1 and res.reason == "lead_time" and res.rule is None


@pytest.mark.parametrize("push_at, winner", [(1.0, 0), (12.0, 1)])
def test_winner_has_most_time_as_defender(oval, push_at, winner):
    """The overtaker finishes first either way; it wins only if it overtook early enough (R8, not R7)."""
    rules = dataclasses.replace(HIGH, laps=2)
    L = oval.length
    t = clock(25.0)
    speed_att = np.where((t >= push_at) & (t < push_at + 2.7), 2.6, 1.8)  # a 2.7 s push at 2.6 m/s
    s_att = integrate(t, speed_att, -1.5)
    s_def = -0.5 + 1.8 * t
    p, v = stack(path(oval, t, s_att, up=0.5), path(oval, t, s_def))
    res = judge(oval, rules, t, p, v, attacker0=0)
    k_sw = first(s_att - s_def > rules.overtake_margin_m)
    k_end = first(s_att >= rules.laps * L)
    assert t[k_sw] + rules.speed_limit_grace_s > push_at + 2.7  # back to 1.8 m/s within the grace
    assert res.violations == [] and res.overtakes == 1
    assert events(res, "overtake")[0].t == pytest.approx(t[k_sw])
    assert res.events[-1].kind == "finish" and res.events[-1].player == 0
    assert res.duration == pytest.approx(t[k_end])
    assert res.laps == [rules.laps, int(s_def[k_end] // L)]
    assert res.time_as_defender == pytest.approx([t[k_end] - t[k_sw], t[k_sw]])
    assert sum(res.time_as_defender) == pytest.approx(res.duration)
    assert res.winner == winner and res.reason == "lead_time"


def test_a_violation_ends_the_race_at_once(oval):
    rules = HIGH
    t = clock(3.5)
    # Defender (player 1) drifts off the track (outwards) at 2.3 s; the attacker would speed from 2.6 s on.
    s_def = 5.4 + 0.8 * t
    drift = np.interp(t, [0.0, 0.5, 2.5], [0.0, 0.0, 2.2])
    dfd = path(oval, t, s_def, side=-drift)
    att = path(oval, t, integrate(t, np.where(t < 2.6, 0.8, rules.attacker_max_speed_mps + 1.0), 1.4))
    p, v = stack(att, dfd)
    assert top_speed(v, 1) < rules.defender_max_speed_mps
    k = first(drift > oval.track_limit)
    assert 0.5 < t[k] < 2.5
    res = judge(oval, rules, t, p, v, attacker0=0)
    assert [(x.player, x.rule) for x in res.violations] == [(1, "R5")]
    assert res.violations[0].t == pytest.approx(t[k]) and res.duration == pytest.approx(t[k])
    assert res.events[-1].kind == "finish" and res.events[-1].t == pytest.approx(t[k])
    assert max(e.t for e in res.events) == pytest.approx(t[k])
    assert res.winner == 0 and res.reason == "opponent_track_limit" and res.rule == "R5"
    assert sum(res.time_as_defender) == pytest.approx(t[k])
    # The streaming referee ignores whatever comes after.
    ref, _, _ = stream(oval, rules, t, p, v)
    before = ref.result().to_dict()
    for j in range(k + 1, len(t)):
        assert ref.update(float(t[j]), p[j], v[j]) == []
    assert ref.result().to_dict() == before == res.to_dict()


def test_race_time_limit(oval):
    rules = dataclasses.replace(HIGH, max_race_time_s=1.5)
    t = clock(3.0)
    p, v = stack(path(oval, t, -1.5 + 1.5 * t), path(oval, t, -0.5 + 1.5 * t))
    res = judge(oval, rules, t, p, v, attacker0=0)
    k = first(t >= rules.max_race_time_s)
    fin = res.events[-1]
    assert fin.kind == "finish" and fin.player is None and "time limit" in fin.detail
    assert res.duration == pytest.approx(t[k]) and res.laps == [0, 0]
    assert res.winner == 1 and res.reason == "lead_time"
    assert res.time_as_defender == pytest.approx([0.0, t[k]])


@pytest.mark.parametrize("rule", ["R5", "R6"])
def test_both_violating_at_the_same_sample_is_a_draw(oval, rule):
    rules = HIGH
    t = clock(2.5)
    s_att, s_def = 1.2 + 1.0 * t, 5.4 + 1.0 * t  # both clear of the gates until the violation
    if rule == "R5":
        off = np.interp(t, [0.0, 0.5, 2.0], [0.0, 0.0, 2.1])  # the same drift for both, over time
        att = path(oval, t, s_att, side=-off)
        dfd = path(oval, t, s_def, up=off)
        k0 = k1 = first(off > oval.track_limit)
        assert top_speed(stack(att, dfd)[1], 1) < rules.defender_max_speed_mps
    else:
        att = path(oval, t, integrate(t, np.where(t < 0.8, 1.0, rules.attacker_max_speed_mps + 0.05), 1.2))
        dfd = path(oval, t, integrate(t, np.where(t < 0.8, 1.0, rules.defender_max_speed_mps + 0.05), 5.4))
        k0 = first(np.linalg.norm(att[2], axis=1) > rules.attacker_max_speed_mps)
        k1 = first(np.linalg.norm(dfd[2], axis=1) > rules.defender_max_speed_mps)
    assert k0 == k1  # the scenario: both cross their limit at the same sample
    p, v = stack(att, dfd)
    res = judge(oval, rules, t, p, v, attacker0=0)
    assert sorted((x.player, x.rule, x.t) for x in res.violations) == [(0, rule, t[k0]), (1, rule, t[k0])]
    assert res.overtakes == 0 and res.winner is None and res.reason == "both_violated"
    assert res.duration == pytest.approx(t[k0])


def test_one_sample_race_is_an_equal_lead_time_draw(oval):
    t = clock(0.0)
    p = np.stack([oval.position(-1.5), oval.position(-0.5)])[None]
    res = judge(oval, HIGH, t, p, np.zeros_like(p))
    assert res.winner is None and res.reason == "equal_lead_time" and res.time_as_defender == [0.0, 0.0]


# ---------------------------------------------------------------------------------------------- progress, laps
@pytest.mark.parametrize("side", [0.0, 0.5, -0.5])
def test_lemniscate_progress_and_laps_through_the_self_crossing(lemniscate, side):
    track = lemniscate
    rules = dataclasses.replace(HIGH, laps=2)
    L, speed = track.length, 1.8
    t = clock((2 * L + 1.0) / speed + 0.3)
    s, p, v = path(track, t, -1.0 + speed * t, side=side)
    assert top_speed(v[:, None], 0) < rules.attacker_max_speed_mps  # faster on the outside of the turns
    ref, progress, _ = stream(track, rules, t, p[:, None], v[:, None])
    res = ref.result()
    n = len(progress)
    k_end = first(s >= 2 * L)
    assert n == k_end + 1 and ref.finished
    # Progress stays on the branch being flown, lap after lap, and unwrapped.
    assert np.abs(progress[:, 0] - s[:n]).max() < 1e-6
    # Near the self-crossing the other branch is the nearer (for an offset point) or as near: a global
    # projection would jump to it, so this checks the branch-keeping for real.
    near = np.linalg.norm(p[:n, :2], axis=1) < 0.8  # the centre line crosses itself at the origin
    assert near.sum() >= 4 * 2  # the crossing is flown twice a lap
    if side != 0.0:
        jumps = [abs(((track.project(q) - si) + L / 2) % L - L / 2) for q, si in zip(p[:n][near], s[:n][near],
                                                                                      strict=True)]
        assert max(jumps) > 5.0
    assert res.violations == [] and res.reason == "completed" and res.laps == [2]
    assert np.allclose(res.lap_times[0], L / speed, atol=DT + 1e-9)
    expect = [f"gate {g} passed (lap {1 + int(at // L)})" for g, at in gate_occurrences(track, 2)]
    assert [e.detail for e in events(res, "gate")] == expect


def test_two_players_meeting_at_the_lemniscate_crossing(lemniscate):
    """Both branches reach the crossing at once: neither progress may jump to the other's branch."""
    track = lemniscate
    t = clock(2.5)
    half = track.length / 2  # the figure eight is symmetric: the other branch passes the crossing half a lap on
    s0, s1 = 5.5 + 1.5 * t, 5.5 + half + 1.5 * t
    att, dfd = path(track, t, s0), path(track, t, s1, up=0.5)
    p, v = stack(att, dfd)
    assert np.linalg.norm(p[:, 0] - p[:, 1], axis=1).min() < 0.6  # they do meet
    ref, progress, attacker = stream(track, HIGH, t, p, v, attacker0=0, start_progress=[5.5, 5.5 + half])
    res = ref.result()
    assert np.abs(progress - np.stack([s0, s1], axis=1)).max() < 1e-6
    assert res.violations == [] and res.overtakes == 0 and (attacker == 0).all()
    assert res.time_as_defender == pytest.approx([0.0, 2.5])


def test_start_grid_behind_the_line_counts_laps_from_the_line(oval):
    """Without a progress hint a start shortly behind the line is behind it (not almost a lap ahead)."""
    rules = dataclasses.replace(HIGH, laps=1)
    t = clock(2.0)
    p, v = stack(path(oval, t, -1.5 + 1.5 * t), path(oval, t, -0.5 + 1.5 * t))
    ref, progress, _ = stream(oval, rules, t, p, v)
    assert progress[0] == pytest.approx([oval.start_s - 1.5, oval.start_s - 0.5], abs=1e-6)
    assert ref.laps_completed(0) == ref.laps_completed(1) == 0
    assert ref.result().lap_times == [[], []] and ref.result().violations == []


# ---------------------------------------------------------------------------------------------- time trial
@pytest.mark.parametrize("behind", [0.0, 1.5])
def test_time_trial(lemniscate, behind):
    track = lemniscate
    rules = dataclasses.replace(HIGH, laps=2)
    speed = 2.5
    L = track.length
    t = clock((2 * L + behind) / speed + 0.5)
    s, p, v = path(track, t, track.start_s - behind + speed * t)
    res = judge(track, rules, t, p[:, None], v[:, None])
    k = first(s - track.start_s >= 2 * L)
    assert res.winner == 0 and res.reason == "completed" and res.violations == []
    assert res.laps == [2] and res.duration == pytest.approx(t[k])
    assert np.allclose(res.lap_times[0], L / speed, atol=DT + 1e-9)
    assert res.time_as_defender == [0.0] and res.overtakes == 0
    assert events(res, "overtake") == [] and "attacker" not in res.events[0].detail
    expect = [g for g, at in gate_occurrences(track, 2) if at > -behind]
    assert [int(e.detail.split()[1]) for e in events(res, "gate")] == expect
    assert res.events[-1].kind == "finish" and res.events[-1].player == 0


def test_time_trial_not_completed_and_violated(oval):
    rules = dataclasses.replace(HIGH, laps=1)
    t = clock(2.0)
    _, p, v = path(oval, t, -1.5 + 1.5 * t)
    res = judge(oval, rules, t, p[:, None], v[:, None])
    assert res.winner == 0 and res.reason == "not_completed" and res.laps == [0] and res.violations == []
    # The rules still apply to a lone player.
    _, p, v = path(oval, t, 5.5 + 1.0 * t, up=np.interp(t, [0.0, 1.5], [0.0, 2.1]))
    res = judge(oval, rules, t, p[:, None], v[:, None])
    assert [(x.player, x.rule) for x in res.violations] == [(0, "R5")]
    assert res.winner is None and res.reason == "violation" and res.rule == "R5"


# ---------------------------------------------------------------------------------------------- interface
def test_judge_equals_streaming_and_to_dict(oval):
    rules = dataclasses.replace(HIGH, laps=1)
    t = clock(4.0)
    lead = np.interp(t, [0.0, 3.0], [-1.0, 1.2])
    s_def = -0.5 + 1.5 * t
    p, v = stack(path(oval, t, s_def + lead, up=0.5), path(oval, t, s_def))
    res = judge(oval, rules, t, p, v)
    ref, _, _ = stream(oval, rules, t, p, v)
    d = res.to_dict()
    assert ref.result().to_dict() == d
    assert set(d) == {"winner", "reason", "rule", "time_as_defender", "laps", "violations", "duration",
                      "lap_times", "overtakes", "events"}
    assert d["overtakes"] == 1 and d["winner"] in (0, 1) and d["violations"] == []
    assert [e["kind"] for e in d["events"] if e["kind"] in ("overtake", "role_switch")] == ["overtake", "role_switch"]


def test_invalid_input_is_rejected(oval):
    t = clock(0.1)
    p = np.zeros((len(t), 2, 3))
    with pytest.raises(ValueError):
        judge(oval, HIGH, t, p, p[:, :, :2])
    with pytest.raises(ValueError):
        judge(oval, HIGH, t[:-1], p, p)
    with pytest.raises(ValueError):
        judge(oval, HIGH, t, np.zeros((len(t), 3, 3)), np.zeros((len(t), 3, 3)))
    with pytest.raises(ValueError):
        Referee(oval, HIGH, attacker0=2)
    with pytest.raises(ValueError):
        Referee(oval, HIGH, attacker0=1, n_players=1)
