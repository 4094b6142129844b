"""The drone computer's offset to the ground clock, measured by NTP-style exchanges over Zenoh.

Every message on the wire is stamped on the ground clock (:mod:`onboard.protocol`); the drone runs on its own
``time.monotonic_ns()``, which on a separate computer has another origin and rate. Each exchange gives four
times: the request's send t0 and the reply's receipt t3 on the drone's clock, the request's receipt t1 and the
reply's send t2 on the ground's. With the transport's two legs d_up, d_down and the offset theta = ground -
drone:

    t1 = t0 + theta + d_up,   t3 = t2 - theta + d_down
    offset_i = ((t1 - t0) + (t2 - t3)) / 2 = theta + (d_up - d_down) / 2,   rtt_i = (t3 - t0) - (t2 - t1)

so an exchange's offset is off by at most rtt_i / 2 whatever the split of its delays. The estimate is anchored
at the exchange with the smallest round trip among the last ``window`` (NTP's clock filter): a delay spike only
lengthens a round trip, and the exchange with the shortest bounds the error tightest.

The two clocks also run at different rates: crystals differ by ~10-50 ppm, and an NTP daemon slewing either
computer's clock changes ``CLOCK_MONOTONIC``'s rate by up to hundreds of ppm (chrony slews at up to 83 ms/s) while
it corrects. Held for the window's 5 s, 500 ppm is 2.5 ms. Once the window's exchanges span ``rate_min_span_s``,
the rate difference r is the least-squares slope of the offsets of its better half (round trips up to the
median) against their exchanges' midpoints (t0 + t3) / 2, and

    offset(t) = offset_best + r (t - t_best)

so the offset is extrapolated from the best exchange rather than held, also while no reply comes. The drone
counts as synchronised after ``min_samples`` exchanges with a round trip of at most ``max_rtt_s``.

Pure logic: times are arguments, so it is tested without processes.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from onboard.protocol import ClockSync
from onboard.settings import ClockSyncSettings


@dataclass(frozen=True)
class Exchange:
    """One completed exchange: its midpoint (t0 + t3) / 2 on the drone clock, its round trip and its offset (ns)."""

    mid_ns: int
    rtt_ns: int
    offset_ns: int


class ClockSyncEstimator:
    def __init__(self, settings: ClockSyncSettings):
        self.s = settings
        self._exchanges: deque[Exchange] = deque(maxlen=settings.window)
        self._pending: dict[int, int] = {}        # request seq -> its send time t0 (drone clock)
        self._seq = 0
        self.offset_ns = 0                        # ground - drone at anchor_ns (the best exchange's midpoint)
        self.anchor_ns = 0                        # drone clock
        self.rate = 0.0                           # d(offset)/dt: the ground clock's rate less the drone's (1e-6: 1 ppm)
        self.rtt_ns: int | None = None            # the round trip of the exchange the offset comes from
        self.synced = False
        self.counts = {"requests": 0, "replies": 0, "unmatched": 0, "inconsistent": 0, "slow": 0}

    def request(self, now_ns: int) -> ClockSync:
        """A request sent now (drone clock)."""
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        self._pending[self._seq] = now_ns
        if len(self._pending) > 4 * self.s.window:       # replies that never came
            for seq in sorted(self._pending)[: len(self._pending) - 2 * self.s.window]:
                del self._pending[seq]
        self.counts["requests"] += 1
        return ClockSync(now_ns, seq=self._seq)

    def on_reply(self, reply: ClockSync, t3_ns: int) -> bool:
        """A reply received at ``t3_ns`` (drone clock); True if it was used."""
        t0 = self._pending.pop(reply.seq, None)
        if not reply.reply or t0 is None or t0 != reply.stamp_ns:
            self.counts["unmatched"] += 1          # not ours, a duplicate, or for an earlier process
            return False
        rtt = (t3_ns - t0) - (reply.sent_ns - reply.received_ns)
        if rtt < 0:
            self.counts["inconsistent"] += 1
            return False
        self.counts["replies"] += 1
        if rtt > self.s.max_rtt_s * 1e9:
            self.counts["slow"] += 1
            return False
        offset = ((reply.received_ns - t0) + (reply.sent_ns - t3_ns)) // 2
        self._exchanges.append(Exchange((t0 + t3_ns) // 2, rtt, offset))
        best = min(self._exchanges, key=lambda e: e.rtt_ns)
        self.offset_ns, self.anchor_ns, self.rtt_ns = best.offset_ns, best.mid_ns, best.rtt_ns
        self.rate = self._fit_rate(best)
        self.synced = self.synced or len(self._exchanges) >= self.s.min_samples
        return True

    def _fit_rate(self, best: Exchange) -> float:
        """The least-squares slope of offset against time over the window's better half (0 until they span
        ``rate_min_span_s``), in seconds relative to the best exchange, where float64 keeps the nanoseconds."""
        window = self._exchanges
        span_ns = window[-1].mid_ns - window[0].mid_ns
        if self.s.rate_min_span_s <= 0 or len(window) < 4 or span_ns < self.s.rate_min_span_s * 1e9:
            return 0.0
        median = sorted(e.rtt_ns for e in window)[(len(window) - 1) // 2]
        pts = [((e.mid_ns - best.mid_ns) * 1e-9, (e.offset_ns - best.offset_ns) * 1e-9)
               for e in window if e.rtt_ns <= median]
        xs = [x for x, _ in pts]
        if len(pts) < 3 or max(xs) - min(xs) < 0.5 * self.s.rate_min_span_s:   # the better half bunched in time
            return self.rate
        mx = sum(xs) / len(pts)
        my = sum(y for _, y in pts) / len(pts)
        sxx = sum((x - mx) ** 2 for x in xs)
        return sum((x - mx) * (y - my) for x, y in pts) / sxx

    def offset_at(self, local_ns: int) -> int:
        """ground - drone at ``local_ns`` (drone clock)."""
        return self.offset_ns + round(self.rate * (local_ns - self.anchor_ns))

    def to_ground(self, local_ns: int) -> int:
        return local_ns + self.offset_at(local_ns)

    def to_local(self, ground_ns: int) -> int:
        # solves local + offset_at(local) = ground for local (exact inverse of to_ground up to its rounding)
        return self.anchor_ns + round((ground_ns - self.offset_ns - self.anchor_ns) / (1.0 + self.rate))

    def metrics(self, local_ns: int | None = None) -> dict:
        """``offset_ms`` at ``local_ns`` (default: at the best exchange)."""
        offset = self.offset_ns if local_ns is None else self.offset_at(local_ns)
        return {"synced": self.synced, "offset_ms": offset * 1e-6, "rate_ppm": self.rate * 1e6,
                "rtt_ms": None if self.rtt_ns is None else self.rtt_ns * 1e-6, **self.counts}
