"""Tracks: spline geometry against independent computations, projection, and the file contract."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from scipy.interpolate import CubicSpline

import configs
from planners.config import ConfigError
from planners.track import load_track, track_from_mapping

PAPER_TRACKS = ("lemniscate", "lissajous", "lemniscate3d", "trefoil")
TRAIN_TRACKS = tuple(n for n in configs.available("tracks") if n.startswith("train_"))

OVAL = {
    "name": "oval",
    "waypoints": [[3.0, 0.0, 1.5], [0.0, 2.0, 1.5], [-3.0, 0.0, 1.5], [0.0, -2.0, 1.5]],
    "gates": [{"s": 0.0, "width": 1.6, "height": 1.6}, {"s": 0.5, "width": 1.6, "height": 1.6}],
    "track_limit": 2.0,
    "start": {"s": 0.0},
}


def test_shipped_tracks_are_the_papers_four_and_four_training_tracks():
    names = configs.available("tracks")
    assert set(PAPER_TRACKS) <= set(names)
    assert len(TRAIN_TRACKS) == 4


@pytest.mark.parametrize("name", configs.available("tracks"))
def test_shipped_tracks_fit_the_arena(name):
    track = load_track(name)
    p = track.position(np.linspace(0.0, track.length, 2000))
    assert np.all(np.abs(p[:, 0]) <= 4.0) and np.all(np.abs(p[:, 1]) <= 2.5)
    assert np.all(p[:, 2] > 0.5) and np.all(p[:, 2] < 6.0)


@pytest.mark.parametrize("name", configs.available("tracks"))
def test_arc_length_parametrisation(name):
    """Unit speed everywhere, and the length equals an independent quadrature of the waypoint spline."""
    track = load_track(name)
    s = np.linspace(0.0, track.length, 5000, endpoint=False)
    speed = np.linalg.norm(track.derivatives(s, order=1)[1], axis=1)
    assert np.max(np.abs(speed - 1.0)) < 1e-3
    pts = np.asarray(track.spec.waypoints)
    closed = np.vstack([pts, pts[:1]])
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    spline = CubicSpline(chord, closed, bc_type="periodic")
    u = np.linspace(0.0, chord[-1], 200001)
    polyline = np.sum(np.linalg.norm(np.diff(spline(u), axis=0), axis=1))
    assert track.length == pytest.approx(polyline, rel=1e-6)
    # The centre line passes through every waypoint.
    for w in pts:
        assert track.distance(w, track.project(w)) < 1e-4


def test_derivatives_match_finite_differences_and_taylor():
    track = load_track("trefoil")
    s = np.linspace(0.3, track.length - 0.3, 37)
    h = 1e-4
    d = track.derivatives(s)
    fd1 = (track.position(s + h) - track.position(s - h)) / (2 * h)
    fd2 = (track.derivatives(s + h, 1)[1] - track.derivatives(s - h, 1)[1]) / (2 * h)
    assert np.max(np.abs(d[1] - fd1)) < 1e-6
    assert np.max(np.abs(d[2] - fd2)) < 1e-5
    taylor = track.taylor(s)
    np.testing.assert_allclose(taylor[:, 0], d[0], atol=1e-12)
    np.testing.assert_allclose(taylor[:, 1], d[1], atol=1e-12)
    np.testing.assert_allclose(2 * taylor[:, 2], d[2], atol=1e-12)
    np.testing.assert_allclose(6 * taylor[:, 3], d[3], atol=1e-12)
    # periodic: a lap later is the same point
    np.testing.assert_allclose(track.position(s + 3 * track.length), d[0], atol=1e-9)


@pytest.mark.parametrize("name", PAPER_TRACKS)
def test_projection_matches_brute_force(name):
    """Points within 0.6 m of the centre line project to the brute-force nearest point on a fine grid."""
    track = load_track(name)
    rng = np.random.default_rng(3)
    grid = np.linspace(0.0, track.length, 200000, endpoint=False)
    gp = track.position(grid)
    for _ in range(60):
        s_true = rng.uniform(0.0, track.length)
        n = rng.normal(size=3)
        n -= (n @ track.tangent(s_true)) * track.tangent(s_true)
        p = track.position(s_true) + rng.uniform(0.0, 0.6) * n / np.linalg.norm(n)
        best = grid[np.argmin(np.sum((gp - p) ** 2, axis=1))]
        got = track.project(p)
        gap = abs((got - best + 0.5 * track.length) % track.length - 0.5 * track.length)
        d_got, d_best = track.distance(p, got), track.distance(p, best)
        # Either the same point, or an equally near one (a self-crossing).
        assert gap < 1e-3 or abs(d_got - d_best) < 1e-6
        assert d_got <= d_best + 1e-9


@pytest.mark.parametrize("name", ("lemniscate", "lissajous", "trefoil"))
def test_projection_follows_the_branch_through_self_crossings_and_unwraps_laps(name):
    """Walking 2.5 laps along the centre line with the previous progress as hint recovers the true progress,
    through every crossing (where the global nearest point may be on the other branch)."""
    track = load_track(name)
    s_true = np.arange(0.0, 2.5 * track.length, 0.03)
    rng = np.random.default_rng(0)
    wobble = 0.1 * rng.normal(size=(len(s_true), 3))
    tangents = track.tangent(s_true)
    wobble -= np.sum(wobble * tangents, axis=1, keepdims=True) * tangents  # off the line, not along it
    hint = track.project(track.position(0.0))
    for s, dp in zip(s_true, wobble, strict=True):
        hint = track.project(track.position(s) + dp, hint)
        assert abs(hint - s) < 0.02, f"lost the branch at s={s:.2f}: got {hint:.2f}"
    assert hint == pytest.approx(2.5 * track.length, abs=0.1)


def test_lemniscate_crossing_is_ambiguous_without_a_hint_and_resolved_with_one():
    track = load_track("lemniscate")
    s = np.linspace(0.0, track.length, 20000, endpoint=False)
    p = track.position(s)
    # the crossing: two parameters far apart in s with (nearly) the same point
    i = np.argmin(np.linalg.norm(p, axis=1))
    s1 = s[i]
    far = np.abs((s - s1 + 0.5 * track.length) % track.length - 0.5 * track.length) > 2.0
    j = np.flatnonzero(far)[np.argmin(np.linalg.norm(p[far] - p[i], axis=1))]
    s2 = s[j]
    assert np.linalg.norm(p[i] - p[j]) < 0.01
    centre = 0.5 * (p[i] + p[j])
    assert abs(track.project(centre, s1 - 0.02) - s1) < 0.05
    assert abs(track.project(centre, s2 - 0.02) - s2) < 0.05


def test_projection_falls_back_to_global_search_after_a_jump():
    track = load_track("train_oval")
    target = 0.37 * track.length
    p = track.position(target) + np.array([0.0, 0.0, 0.2])
    got = track.project(p, s_hint=0.0 + 2 * track.length)  # hint far away, two laps on
    assert got == pytest.approx(target + 2 * track.length, abs=1e-3)


def test_gates_are_oriented_along_the_tangent():
    track = load_track("lemniscate3d")
    for gate in track.gates:
        np.testing.assert_allclose(gate.normal, track.tangent(gate.s), atol=1e-12)
        assert abs(gate.width_axis[2]) < 1e-12  # horizontal
        assert abs(gate.width_axis @ gate.normal) < 1e-12 and abs(gate.height_axis @ gate.normal) < 1e-12
        assert gate.height_axis[2] > 0  # points up
        assert gate.contains(gate.center + 0.79 * gate.width_axis)
        assert not gate.contains(gate.center + 0.81 * gate.width_axis)


def test_load_by_name_and_by_path(tmp_path):
    path = tmp_path / "oval.yaml"
    path.write_text(yaml.safe_dump(OVAL))
    by_path = load_track(str(path))
    assert by_path.name == "oval" and by_path.source == str(path)
    assert load_track("lemniscate").name == "lemniscate"
    with pytest.raises(FileNotFoundError, match=r"shipped: .*lemniscate"):
        load_track("no_such_track")


def _bad(**changes):
    data = yaml.safe_load(yaml.safe_dump(OVAL))
    for key, value in changes.items():
        data[key] = value
    return data


@pytest.mark.parametrize(
    ("data", "field", "reason"),
    [
        (_bad(colour="red"), "colour", "unknown key"),
        (_bad(waypoints=OVAL["waypoints"][:3]), "waypoints", "at least 4"),
        (_bad(waypoints=[*OVAL["waypoints"], OVAL["waypoints"][0]]), "waypoints[0]", "do not repeat the first"),
        (_bad(waypoints=[[0, 0, 1], [1, 0, 1], [1, 0, 1], [0, 1, 1]]), "waypoints[2]", "repeats"),
        (_bad(waypoints=[[0, 0, 1], [1, 0, 1], [2, 0, 1], [3, 0, 1]]), "waypoints", "one line"),
        (_bad(gates=[{"s": 1.2, "width": 1.6, "height": 1.6}]), "gates[0].s", "off the track"),
        (_bad(gates=[{"s": -0.1, "width": 1.6, "height": 1.6}]), "gates[0].s", "off the track"),
        (_bad(gates=[{"s": 0.2, "width": 0.0, "height": 1.6}]), "gates[0].width", "positive"),
        (_bad(gates=[{"s": 0.2, "width": 1, "height": 1}, {"s": 0.2, "width": 1, "height": 1}]), "gates",
         "same lap fraction"),
        (_bad(track_limit=-1.0), "track_limit", "positive"),
        (_bad(track_limit="wide"), "track_limit", "expected a number"),
        (_bad(start={"s": 0.0, "where": 1}), "start.where", "unknown key"),
        (_bad(waypoints=[[0, 0, 1], [2, 0, 1], [2.05, 1, 1], [2, 0.02, 1], [0, 1, 1]]), "waypoints", "sharply"),
    ],
)
def test_bad_track_files_fail_clearly(data, field, reason, tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as info:
        load_track(str(path))
    err = info.value
    assert err.file == str(path)
    assert err.field.startswith(field)
    assert reason in err.reason
    assert str(path) in str(err) and field in str(err)


def test_a_track_without_gates_or_from_a_mapping():
    data = _bad(gates=[])
    track = track_from_mapping(data)
    assert track.gates == () and track.length > 10.0


@pytest.mark.parametrize("name", ["lemniscate", "trefoil", "lemniscate3d"])
def test_a_chain_of_projections_is_project_point_after_point(name):
    """Track.project_chain (the local Newton in C, each point hinted by the previous one's answer) against
    Track.project called point after point: the same progresses, bit for bit, including points it cannot settle
    locally (a jump across the track) that it hands to project's wider search."""
    track = load_track(name)
    rng = np.random.default_rng(2)
    for trial in range(60):
        s0 = rng.uniform(0, track.length)
        s = s0 + np.cumsum(rng.uniform(0.0, 0.35, 8))
        points = track.position(s) + rng.normal(scale=0.4, size=(8, 3))
        if trial % 10 == 0:
            points[4] = track.position(s[4] + 0.5 * track.length)     # far along the track: a global search
        expected, hint = [], s0
        for p in points:
            hint = track.project(p, hint)
            expected.append(hint)
        assert np.array_equal(track.project_chain(points, s0), np.array(expected))
