"""The referee node over Zenoh (loopback): it judges the drones' published estimates at their stamps, catches up
after a stall of its thread, and gives no verdict from an estimate too old to say where a drone is."""

from __future__ import annotations

import threading
import time
from dataclasses import replace

import numpy as np

from groundstation.processes import free_ports
from groundstation.referee_node import RefereeNode
from onboard.protocol import FlightMode, StateEstimate, StateFlag, loopback_endpoint, open_session, state_key
from planners.rules import load_rules
from planners.track import load_track
from tests.polling import wait_until

TRACK, RULES = load_track("lemniscate"), replace(load_rules("high"), laps=5)
S0 = np.array([TRACK.start_s + 1.0, TRACK.start_s])   # drone 1 behind: the attacker
SPEED = np.array([1.5, 1.6])                           # m/s along the centre line: no rule broken in 6 s
_Q = np.array([1.0, 0.0, 0.0, 0.0])
_FLAGS = StateFlag.ESTIMATE_FRESH | StateFlag.CLOCK_SYNCED | StateFlag.AIRBORNE



def hold(node: RefereeNode, seconds: float) -> None:
    with node._lock:
        time.sleep(seconds)


def _fly(max_state_age_s, steps: int, silent=range(0), stall_at: int | None = None, stall_s: float = 0.0,
         max_lag_s: float | None = None):
    """Two drones on the centre line publishing at 100 Hz for ``steps`` steps, judged by a node. Drone 0 says
    nothing in the steps ``silent``, and its last estimate before them flies 1.5 m/s across the track; at step
    ``stall_at`` the node is held up for ``stall_s`` (another thread takes its lock: its judging and its state
    callbacks wait, as in a starved process) while the drones go on publishing."""
    port = free_ports(1)[0]
    with open_session(listen=[loopback_endpoint(port)]) as drones, \
            open_session(connect=[loopback_endpoint(port)]) as ground:
        node = RefereeNode(ground, TRACK, RULES, ["d0", "d1"], 1, S0, 100.0, max_state_age_s=max_state_age_s,
                           max_lag_s=max_lag_s)
        pubs = [drones.declare_publisher(state_key(d)) for d in ("d0", "d1")]
        assert wait_until(lambda: all(p.matching_status.matching for p in pubs))
        origin = time.monotonic_ns()
        for k in range(steps):
            now = time.monotonic_ns()
            s = S0 + SPEED * (now - origin) * 1e-9
            for i, pub in enumerate(pubs):
                if i == 0 and k in silent:
                    continue
                v = SPEED[i] * TRACK.tangent(s[i])
                if i == 0 and k + 1 in silent:
                    v = 1.5 * np.cross(TRACK.tangent(s[i]), [0.0, 0.0, 1.0])
                pub.put(StateEstimate(now, TRACK.position(s[i]), v, np.zeros(3), _Q, np.zeros(3), 0.01,
                                      FlightMode.TRACKING, _FLAGS, seq=k).encode())
            if k == 0:
                node.start()          # after the drones' first estimates, as in a race
            if k == stall_at:
                threading.Thread(target=hold, args=(node, stall_s), daemon=True).start()
            time.sleep(0.01)
        node.stop()
    return node


def test_a_drone_silent_too_long_is_not_judged_on_its_old_estimate():
    """Drone 0 goes silent for 1.5 s, its last estimate flying across the track: extrapolated to the ticks it
    puts the drone 2.25 m from the centre line, past R5's 2 m (or past a gate: R4). With ``max_state_age_s``
    0.05 the node waits for newer estimates, then leaves the ~150 ticks of the gap unjudged and the race goes
    on; without the limit the same messages end the race by R4 or R5."""
    guarded = _fly(0.05, 230, silent=range(40, 190))
    assert not guarded.finished, guarded.referee.events
    timing = guarded.timing()
    assert 120 <= timing["stale_ticks"] <= 200, timing
    assert timing["state_age_ms"]["max"] <= 50.0        # every judged tick was within 50 ms of an estimate
    assert len(guarded.log_t) >= 60                      # before and after the gap

    unguarded = _fly(None, 230, silent=range(40, 190))
    assert unguarded.finished and unguarded.referee.result().rule in ("R4", "R5"), unguarded.referee.events
    assert unguarded.timing()["stale_ticks"] == 0


def test_a_stalled_referee_judges_every_tick_it_missed_on_the_estimates_around_it():
    """The judging thread is held for 0.5 s mid-race. When it runs again it judges the ~50 ticks it missed, in
    order and on the 10 ms grid (no gap between judged ticks), on the estimates around each tick, 0.4-0.7 s late;
    and each judged position lies on the centre line where the drone
    was at the tick (within the 10 ms of motion an estimate may lie before it)."""
    node = _fly(0.05, 120, stall_at=40, stall_s=0.5)
    assert not node.finished, node.referee.events
    t = np.asarray(node.log_t)
    assert np.max(np.diff(t)) < 0.015 and len(t) >= 110, np.max(np.diff(t))
    timing = node.timing()
    assert timing["stale_ticks"] == 0
    assert 400.0 <= timing["lag_ms"]["max"] <= 700.0, timing
    # within one publication period (plus transport) mostly; the ticks just before the newest estimate the
    # node held when it ran again are extrapolated from it, as far as its limit
    assert timing["state_age_ms"]["p50"] <= 15.0 and timing["state_age_ms"]["max"] <= 50.0, timing
    p = np.asarray(node.log_p)
    progress = np.asarray(node.log_progress)
    for i in range(2):
        on_line = np.array([TRACK.position(s) for s in progress[:, i]])
        assert np.max(np.linalg.norm(p[:, i] - on_line, axis=1)) < 0.05


def test_a_referee_too_far_behind_ends_the_race():
    """The same 0.5 s stall with ``max_lag_s`` 0.25: when the node runs again it is 0.5 s behind, so it ends the
    race at the first tick it missed, saying why, instead of announcing roles half a second late."""
    node = _fly(0.05, 120, stall_at=40, stall_s=0.5, max_lag_s=0.25)
    assert node.finished
    finish = node.referee.events[-1]
    assert finish.kind == "finish" and "behind the race" in finish.detail, finish
    assert abs(finish.t - node.log_t[-1] - 0.01) < 1e-9          # right after the last tick it judged in time
    assert 0.3 <= finish.t <= 0.6 and node.timing()["lag_ms"]["max"] <= 250.0
