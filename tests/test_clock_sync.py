"""The drone's clock offset estimator against exchanges simulated with a known offset (and rate): its estimate is
the true offset within half the best round trip, whatever the split of the delays; delay spikes, foreign and stale
replies and slow exchanges do not move it; it counts as synchronised only after ``min_samples`` exchanges; a
clock running at another rate is followed by the fitted rate, also while no reply comes, where holding the best
exchange's offset drifts by milliseconds."""

from __future__ import annotations

import numpy as np
import pytest

from onboard import protocol as P
from onboard.clock_sync import ClockSyncEstimator
from onboard.settings import ClockSyncSettings, load_onboard_config

SETTINGS = ClockSyncSettings(rate_hz=10.0, window=50, min_samples=3, max_rtt_s=0.05, rate_min_span_s=0.0)
RATED = ClockSyncSettings(rate_hz=10.0, window=50, min_samples=3, max_rtt_s=0.05, rate_min_span_s=2.0)


def _exchange(est: ClockSyncEstimator, t0_local: int, theta: int, up: int, server: int, down: int) -> int:
    """One request at ``t0_local`` answered by a server whose clock is ``theta`` ahead; the reply's receipt time."""
    req = est.request(t0_local)
    t1 = t0_local + theta + up
    t2 = t1 + server
    t3 = t2 - theta + down
    assert est.on_reply(req.answer(t1, t2), t3) in (True, False)
    return t3


@pytest.mark.parametrize("theta", [0, -3_700_000_000, 123_456_789_012])
def test_the_estimate_is_the_true_offset_within_half_the_best_round_trip(theta):
    rng = np.random.default_rng(1)
    est = ClockSyncEstimator(SETTINGS)
    t = 10**12
    for k in range(200):
        # asymmetric legs: exponential queueing on top of a floor, the up leg slower on average
        up, down = int(80_000 + rng.exponential(400_000)), int(50_000 + rng.exponential(150_000))
        t = _exchange(est, t, theta, up, int(rng.uniform(5_000, 60_000)), down) + 100_000_000
        assert est.synced == (k + 1 >= SETTINGS.min_samples)
        assert abs(est.offset_ns - theta) <= est.rtt_ns / 2 + 1
    assert est.rtt_ns < 400_000                       # the window keeps a short exchange
    assert est.to_local(est.to_ground(12345)) == 12345
    assert abs(est.to_ground(t) - (t + theta)) <= est.rtt_ns / 2 + 1


def test_spikes_foreign_replies_and_slow_exchanges_do_not_move_it():
    theta = 5_000_000_000
    est = ClockSyncEstimator(SETTINGS)
    t = 0
    for _ in range(5):
        t = _exchange(est, t, theta, 100_000, 10_000, 100_000) + 100_000_000
    best = est.offset_ns
    assert best == theta
    t = _exchange(est, t, theta, 30_000_000, 10_000, 100_000) + 100_000_000     # a 30 ms spike on the way up
    assert est.offset_ns == best
    t = _exchange(est, t, theta, 100_000_000, 10_000, 100_000) + 100_000_000    # beyond max_rtt_s: not used
    assert est.counts["slow"] == 1 and est.offset_ns == best
    req = est.request(t)
    assert not est.on_reply(req, t + 1)                                          # a request, not a reply
    forged = P.ClockSync(req.stamp_ns + 1, t + theta, t + theta, True, req.seq)  # its seq, another send time
    assert not est.on_reply(forged, t + 2)
    assert not est.on_reply(req.answer(t + theta, t + theta), t + 3)           # one reply per request: gone now
    assert est.counts["unmatched"] == 3 and est.offset_ns == best


def test_a_reply_that_came_back_before_it_was_sent_is_refused():
    est = ClockSyncEstimator(SETTINGS)
    req = est.request(1_000_000)
    assert not est.on_reply(req.answer(5_000_000, 9_000_000), 2_000_000)       # rtt 1 ms - 4 ms server time < 0
    assert est.counts["inconsistent"] == 1 and not est.synced


def test_the_shipped_settings_load():
    s = load_onboard_config().clock_sync
    assert s.min_samples <= s.window and s.max_rtt_s > 0 and 0 < s.rate_min_span_s < s.window / s.rate_hz


def _drifting_exchanges(ests, theta: int, rate: float, seconds: float, rng):
    """Exchanges every 100 ms against a ground clock ``theta + (1 + rate) * local`` (the drone's clock is true time),
    the legs' delays asymmetric as above; yields each reply's receipt time once every estimator has it."""
    ground = lambda local: theta + local + round(rate * local)  # noqa: E731
    t = 10**9
    while t < seconds * 1e9:
        up, down = int(80_000 + rng.exponential(400_000)), int(50_000 + rng.exponential(150_000))
        server = int(rng.uniform(5_000, 60_000))
        reqs = [est.request(t) for est in ests]
        t1 = ground(t + up)
        t2 = ground(t + up + server)
        t3 = t + up + server + down
        for est, req in zip(ests, reqs, strict=True):
            assert est.on_reply(req.answer(t1, t2), t3)
        yield t3, ground
        t = t3 + 100_000_000


@pytest.mark.parametrize("rate_ppm", [400.0, -60.0])
def test_a_clock_at_another_rate_is_followed_by_its_fitted_rate_where_a_held_offset_drifts(rate_ppm):
    """400 ppm: an NTP daemon slewing a clock; -60 ppm: two crystals. Over 30 s of exchanges, then 10 s without a
    reply: the fitted rate keeps the ground time within 0.3 ms; the best exchange's offset held for up to the
    window's 5 s (``rate_min_span_s`` 0) is off by up to rate x 5 s, and by rate x 15 s after the silence."""
    rng = np.random.default_rng(7)
    theta, rate = -3_700_000_000, rate_ppm * 1e-6
    rated, held = ClockSyncEstimator(RATED), ClockSyncEstimator(SETTINGS)
    err_rated, err_held = [], []
    for t3, ground in _drifting_exchanges([rated, held], theta, rate, 30.0, rng):
        if t3 > 4e9:                                    # once the window spans rate_min_span_s (and a little)
            err_rated.append(abs(rated.to_ground(t3) - ground(t3)))
            err_held.append(abs(held.to_ground(t3) - ground(t3)))
    assert abs(rated.rate - rate) < 20e-6
    assert max(err_rated) < 300_000
    assert max(err_held) > 0.5 * abs(rate) * 5e9        # what the rate adds when it is not estimated
    later = t3 + 10**10                                 # 10 s on, no reply since
    assert abs(rated.to_ground(later) - ground(later)) < 500_000
    assert abs(held.to_ground(later) - ground(later)) > abs(rate) * 1e10
    for x in (t3, later, 12345, 10**15):                # to_local inverts to_ground
        assert abs(rated.to_local(rated.to_ground(x)) - x) <= 1
    m = rated.metrics(later)
    assert abs(m["rate_ppm"] - rate_ppm) < 20 and abs(m["offset_ms"] * 1e6 - (ground(later) - later)) < 500_000


def test_no_rate_is_fitted_before_the_window_spans_rate_min_span_s():
    rng = np.random.default_rng(3)
    est = ClockSyncEstimator(RATED)
    for _ in _drifting_exchanges([est], 0, 300e-6, 2.9, rng):   # exchanges from 1 s to 2.9 s: span < 2 s
        assert est.rate == 0.0
    assert est.synced
