"""The groundstation's view of drones over Zenoh: latest state per drone, liveliness, emulator events and
truth (HIL), and commands with their acknowledgement (a state message echoing the command's sequence number).

It is also the drones' time server: it answers each drone's ``ClockSync`` requests with this computer's
``time.monotonic_ns()`` (the ground clock every message is stamped on), so that a drone computer with a clock
of its own converts at its boundary (``onboard.clock_sync``).
"""

from __future__ import annotations

import itertools
import threading
import time
from collections import defaultdict

import numpy as np

from onboard import protocol as P


class DroneLink:
    """Zenoh client for a set of drones; thread-safe latest values, waits with timeouts."""

    def __init__(self, session, drones: list[str], record_truth: bool = False, time_server: bool = True):
        self.session = session
        self.drones = [P.check_name(d) for d in drones]
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self.state: dict[str, P.StateEstimate | None] = dict.fromkeys(self.drones)
        self.heard_ns: dict[str, int | None] = dict.fromkeys(self.drones)   # this computer's clock at receipt
        # min over synchronised states of (receipt here - the drone's stamp): the synchronisation's error plus the
        # least transport
        self.clock_gap_ns: dict[str, int | None] = dict.fromkeys(self.drones)
        self.truth: dict[str, P.SimTruth | None] = dict.fromkeys(self.drones)
        self.truth_log: dict[str, list[P.SimTruth]] = defaultdict(list)
        self.events: dict[str, list[P.SimEvent]] = defaultdict(list)
        self.alive: set[str] = set()
        self.record_truth = record_truth
        self._seq = itertools.count(1)
        self._decoders = {"state": P.Decoder(P.StateEstimate), "truth": P.Decoder(P.SimTruth),
                          "event": P.Decoder(P.SimEvent), "clock": P.Decoder(P.ClockSync)}
        self.clock_answered: dict[str, int] = dict.fromkeys(self.drones, 0)   # the time server's replies per drone
        self._subs = []
        for d in self.drones:
            self._subs.append(session.declare_subscriber(P.state_key(d), self._on("state", d)))
            self._subs.append(session.declare_subscriber(P.sim_truth_key(d), self._on("truth", d)))
            self._subs.append(session.declare_subscriber(P.sim_event_key(d), self._on("event", d)))
        self._subs.append(session.liveliness().declare_subscriber(P.ALIVE_PATTERN, self._on_alive, history=True))
        self._cmd_pubs = {d: P.reliable_publisher(session, P.command_key(d)) for d in self.drones}
        if time_server:
            self._clock_pubs = {d: P.fast_publisher(session, P.clock_reply_key(d)) for d in self.drones}
            for d in self.drones:
                self._subs.append(session.declare_subscriber(P.clock_request_key(d), self._on_clock_request(d)))
        self._fault_pubs = {d: P.reliable_publisher(session, P.sim_fault_key(d)) for d in self.drones}

    def _on(self, kind: str, drone: str):
        decode = self._decoders[kind]

        def callback(sample) -> None:
            msg = decode(sample.payload.to_bytes())
            if msg is None:
                return
            with self._cond:
                if kind == "state":
                    now = time.monotonic_ns()
                    self.state[drone] = msg
                    self.heard_ns[drone] = now
                    if msg.has(P.StateFlag.CLOCK_SYNCED):
                        gap = self.clock_gap_ns[drone]
                        self.clock_gap_ns[drone] = now - msg.stamp_ns if gap is None else min(gap, now - msg.stamp_ns)
                elif kind == "truth":
                    self.truth[drone] = msg
                    if self.record_truth:
                        self.truth_log[drone].append(msg)
                else:
                    self.events[drone].append(msg)
                self._cond.notify_all()
        return callback

    def _on_clock_request(self, drone: str):
        decode, pub = self._decoders["clock"], self._clock_pubs[drone]

        def callback(sample) -> None:
            received = time.monotonic_ns()
            msg = decode(sample.payload.to_bytes())
            if msg is None or msg.reply:
                return
            pub.put(msg.answer(received, time.monotonic_ns()).encode())
            with self._lock:
                self.clock_answered[drone] += 1
        return callback

    def _on_alive(self, sample) -> None:
        import zenoh

        name = P.name_in_key(sample.key_expr)
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(name)
            else:
                self.alive.discard(name)
            self._cond.notify_all()

    # ------------------------------------------------------------------------------------------ waits
    def wait_for(self, predicate, timeout: float, what: str) -> None:
        """Block until ``predicate()`` (called under the lock) holds; ``TimeoutError`` naming ``what``."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
                self._cond.wait(min(left, 0.1))

    def wait_alive(self, names: list[str], timeout: float) -> None:
        self.wait_for(lambda: set(names) <= self.alive, timeout, f"liveliness of {', '.join(names)}")

    def wait_states(self, predicate, timeout: float, what: str, drones: list[str] | None = None) -> None:
        """Until ``predicate(state)`` holds for the latest state of every drone; a timeout names where each
        drone that does not satisfy it stands."""
        drones = drones or self.drones
        try:
            self.wait_for(lambda: all(self.state[d] is not None and predicate(self.state[d]) for d in drones),
                          timeout, what)
        except TimeoutError as exc:
            with self._lock:
                behind = [d for d in drones if self.state[d] is None or not predicate(self.state[d])]
            raise TimeoutError(f"{exc} ({'; '.join(self.describe(d) for d in behind)})") from None

    def describe(self, drone: str) -> str:
        """Where ``drone`` stands, for a message: its mode and flags and how long ago its state came."""
        with self._lock:
            st, heard = self.state[drone], self.heard_ns[drone]
        if st is None:
            return f"{drone}: no state heard"
        flags = "|".join(f.name for f in P.StateFlag if st.flags & f) or "none"
        age = (time.monotonic_ns() - heard) * 1e-9
        return f"{drone}: mode {st.mode.name}, flags {flags}, its state {age:.2f} s old"

    def unsynced(self) -> list[str]:
        """The drones whose latest state does not say ``CLOCK_SYNCED`` (or that were never heard)."""
        with self._lock:
            return [d for d in self.drones if self.state[d] is None or not self.state[d].has(P.StateFlag.CLOCK_SYNCED)]

    def clock_diagnosis(self, drones: list[str]) -> str:
        """Why these drones are not synchronised, as far as this end can tell: whether their requests arrived."""
        with self._lock:
            answered = dict(self.clock_answered)
        why = []
        for d in drones:
            if answered.get(d, 0) == 0:
                why.append(f"{d}: none of its requests arrived here ({P.clock_request_key(d)}: is the time server on "
                           "this computer, and may the drone publish there?)")
            else:
                why.append(f"{d}: {answered[d]} of its requests answered, so it found their round trips longer than "
                           "its clock_sync.max_rtt_s (configs/onboard.yaml) or did not receive the replies "
                           f"({P.clock_reply_key(d)}); its stderr says which")
        return "; ".join(why)

    def check_clocks(self, max_gap_s: float) -> None:
        """Raise ``RuntimeError`` if a drone is not synchronised to this computer's clock, or its state stamps are
        further than ``max_gap_s`` from this clock at their receipt (best case over its synchronised states).

        Planners extrapolate one drone's state to another's stamp, the referee judges stamps against its clock
        and the drones sample references on theirs: every stamp must be on one clock. The drones convert theirs
        by the offset they measure against this link's time server; a gap left means that went wrong (a time
        server on another computer than the mocap's, a clock that jumped)."""
        unsynced = self.unsynced()
        if unsynced:
            raise RuntimeError(f"clock not synchronised: {', '.join(unsynced)} did not measure their clock's offset "
                               f"to this computer's ({self.clock_diagnosis(unsynced)})")
        with self._lock:
            gaps = dict(self.clock_gap_ns)
        off = {d: g * 1e-9 for d, g in gaps.items() if g is not None and abs(g * 1e-9) > max_gap_s}
        if off:
            listed = ", ".join(f"{d} {g:+.3f} s" for d, g in off.items())
            raise RuntimeError(
                f"clock mismatch: the state stamps of {listed} differ from this computer's clock at receipt by more "
                f"than {max_gap_s} s (configs/hil.yaml: groundstation.max_clock_gap_s), though the drones say "
                "they are synchronised: is the mocap stamping on another computer's clock than this one's?")

    # ------------------------------------------------------------------------------------------ commands
    def send(self, drone: str, kind: P.CommandKind, target=(0.0, 0.0, 0.0), yaw: float = 0.0,
             duration_s: float = 0.0) -> int:
        seq = next(self._seq)
        cmd = P.Command(kind, time.monotonic_ns(), np.asarray(target, dtype=float), yaw, duration_s, seq)
        self._cmd_pubs[drone].put(cmd.encode())
        return seq

    def command(self, drone: str, kind: P.CommandKind, timeout: float = 2.0, **kwargs) -> P.CommandResult:
        """Send a command and wait for the drone's state to acknowledge it; resend once a second."""
        seq = self.send(drone, kind, **kwargs)
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.wait_for(lambda seq=seq: self.state[drone] is not None
                              and self.state[drone].last_command_seq == seq,
                              min(1.0, max(deadline - time.monotonic(), 0.01)), f"{drone} to acknowledge {kind.name}")
                return self.state[drone].last_command_result
            except TimeoutError:
                if time.monotonic() >= deadline:
                    raise
                seq = self.send(drone, kind, **kwargs)

    def inject_fault(self, drone: str, kind: P.FaultKind, duration_s: float) -> None:
        self._fault_pubs[drone].put(P.SimFault(time.monotonic_ns(), kind, duration_s).encode())

    def silent_s(self, drone: str) -> float | None:
        """Seconds since this drone's latest state arrived (None: never heard)."""
        heard = self.heard_ns[drone]
        return None if heard is None else (time.monotonic_ns() - heard) * 1e-9

    def crashes(self) -> dict[str, float]:
        with self._lock:
            return {d: e.value for d, evs in self.events.items() for e in evs if e.kind is P.SimEventKind.CRASH}

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
