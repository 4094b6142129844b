"""Closed 3-D race tracks: a periodic cubic spline through waypoints, re-parametrised by arc length.

Frames and units: world ENU, metres. ``s`` is arc length along the centre line in metres; it is periodic
with period ``Track.length``, and :meth:`Track.project` returns it *unwrapped* (continuing across laps) when
given a hint. Gates sit at arc lengths ``s_g``; a gate's plane is normal to the tangent there, its frame is
``width`` wide along the horizontal axis ``z_up x tangent`` and ``height`` tall along ``tangent x width_axis``.

The track file format (``configs/tracks/*.yaml``) is a contract::

    name: oval                      # free text
    waypoints:                      # closed loop, metres, world ENU, in visiting order; >= 4 points
      - [3.0, 0.0, 1.5]
      - ...
    gates:                          # each at a lap fraction s in [0, 1)
      - {s: 0.0, width: 1.6, height: 1.6}
    track_limit: 2.0                # metres from the centre line (rule R5)
    start: {s: 0.0}                 # start line (lap fraction); optionally attacker_behind / defender_behind [m]
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

import configs
from planners.config import ConfigError, from_mapping, read_yaml, require

#: Target knot spacing of the arc-length spline, metres.
ARC_KNOT_SPACING_M = 0.05
#: Points closer than this are "repeated", metres.
MIN_WAYPOINT_SEPARATION_M = 0.05
#: A centre line that turns tighter than this (a cusp, a doubling back) is rejected, metres.
MIN_TURN_RADIUS_M = 0.3


@dataclass(frozen=True)
class GateSpec:
    """A gate as written in a track file: lap fraction ``s`` in [0, 1) and opening size in metres."""

    s: float
    width: float
    height: float

    def __post_init__(self):
        require(0.0 <= self.s < 1.0, "s", f"gate is off the track: s must be a lap fraction in [0, 1), got {self.s}")
        require(self.width > 0.0, "width", f"must be positive, got {self.width}")
        require(self.height > 0.0, "height", f"must be positive, got {self.height}")


@dataclass(frozen=True)
class StartSpec:
    """The start line (lap fraction ``s``) and, optionally, how far behind it each role starts (metres)."""

    s: float
    attacker_behind: float | None = None
    defender_behind: float | None = None

    def __post_init__(self):
        require(0.0 <= self.s < 1.0, "s", f"start line must be a lap fraction in [0, 1), got {self.s}")
        for name in ("attacker_behind", "defender_behind"):
            value = getattr(self, name)
            require(value is None or value >= 0.0, name, f"must be >= 0 metres, got {value}")


@dataclass(frozen=True)
class TrackSpec:
    """A track file's content, validated."""

    name: str
    waypoints: tuple[tuple[float, float, float], ...]
    gates: tuple[GateSpec, ...]
    track_limit: float
    start: StartSpec

    def __post_init__(self):
        pts = np.asarray(self.waypoints, dtype=float)
        require(len(pts) >= 4, "waypoints", f"a closed track needs at least 4 waypoints, got {len(pts)}")
        gaps = np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1)
        for i, gap in enumerate(gaps):
            j = (i + 1) % len(pts)
            hint = " (the loop closes itself: do not repeat the first waypoint at the end)" if j == 0 else ""
            require(
                gap >= MIN_WAYPOINT_SEPARATION_M,
                f"waypoints[{j}]",
                f"repeats waypoints[{i}] ({gap:.3g} m apart, minimum {MIN_WAYPOINT_SEPARATION_M} m){hint}",
            )
        centred = pts - pts.mean(axis=0)
        sv = np.linalg.svd(centred, compute_uv=False)
        require(sv[1] > 1e-3 * max(sv[0], 1e-12), "waypoints", "degenerate: all waypoints lie on one line")
        require(self.track_limit > 0.0, "track_limit", f"must be positive metres, got {self.track_limit}")
        fractions = sorted(g.s for g in self.gates)
        for a, b in itertools.pairwise(fractions):
            require(b - a > 1e-6, "gates", f"two gates at the same lap fraction s={a}")


@dataclass(frozen=True)
class Gate:
    """A gate on a built track: arc length ``s`` (m), centre, plane normal and frame axes (world ENU)."""

    index: int
    s: float
    center: np.ndarray
    normal: np.ndarray
    width_axis: np.ndarray
    height_axis: np.ndarray
    width: float
    height: float

    def local(self, p: np.ndarray) -> np.ndarray:
        """Coordinates of ``p`` in the gate frame: (along normal, along width axis, along height axis)."""
        d = np.asarray(p, dtype=float) - self.center
        return np.array([d @ self.normal, d @ self.width_axis, d @ self.height_axis])

    def contains(self, p: np.ndarray) -> bool:
        """Whether a point in the gate plane lies inside the opening (edges included)."""
        _, w, h = self.local(p)
        return abs(w) <= 0.5 * self.width and abs(h) <= 0.5 * self.height


class Track:
    """A closed track, arc-length parametrised. Build with :func:`load_track` or ``Track(spec)``."""

    def __init__(self, spec: TrackSpec, source: str = "<spec>"):
        self.spec = spec
        self.name = spec.name
        self.source = source
        self.track_limit = spec.track_limit
        self._build_centre_line(np.asarray(spec.waypoints, dtype=float))
        self._check_turn_radius(np.asarray(spec.waypoints, dtype=float), source)
        self.start_s = spec.start.s * self.length
        self.gates = tuple(self._build_gate(i, g, source) for i, g in enumerate(spec.gates))
        # Dense table for the global projection search.
        n = max(64, math.ceil(self.length / (0.5 * ARC_KNOT_SPACING_M)))
        self._grid_s = np.linspace(0.0, self.length, n, endpoint=False)
        self._grid_p = self.position(self._grid_s)
        self._grid_ds = self.length / n

    # ------------------------------------------------------------------ construction
    def _build_centre_line(self, pts: np.ndarray) -> None:
        closed = np.vstack([pts, pts[:1]])
        chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
        raw = CubicSpline(chord, closed, bc_type="periodic")
        draw = raw.derivative()
        # Arc length of the chord-parametrised spline on a fine grid (Gauss-Legendre per cell).
        fine = np.linspace(0.0, chord[-1], 64 * len(pts) + 1)
        nodes, weights = np.polynomial.legendre.leggauss(6)
        a, b = fine[:-1, None], fine[1:, None]
        u = 0.5 * (b - a) * nodes[None, :] + 0.5 * (a + b)
        speed = np.linalg.norm(draw(u.ravel()), axis=1).reshape(u.shape)
        cell = 0.5 * (b - a)[:, 0] * (speed @ weights)
        arc = np.concatenate([[0.0], np.cumsum(cell)])
        length = float(arc[-1])
        m = max(16, math.ceil(length / ARC_KNOT_SPACING_M))
        s_knots = np.linspace(0.0, length, m + 1)
        # Invert s(u) by interpolation, then polish with Newton steps on s(u) - s_target = 0.
        u_knots = np.interp(s_knots, arc, fine)
        for _ in range(3):
            idx = np.clip(np.searchsorted(fine, u_knots) - 1, 0, len(cell) - 1)
            lo = fine[idx]
            uu = 0.5 * (u_knots - lo)[:, None] * nodes[None, :] + 0.5 * (u_knots + lo)[:, None]
            sp = np.linalg.norm(draw(uu.ravel()), axis=1).reshape(uu.shape)
            s_of_u = arc[idx] + 0.5 * (u_knots - lo) * (sp @ weights)
            u_knots = u_knots - (s_of_u - s_knots) / np.maximum(np.linalg.norm(draw(u_knots), axis=1), 1e-9)
            u_knots[0], u_knots[-1] = 0.0, chord[-1]
        samples = raw(u_knots)
        samples[-1] = samples[0]
        spline = CubicSpline(s_knots, samples, bc_type="periodic")
        self.length = length
        self._h = length / m
        self._m = m
        # coef[i, k, :] multiplies tau**(3-k) on knot interval i (scipy's layout, highest power first).
        self._coef = np.ascontiguousarray(np.transpose(spline.c, (1, 0, 2)))
        self._coef_py = [tuple(row) for row in self._coef.reshape(m, 12).tolist()]  # fast scalar path
        from planners.track_kernel import TaylorKernel

        self._kernel = TaylorKernel(self._coef.reshape(m, 12), self._h, length)
        self._spline = spline
        self._waypoint_chord = raw

    def _check_turn_radius(self, waypoints: np.ndarray, source: str) -> None:
        s = np.linspace(0.0, self.length, 8 * self._m, endpoint=False)
        _, d1, d2, _ = self.derivatives(s)
        kappa = np.linalg.norm(np.cross(d1, d2), axis=1) / np.linalg.norm(d1, axis=1) ** 3
        k = int(np.argmax(kappa))
        if kappa[k] * MIN_TURN_RADIUS_M > 1.0:
            near = int(np.argmin(np.linalg.norm(waypoints - self.position(s[k]), axis=1)))
            raise ConfigError(
                source,
                f"waypoints[{near}]",
                f"the centre line turns too sharply near this waypoint (radius {1.0 / kappa[k]:.2f} m, minimum "
                f"{MIN_TURN_RADIUS_M} m): a cusp or a doubling back; spread or smooth the waypoints there",
            )

    def _build_gate(self, index: int, g: GateSpec, source: str) -> Gate:
        s = g.s * self.length
        center = self.position(s)
        normal = self.tangent(s)
        side = np.cross([0.0, 0.0, 1.0], normal)
        if np.linalg.norm(side) < 1e-6:
            raise ConfigError(source, f"gates[{index}].s", "the track is vertical there: a gate cannot be oriented")
        side /= np.linalg.norm(side)
        up = np.cross(normal, side)
        return Gate(index, s, center, normal, side, up, g.width, g.height)

    # ------------------------------------------------------------------ evaluation
    def _locate(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sm = np.mod(s, self.length)
        i = np.minimum((sm / self._h).astype(np.int64), self._m - 1)
        return i, sm - i * self._h

    def derivatives(self, s, order: int = 3) -> np.ndarray:
        """Centre-line position and its s-derivatives up to ``order`` at arc lengths ``s``.

        Returns shape ``(order + 1, *np.shape(s), 3)``: ``[p, dp/ds, d2p/ds2, d3p/ds3][:order + 1]``.
        """
        s_arr = np.asarray(s, dtype=float)
        i, tau = self._locate(s_arr.ravel())
        n = tau.shape[0]
        basis = np.zeros((n, order + 1, 4))  # d^o/dtau^o of [tau^3, tau^2, tau, 1]
        t2 = tau * tau
        basis[:, 0, 0], basis[:, 0, 1], basis[:, 0, 2], basis[:, 0, 3] = t2 * tau, t2, tau, 1.0
        if order >= 1:
            basis[:, 1, 0], basis[:, 1, 1], basis[:, 1, 2] = 3.0 * t2, 2.0 * tau, 1.0
        if order >= 2:
            basis[:, 2, 0], basis[:, 2, 1] = 6.0 * tau, 2.0
        if order >= 3:
            basis[:, 3, 0] = 6.0
        out = np.matmul(basis, self._coef[i]).transpose(1, 0, 2)
        return out.reshape((order + 1, *s_arr.shape, 3))

    def taylor_rows(self, s: np.ndarray) -> np.ndarray:
        """(n, 13) rows [s, p, p', p''/2, p'''/6]: the cost's per-stage track parameters (C kernel)."""
        if self._kernel.available:
            return self._kernel(s)
        s = np.asarray(s, dtype=float).ravel()
        rows = np.empty((len(s), 13))
        rows[:, 0] = s
        rows[:, 1:] = self.taylor(s).reshape(len(s), 12)
        return rows

    def taylor(self, s: np.ndarray) -> np.ndarray:
        """Taylor coefficients of the centre line at each ``s`` (n,): shape (n, 4, 3), rows p, p', p''/2, p'''/6."""
        i, tau = self._locate(np.asarray(s, dtype=float).ravel())
        c = self._coef[i]  # (n, 4, 3): c0 tau^3 + c1 tau^2 + c2 tau + c3 on the interval
        t = tau[:, None]
        c0, c1, c2 = c[:, 0], c[:, 1], c[:, 2]
        out = np.empty_like(c)
        out[:, 3] = c0
        out[:, 2] = 3.0 * c0 * t + c1
        out[:, 1] = (3.0 * c0 * t + 2.0 * c1) * t + c2
        out[:, 0] = ((c0 * t + c1) * t + c2) * t + c[:, 3]
        return out

    def position(self, s) -> np.ndarray:
        """Centre-line position at arc length ``s`` (scalar -> (3,), array (n,) -> (n, 3)), metres."""
        return self.derivatives(s, order=0)[0]

    def tangent(self, s) -> np.ndarray:
        """Unit tangent of the centre line at ``s``, in the direction of travel."""
        d = self.derivatives(s, order=1)[1]
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def distance(self, p, s) -> float:
        """Distance from point ``p`` to the centre-line point at ``s``, metres."""
        return float(np.linalg.norm(np.asarray(p, dtype=float) - self.position(s)))

    # ------------------------------------------------------------------ projection
    def project(self, p, s_hint: float | None = None, window: float = 1.0, lost_distance: float = 4.0) -> float:
        """Progress of point ``p``: the arc length of the nearest centre-line point.

        With ``s_hint`` (the previous progress, unwrapped), the search is local, within ``window`` metres of
        the hint, and the result is unwrapped next to the hint: this keeps the right branch where the track
        crosses itself and counts laps. It falls back to a global search when the nearest point in the window
        lies on its edge (the point moved further than the window) or is over ``lost_distance`` metres away.
        Without a hint the global nearest point is returned, in [0, length).
        """
        p = np.asarray(p, dtype=float)
        if s_hint is not None:
            s = self._newton_from(p, float(s_hint), window, lost_distance)
            if s is not None:
                return s
            n = max(8, math.ceil(2.0 * window / self._grid_ds))
            cand = s_hint + np.linspace(-window, window, n + 1)
            d2 = np.sum((self.position(cand) - p) ** 2, axis=1)
            k = int(np.argmin(d2))
            if 0 < k < n and d2[k] <= lost_distance**2:
                return self._refine(p, float(cand[k]), step=2.0 * window / n)
        d2 = np.sum((self._grid_p - p) ** 2, axis=1)
        s = self._refine(p, float(self._grid_s[int(np.argmin(d2))]), step=self._grid_ds)
        if s_hint is None:
            return float(np.mod(s, self.length))
        offset = (s - s_hint + 0.5 * self.length) % self.length - 0.5 * self.length
        return float(s_hint + offset)

    def project_chain(self, points: np.ndarray, s_hint: float, window: float = 1.0,
                      lost_distance: float = 4.0) -> np.ndarray:
        """``project`` of each of ``points`` (n, 3) in turn, each hinted by the previous one's progress (the first
        by ``s_hint``): the progresses (n,) along a path that starts near ``s_hint``. The local Newton runs in C
        where built (the same steps as ``_newton_from``); a point it does not settle is projected here."""
        points = np.asarray(points, dtype=float)
        n = len(points)
        out, s, k = np.empty(n), float(s_hint), 0
        while k < n:
            if self._kernel.available:
                part, done = self._kernel.newton_chain(points[k:], s, window, lost_distance)
                out[k:k + done] = part[:done]
                if done:
                    s = float(part[done - 1])
                k += done
                if k == n:
                    break
            out[k] = s = self.project(points[k], s, window, lost_distance)
            k += 1
        return out

    def _newton_from(self, p: np.ndarray, s: float, window: float, lost_distance: float) -> float | None:
        """Newton on f(s) = |p - c(s)|^2 / 2 from the hint, in plain floats (the per-sample fast path).

        Returns None unless it converges to a local minimum within ``window`` of the start and within
        ``lost_distance`` of the point; the caller then searches the whole window.
        """
        px, py, pz = float(p[0]), float(p[1]), float(p[2])
        s0 = s
        length, h_knot, m, coef = self.length, self._h, self._m, self._coef_py
        max_step = 0.25 * window
        for _ in range(12):
            sm = s % length
            i = min(int(sm / h_knot), m - 1)
            t = sm - i * h_knot
            c = coef[i]
            t2 = t * t
            cx = c[0] * t2 * t + c[3] * t2 + c[6] * t + c[9]
            cy = c[1] * t2 * t + c[4] * t2 + c[7] * t + c[10]
            cz = c[2] * t2 * t + c[5] * t2 + c[8] * t + c[11]
            dx = 3.0 * c[0] * t2 + 2.0 * c[3] * t + c[6]
            dy = 3.0 * c[1] * t2 + 2.0 * c[4] * t + c[7]
            dz = 3.0 * c[2] * t2 + 2.0 * c[5] * t + c[8]
            ddx, ddy, ddz = 6.0 * c[0] * t + 2.0 * c[3], 6.0 * c[1] * t + 2.0 * c[4], 6.0 * c[2] * t + 2.0 * c[5]
            ex, ey, ez = px - cx, py - cy, pz - cz
            g = -(ex * dx + ey * dy + ez * dz)
            hess = dx * dx + dy * dy + dz * dz - (ex * ddx + ey * ddy + ez * ddz)
            if hess <= 1e-9:
                return None
            ds = max(-max_step, min(max_step, -g / hess))
            s += ds
            if abs(ds) < 1e-9:
                if abs(s - s0) > window or ex * ex + ey * ey + ez * ez > lost_distance**2:
                    return None
                return s
        return None

    def _refine(self, p: np.ndarray, s: float, step: float) -> float:
        """Newton on f(s) = |p - c(s)|^2 / 2, each step clipped to one grid cell, within +-2 cells of start."""
        s0 = s
        for _ in range(6):
            c, dc, ddc = self.derivatives(s, order=2)
            e = p - c
            g = -e @ dc
            h = dc @ dc - e @ ddc
            ds = -g / h if h > 1e-9 else -np.sign(g) * step
            ds = float(np.clip(ds, -step, step))
            s = float(np.clip(s + ds, s0 - 2.0 * step, s0 + 2.0 * step))
            if abs(ds) < 1e-10:
                break
        return s

    # ------------------------------------------------------------------ helpers
    def lap_fraction(self, s: float) -> float:
        """Arc length ``s`` as a fraction of a lap in [0, 1)."""
        return float(np.mod(s, self.length) / self.length)

    def __repr__(self) -> str:
        return f"Track({self.name!r}, length={self.length:.2f} m, gates={len(self.gates)}, source={self.source!r})"


def load_track(name_or_path: str | Path) -> Track:
    """Load a shipped track by name (``"lemniscate"``) or any track file by path.

    Raises :class:`ConfigError` (file, field, reason) for a malformed file and ``FileNotFoundError`` for an
    unknown name.
    """
    path = configs.resolve("tracks", name_or_path)
    spec = from_mapping(TrackSpec, read_yaml(path), file=str(path))
    return Track(spec, source=str(path))


def track_from_mapping(data: dict, source: str = "<mapping>") -> Track:
    """Build a track from already-parsed track-file data (same validation as :func:`load_track`)."""
    return Track(from_mapping(TrackSpec, data, file=source), source=source)
