"""The observation ``H^i`` of paper Eq. 6 — what each LMPG network sees.

``H^i = [p^-i, v^-i, tau^i_{1..n}, p^i, v^i, a^i, v_theta^i, is_attacker]``, in this order:

* the opponent's position (3) and velocity (3), optionally its acceleration (3, ``opponent_acceleration``; not
  in the paper: the guard predicts the opponent at constant acceleration, a network without it cannot),
* ``n`` centre-line points 0.75 m apart ahead of the ego's progress (3 n; the paper: n = 3),
* the ego's position relative to its own centre-line point (3) — the contouring and lag offsets,
* optionally the ego's position in the arena (3, world frame, the paper's ``p^i``; see below),
* the ego's velocity (3) and acceleration (3), its progress rate ``v_theta`` (1), and its role (1, attacker = 1),

every vector in the **ego frame**: origin at the ego's position, x along the horizontal direction of the track
tangent at the ego's progress, z up (world), y = z x x. Why this frame: (1) it makes the encoding invariant to
where the track lies in the arena and how it is turned about the vertical — what generalises across tracks
(LMPG-GEN) is the shape of the track ahead, not its coordinates; (2) z stays the world's up because gravity is
not symmetric: the thrust limits allow 5 m/s^2 up and 7 m/s^2 down, so the policy must know which way is down;
(3) the track's tangent rather than the drone's velocity defines the heading, because it exists at rest and turns
smoothly. A point mass has no body frame of its own to use.

The paper lists the ego position itself. Its offset from the centre line is what matters to the cost and does not
tie the policy to one arena, so it is always there; the arena position is an option (``world_position``) for a
track-specific policy. Three points reach 2.25 m, a third of what the 2 s horizon covers at 3 m/s, so past them
a policy can only guess the track (or recall it from the arena position): ``lookahead_points`` extends the row
at the paper's spacing (:class:`ObservationSpec`; ``configs/lmpg.yaml`` says which the shipped models use).
Vectors are scaled to order one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planners.track import Track

_SCALE_POS = 1.0 / 2.0    # m -> ~1
_SCALE_VEL = 1.0 / 3.0    # m/s -> ~1
_SCALE_ACC = 1.0 / 8.0    # m/s^2 -> ~1


def ego_frames(track: Track, progress: np.ndarray) -> np.ndarray:
    """Rotation matrices (B, 3, 3) whose rows are the ego frame's axes (x, y, z) in world coordinates."""
    return _frames_from_tangents(np.atleast_2d(track.tangent(np.asarray(progress, dtype=float))))


def _frames_from_tangents(t: np.ndarray) -> np.ndarray:
    heading = t.copy()
    heading[:, 2] = 0.0
    norm = np.linalg.norm(heading, axis=1, keepdims=True)
    # A vertical tangent has no heading: keep the world's x then (no shipped track has one).
    heading = np.where(norm > 1e-9, heading / np.maximum(norm, 1e-12), np.array([1.0, 0.0, 0.0]))
    side = np.stack([-heading[:, 1], heading[:, 0], np.zeros(len(heading))], axis=1)  # up x heading
    up = np.broadcast_to(np.array([0.0, 0.0, 1.0]), heading.shape)
    return np.stack([heading, side, up], axis=1)


@dataclass(frozen=True)
class ObservationSpec:
    """Which observation a network sees (stored with every checkpoint)."""

    lookahead_points: int = 3       # centre-line points ahead (paper: 3)
    spacing_m: float = 0.75         # between them (paper: 0.75 m)
    world_position: bool = False    # also the ego's arena position (paper's p^i)
    opponent_acceleration: bool = False  # also the opponent's acceleration (not in the paper's H^i)

    def __post_init__(self):
        if self.lookahead_points < 1 or self.spacing_m <= 0:
            raise ValueError("lookahead_points must be >= 1 and spacing_m > 0")

    @property
    def size(self) -> int:
        return 6 + 3 * self.opponent_acceleration + 3 * self.lookahead_points + 3 + 3 * self.world_position + 8


PAPER = ObservationSpec()


def encode(track: Track, ego: np.ndarray, opp: np.ndarray | None, attacker: np.ndarray,
           spec: ObservationSpec = PAPER) -> np.ndarray:
    """Encodings (B, ``spec.size``) for egos ``ego`` (B, 11) (planner-model states: p, v, a, theta, v_theta)
    against opponents ``opp`` (B, 11), or None (a time trial: the opponent is half a lap away, a situation
    training samples, see ``StartSampling.far_fraction``)."""
    ego = np.atleast_2d(ego)
    b = ego.shape[0]
    n = spec.lookahead_points
    # one C call for the centre line at the ego's progress (position, tangent) and the n points ahead
    rows = track.taylor_rows((ego[:, 9:10] + spec.spacing_m * np.arange(n + 1)).ravel()).reshape(b, n + 1, 13)
    rot = _frames_from_tangents(rows[:, 0, 4:7])  # the heading needs only the tangent's direction
    p, v, a = ego[:, 0:3], ego[:, 3:6], ego[:, 6:9]

    def to_ego(vec):  # world vectors (B, 3) -> ego frame
        return np.einsum("bij,bj->bi", rot, vec)

    out = np.empty((b, spec.size))
    if opp is None:  # a time trial: an opponent half a lap away on the centre line, as fast as the ego
        opp = np.zeros((b, 11))
        far = ego[:, 9] + 0.5 * track.length
        opp[:, 0:3] = track.position(far)
        opp[:, 3:6] = track.tangent(far) * np.linalg.norm(v, axis=1, keepdims=True)
    opp = np.atleast_2d(opp)
    out[:, 0:3] = to_ego(opp[:, 0:3] - p) * _SCALE_POS
    out[:, 3:6] = to_ego(opp[:, 3:6]) * _SCALE_VEL
    col = 6
    if spec.opponent_acceleration:
        out[:, 6:9] = to_ego(opp[:, 6:9]) * _SCALE_ACC
        col = 9
    points = rows[:, :, 1:4] - p[:, None, :]                           # own centre-line point, then n ahead
    local = np.einsum("bij,bkj->bki", rot, points) * _SCALE_POS
    out[:, col:col + 3 * n] = local[:, 1:].reshape(b, 3 * n)
    col += 3 * n
    out[:, col:col + 3] = -local[:, 0]
    col += 3
    if spec.world_position:
        out[:, col:col + 3] = p * _SCALE_POS
        col += 3
    out[:, col:col + 3] = to_ego(v) * _SCALE_VEL
    out[:, col + 3:col + 6] = to_ego(a) * _SCALE_ACC
    out[:, col + 6] = ego[:, 10] * _SCALE_VEL
    out[:, col + 7] = np.asarray(attacker, dtype=float).reshape(b)
    return out


def lookahead_rows(track: Track, progress: float, spec: ObservationSpec = PAPER) -> np.ndarray:
    """The centre-line rows of ``Track.taylor_rows`` (s, p, then its s-derivatives) at ``progress`` and the
    ``lookahead_points`` ahead of it, (n + 1, 13): what :func:`encode_one` reads (row 0's p' is the tangent)."""
    return track.taylor_rows(progress + spec.spacing_m * np.arange(spec.lookahead_points + 1))


def encode_one(track: Track, ego: np.ndarray, opp: np.ndarray | None, attacker: bool,
               spec: ObservationSpec = PAPER, rows: np.ndarray | None = None) -> np.ndarray:
    """:func:`encode` for one ego (11,) against one opponent (11,) or None: the planner's inference path, the
    same numbers (tests/test_lmpg.py compares the two) without the batch's einsums. ``rows``: the ego's
    :func:`lookahead_rows`, if the caller has them already."""
    n = spec.lookahead_points
    if rows is None:
        rows = lookahead_rows(track, float(ego[9]), spec)
    tx, ty = float(rows[0, 4]), float(rows[0, 5])
    norm = math.hypot(tx, ty)
    hx, hy = (tx / max(norm, 1e-12), ty / max(norm, 1e-12)) if norm > 1e-9 else (1.0, 0.0)
    rot = np.array([[hx, hy, 0.0], [-hy, hx, 0.0], [0.0, 0.0, 1.0]])   # rows: heading, side, up
    p = ego[0:3]
    if opp is None:  # a time trial: an opponent half a lap away on the centre line, as fast as the ego
        far = float(ego[9]) + 0.5 * track.length
        opp_p = track.position(far)
        opp_v = track.tangent(far) * float(np.linalg.norm(ego[3:6]))
    else:
        opp_p, opp_v = opp[0:3], opp[3:6]
    out = np.empty(spec.size)
    out[0:3] = rot @ (opp_p - p) * _SCALE_POS
    out[3:6] = rot @ opp_v * _SCALE_VEL
    col = 6
    if spec.opponent_acceleration:
        out[6:9] = 0.0 if opp is None else rot @ opp[6:9] * _SCALE_ACC
        col = 9
    local = (rows[:, 1:4] - p) @ rot.T * _SCALE_POS                 # own centre-line point, then n ahead
    out[col:col + 3 * n] = local[1:].ravel()
    col += 3 * n
    out[col:col + 3] = -local[0]
    col += 3
    if spec.world_position:
        out[col:col + 3] = p * _SCALE_POS
        col += 3
    out[col:col + 3] = rot @ ego[3:6] * _SCALE_VEL
    out[col + 3:col + 6] = rot @ ego[6:9] * _SCALE_ACC
    out[col + 6] = ego[10] * _SCALE_VEL
    out[col + 7] = float(attacker)
    return out
