"""The observation ``H^i`` of paper Eq. 6 — what each LMPG network sees.

``H^i = [p^-i, v^-i, tau^i_{1..3}, p^i, v^i, a^i, v_theta^i, is_attacker]``, 26 numbers:

* the opponent's position (3) and velocity (3),
* three centre-line points 0.75, 1.5 and 2.25 m ahead of the ego's progress (9),
* the ego's position relative to its own centre-line point (3) — the contouring and lag offsets,
* the ego's velocity (3) and acceleration (3), its progress rate ``v_theta`` (1), and its role (1, attacker = 1),

every vector in the **ego frame**: origin at the ego's position, x along the horizontal direction of the track
tangent at the ego's progress, z up (world), y = z x x. Why this frame: (1) it makes the encoding invariant to
where the track lies in the arena and how it is turned about the vertical — what generalises across tracks
(LMPG-GEN) is the shape of the track ahead, not its coordinates; (2) z stays the world's up because gravity is
not symmetric: the thrust limits allow 5 m/s^2 up and 7 m/s^2 down, so the policy must know which way is down;
(3) the track's tangent rather than the drone's velocity defines the heading, because it exists at rest and turns
smoothly. A point mass has no body frame of its own to use.

The paper lists the ego position itself; we give its offset from the centre line, which is the part of it that
matters to the cost and does not tie the policy to one arena position. Vectors are scaled to order one.
"""

from __future__ import annotations

import numpy as np

from planners.track import Track

N_OBS = 26
LOOKAHEAD_M = (0.75, 1.5, 2.25)
_SCALE_POS = 1.0 / 2.0    # m -> ~1
_SCALE_VEL = 1.0 / 3.0    # m/s -> ~1
_SCALE_ACC = 1.0 / 8.0    # m/s^2 -> ~1


def ego_frames(track: Track, progress: np.ndarray) -> np.ndarray:
    """Rotation matrices (B, 3, 3) whose rows are the ego frame's axes (x, y, z) in world coordinates."""
    t = track.tangent(np.asarray(progress, dtype=float))
    t = np.atleast_2d(t)
    heading = t.copy()
    heading[:, 2] = 0.0
    norm = np.linalg.norm(heading, axis=1, keepdims=True)
    # A vertical tangent has no heading: keep the world's x then (no shipped track has one).
    heading = np.where(norm > 1e-9, heading / np.maximum(norm, 1e-12), np.array([1.0, 0.0, 0.0]))
    up = np.broadcast_to(np.array([0.0, 0.0, 1.0]), heading.shape)
    side = np.cross(up, heading)
    return np.stack([heading, side, up], axis=1)


def encode(track: Track, ego: np.ndarray, opp: np.ndarray | None, attacker: np.ndarray) -> np.ndarray:
    """Encodings (B, 26) for egos ``ego`` (B, 11) (planner-model states: p, v, a, theta, v_theta) against
    opponents ``opp`` (B, 11), or None (a time trial: the opponent is placed 100 m ahead, at rest)."""
    ego = np.atleast_2d(ego)
    b = ego.shape[0]
    rot = ego_frames(track, ego[:, 9])
    p, v, a = ego[:, 0:3], ego[:, 3:6], ego[:, 6:9]

    def to_ego(vec):  # world vectors (B, 3) -> ego frame
        return np.einsum("bij,bj->bi", rot, vec)

    out = np.empty((b, N_OBS))
    if opp is None:
        opp_p_rel = np.tile([100.0, 0.0, 0.0], (b, 1))
        opp_v = np.zeros((b, 3))
    else:
        opp = np.atleast_2d(opp)
        opp_p_rel = to_ego(opp[:, 0:3] - p)
        opp_v = to_ego(opp[:, 3:6])
    out[:, 0:3] = opp_p_rel * _SCALE_POS
    out[:, 3:6] = opp_v * _SCALE_VEL
    for j, ahead in enumerate(LOOKAHEAD_M):
        out[:, 6 + 3 * j:9 + 3 * j] = to_ego(track.position(ego[:, 9] + ahead) - p) * _SCALE_POS
    out[:, 15:18] = to_ego(p - track.position(ego[:, 9])) * _SCALE_POS
    out[:, 18:21] = to_ego(v) * _SCALE_VEL
    out[:, 21:24] = to_ego(a) * _SCALE_ACC
    out[:, 24] = ego[:, 10] * _SCALE_VEL
    out[:, 25] = np.asarray(attacker, dtype=float).reshape(b)
    return out
