"""``groundstation replay FILE``: a recording back into a summary, a verdict, plots, or live traffic.

* :func:`info` — duration, topics and message counts, players, the verdict, whether the file is complete.
* :func:`rejudge` — the referee (:func:`groundstation.referee.judge`, the one implementation) over the recorded
  samples, compared with the recorded verdict and the recorded referee events.
* :func:`plot` — ``trajectories.png`` and ``timing.png`` (:mod:`groundstation.plots`) from the file.
* :func:`rewrite` — a cut file's readable part as a new, complete and indexed file (``--repair``).
* :func:`publish` — every recorded message (or a topic / time selection) back onto Zenoh at its recorded
  timing, scaled by a rate, optionally looped, like ``ros2 bag play``.
"""

from __future__ import annotations

import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from groundstation.recording.reader import RaceData, Recording, race_data
from groundstation.referee import RaceEvent, RaceResult, Referee, judge

#: Numbers in a verdict agree when within this (they are rounded to 1e-4 in ``result.json``).
VERDICT_TOLERANCE = 2e-4
#: Event times agree when within this, s (recorded at 1 ns resolution).
EVENT_TOLERANCE_S = 1e-6
_REFEREE_KEYS = ("winner", "reason", "rule", "time_as_defender", "laps", "violations", "duration", "lap_times",
                 "overtakes", "events")


# ----------------------------------------------------------------------------- --info
def info(rec: Recording) -> str:
    """A human-readable summary of a recording."""
    lines = [f"{rec.path}: {rec.path.stat().st_size / 1e6:.2f} MB, {rec.chunks} chunks, "
             + ("complete" if rec.complete else f"INCOMPLETE (cut short: {rec.error or 'no footer'}); "
                "read up to its last whole chunk")]
    lines.append(f"duration {rec.duration_ns * 1e-9:.3f} s, {len(rec.messages)} messages")
    try:
        race = race_data(rec)
    except ValueError:
        race = None
    if race is not None:
        s = race.setup
        mode = s.get("mode", {}).get("kind", "?")
        lines.append(f"race: {', '.join(f'P{i} {n}' for i, n in enumerate(race.players))} on {race.track.name}, "
                     f"{race.rules.speed} speed, {mode} mode, seed {s.get('seed')}, {race.rules.laps} laps; "
                     f"starting attacker P{race.attacker0}")
        rev = race.provenance.get("git_revision", "unknown")
        dirty = " (uncommitted changes)" if race.provenance.get("git_dirty") == "true" else ""
        lines.append(f"recorded from git revision {rev}{dirty}")
    width = max([5] + [len(t) for t in rec.counts()])
    lines.append(f"{'topic':{width}s} {'schema':28s} {'messages':>8s}")
    for channel in sorted(rec.channels.values(), key=lambda c: c.id):
        schema = rec.schemas.get(channel.schema_id)
        name = schema.name if schema is not None else f"({channel.message_encoding or 'raw'})"
        lines.append(f"{channel.topic:{width}s} {name:28s} {rec.counts().get(channel.topic, 0):8d}")
    if race is not None:
        lines.append("verdict: " + (_verdict(race.result) if race.result is not None else
                                    f"none recorded (the recording stops at t = {race.t[-1]:.2f} s)"
                                    if len(race.t) else "none recorded"))
    return "\n".join(lines)


def _verdict(result: dict) -> str:
    if result.get("winner") is None:
        return f"draw ({result.get('reason')})"
    return (f"player {result['winner']} wins ({result.get('reason')}"
            + (f", {result['rule']}" if result.get("rule") else "") + f"), {result.get('overtakes')} overtakes")


# ----------------------------------------------------------------------------- --judge
@dataclass
class JudgeReport:
    """``agrees``: the re-judged race matches what was recorded; ``differences`` says where not."""

    result: RaceResult
    complete: bool
    agrees: bool
    differences: list[str]
    samples: int

    def describe(self) -> str:
        r = self.result
        head = (f"re-judged {self.samples} samples to t = {r.duration:.2f} s: "
                + (f"player {r.winner} wins ({r.reason})" if r.winner is not None else f"draw ({r.reason})")
                + f", {r.overtakes} overtakes, {len(r.events)} events")
        scope = ("recorded verdict and events" if self.complete else
                 "recorded events (no recorded verdict: the recording stops before the finish)")
        if self.agrees:
            return f"{head}\nagrees with the {scope}"
        return f"{head}\nDISAGREES with the {scope}:\n" + "\n".join(f"  {d}" for d in self.differences[:20])


def rejudge(race: RaceData) -> JudgeReport:
    """Run the referee over the recorded samples; compare with the recorded verdict (if the race finished in
    the recording) and with the recorded referee events before the last sample."""
    if len(race.t) == 0:
        raise ValueError("the recording holds no referee sample")
    result = judge_states(race)
    diffs: list[str] = []
    if race.result is not None:
        mine = result.to_dict()
        for key in _REFEREE_KEYS:
            diffs += _differences(race.result.get(key), mine.get(key), key)
    t_last = float(race.t[-1])
    # The last sample's events may sit in a chunk the crash lost: compare the events before it.
    recorded = [e for e in race.events if e.t < t_last - EVENT_TOLERANCE_S]
    again = [e for e in result.events if e.t < t_last - EVENT_TOLERANCE_S]
    if len(recorded) != len(again):
        diffs.append(f"events: {len(recorded)} recorded, {len(again)} re-judged before t = {t_last:.2f} s")
    for k, (a, b) in enumerate(zip(recorded, again, strict=False)):
        if (a.kind, a.player, a.detail) != (b.kind, b.player, b.detail) or abs(a.t - b.t) > EVENT_TOLERANCE_S:
            diffs.append(f"event {k}: recorded {a.kind} P{a.player} at {a.t:.4f} s ({a.detail}); re-judged "
                         f"{b.kind} P{b.player} at {b.t:.4f} s ({b.detail})")
    return JudgeReport(result, race.result is not None, not diffs, diffs, len(race.t))


#: Rulings a referee cannot make from states alone (rule -> the Referee method that makes them): the race loop
#: rules them and the recording keeps them as violation events ``"<rule>: <detail>"``.
EXTERNAL_RULINGS = {"NP": "no_valid_plan"}  # left without a valid plan (groundstation.race)


def judge_states(race: RaceData) -> RaceResult:
    """The referee (:func:`groundstation.referee.judge`) over the recorded samples; the recorded rulings it cannot
    make from states (:data:`EXTERNAL_RULINGS`) are handed to it at their recorded times, as the race did, and so
    is a recorded finish from outside (``RaceEvent.external_finish``: a crash, a lost drone, a referee that fell
    behind), after the samples judged before it."""
    external = []
    for e in race.events:
        rule, _, detail = e.detail.partition(": ")
        method = EXTERNAL_RULINGS.get(rule) if e.kind == "violation" else None
        if method is not None and hasattr(Referee, method):
            external.append((e.t, method, e.player, detail))
    # (the verdict's list too: a finish ruled as the recording stopped can miss the events topic)
    verdict = [RaceEvent(**e) for e in (race.result or {}).get("events", [])]
    stop = next((e for e in [*race.events, *verdict] if e.external_finish), None)
    if not external and stop is None:
        return judge(race.track, race.rules, race.t, race.p, race.v, race.attacker0, race.start_progress)
    ref = Referee(race.track, race.rules, race.attacker0, race.p.shape[1], race.start_progress)
    for k in range(len(race.t)):
        t = float(race.t[k])
        if stop is not None and t > stop.t + EVENT_TOLERANCE_S:
            break
        ref.update(t, race.p[k], race.v[k])
        for t_event, method, player, detail in external:
            if abs(t_event - t) <= EVENT_TOLERANCE_S:
                getattr(ref, method)(t, player, detail)
        if ref.finished:
            break
    if stop is not None:
        ref.finish(stop.t, stop.detail)
    return ref.result()


def _differences(a, b, where: str) -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for key in sorted(set(a) | set(b)):
            out += _differences(a.get(key), b.get(key), f"{where}.{key}")
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{where}: {len(a)} recorded, {len(b)} re-judged"]
        out = []
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            out += _differences(x, y, f"{where}[{k}]")
        return out
    numbers = (int, float)
    if isinstance(a, numbers) and isinstance(b, numbers) and not isinstance(a, bool) and not isinstance(b, bool):
        return [] if math.isclose(a, b, rel_tol=0.0, abs_tol=VERDICT_TOLERANCE) else [f"{where}: {a} != {b}"]
    return [] if a == b else [f"{where}: recorded {a!r}, re-judged {b!r}"]


# ----------------------------------------------------------------------------- --plot
def plot(race: RaceData, out: Path) -> list[Path]:
    """``trajectories.png`` (with the re-judged events) and ``timing.png`` in folder ``out``."""
    from groundstation.plots import plot_timing, plot_trajectories

    out = Path(out)
    mode = race.setup.get("mode", {}).get("kind", "?")
    title = f"{race.track.name}, {race.rules.speed} speed, {mode}, seed {race.setup.get('seed')} (replayed)"
    result = judge_states(race)
    paths = [out / "trajectories.png", out / "timing.png"]
    plot_trajectories(race.track, race.t, race.p, result, race.players, paths[0], title)
    plot_timing(race.players, [pl.t for pl in race.plans], [pl.solve_ms for pl in race.plans],
                [pl.cpu_ms for pl in race.plans], paths[1], title)
    return paths


# ----------------------------------------------------------------------------- --repair
def rewrite(rec: Recording, path: Path, settings, transform: Callable | None = None) -> int:
    """Write ``rec``'s metadata and messages to a new, complete (indexed) MCAP file at ``path`` (atomically: a
    temporary file beside it, renamed when complete); ``transform`` (topic, bytes) -> bytes may change payloads
    on the way. Returns the number of messages written."""
    from groundstation.outputs import atomic_path
    from groundstation.recording.mcap_sink import McapSink
    from groundstation.recording.schemas import SchemaDef, Topic

    topics = {}
    for channel in rec.channels.values():
        schema = rec.schemas.get(channel.schema_id)
        definition = (SchemaDef(schema.name, schema.encoding, schema.data, channel.message_encoding)
                      if schema is not None else SchemaDef("", "", b"", channel.message_encoding))
        topics[channel.topic] = Topic(channel.topic, definition)
    with atomic_path(path) as tmp:
        sink = McapSink(tmp, settings)
        try:
            for name, data in rec.metadata.items():
                sink.metadata(name, data)
            for m in rec.messages:
                sink.write(topics[m.topic], m.log_time_ns, transform(m.topic, m.data) if transform else m.data)
        finally:
            sink.close()
    return len(rec.messages)


# ----------------------------------------------------------------------------- --publish
@dataclass(frozen=True)
class PublishOptions:
    """What to publish and how fast: ``rate`` x recorded speed; ``start_s``/``end_s`` seconds after the first
    recorded message; ``topics`` None for all; ``loop`` until interrupted."""

    rate: float = 1.0
    start_s: float = 0.0
    end_s: float | None = None
    topics: tuple[str, ...] | None = None
    loop: bool = False

    def __post_init__(self):
        if not self.rate > 0:
            raise ValueError(f"--rate must be positive, got {self.rate}")
        if self.start_s < 0 or (self.end_s is not None and self.end_s < self.start_s):
            raise ValueError(f"need 0 <= --start <= --end, got {self.start_s}, {self.end_s}")


def selection(rec: Recording, options: PublishOptions) -> list:
    """The messages ``options`` selects, in log-time order (file order among equal times)."""
    if not rec.messages:
        return []
    origin = min(m.log_time_ns for m in rec.messages)
    lo = origin + round(options.start_s * 1e9)
    hi = None if options.end_s is None else origin + round(options.end_s * 1e9)
    wanted = None if options.topics is None else set(options.topics)
    chosen = [m for m in rec.messages if m.log_time_ns >= lo and (hi is None or m.log_time_ns <= hi)
              and (wanted is None or m.topic in wanted)]
    return sorted(chosen, key=lambda m: m.log_time_ns)  # stable: file order among equal times


STOP_GRACE_S = 2.0  # after Ctrl-C, how long the publishing thread may take to close its session


def publish(rec: Recording, options: PublishOptions, connect: Sequence[str], listen: Sequence[str] = (),
            key_prefix: str = "", wait_for_subscriber_s: float = 0.0,
            on_message: Callable[[int], None] | None = None) -> int:
    """Put the selected messages on Zenoh, each on its topic's key at its recorded time offset divided by the
    rate; the attachment carries its recorded log time. Returns the number of messages put."""
    import zenoh

    from groundstation.recording.zenoh_io import ATTACHMENT, topic_key
    from onboard.protocol import open_session

    messages = selection(rec, options)
    if not messages:
        return 0
    encodings = {}
    for channel in rec.channels.values():
        schema = rec.schemas.get(channel.schema_id)
        enc = {"protobuf": "application/protobuf", "json": "application/json"}.get(channel.message_encoding,
                                                                                 channel.message_encoding)
        encodings[channel.topic] = f"{enc};{schema.name}" if schema is not None and schema.name else enc
    # Ctrl-C sets a flag that the loop checks between messages. The loop runs in a worker thread so that the
    # main thread stays free to take the signal: a put can block (congestion control BLOCK towards a subscriber
    # that just went away), and a handler never runs while the main thread is inside a native call.
    stop = threading.Event()
    sent = [0]
    failure: list[BaseException] = []

    def run() -> None:
        try:
            with open_session(listen=list(listen), connect=list(connect)) as session:
                publishers = {}
                for topic in dict.fromkeys(m.topic for m in messages):
                    publishers[topic] = session.declare_publisher(
                        topic_key(topic, key_prefix), encoding=zenoh.Encoding(encodings.get(topic) or "zenoh/bytes"),
                        congestion_control=zenoh.CongestionControl.BLOCK, express=True)  # no batching delay
                deadline = time.monotonic() + wait_for_subscriber_s
                while time.monotonic() < deadline and not any(p.matching_status.matching
                                                              for p in publishers.values()):
                    if stop.wait(0.01):
                        break
                t0 = messages[0].log_time_ns
                while not stop.is_set():
                    wall0 = time.perf_counter()
                    for m in messages:
                        if not _sleep_until(wall0 + (m.log_time_ns - t0) * 1e-9 / options.rate, stop):
                            break
                        publishers[m.topic].put(m.data, attachment=ATTACHMENT.pack(m.log_time_ns))
                        sent[0] += 1
                        if on_message is not None:
                            on_message(sent[0])
                    if not options.loop:
                        break
                for p in publishers.values():
                    p.undeclare()
        except BaseException as exc:  # handed to the caller's thread
            failure.append(exc)

    worker = threading.Thread(target=run, name="replay-publish", daemon=True)
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        worker.start()
        while worker.is_alive() and not stop.is_set():
            worker.join(0.05)
        if stop.is_set():
            worker.join(STOP_GRACE_S)
            if worker.is_alive():  # stuck in a put: the session cannot be closed from here, so leave at once
                print(f"interrupted; published {sent[0]} messages (a Zenoh put did not return within "
                      f"{STOP_GRACE_S} s: exiting without closing the session)", file=sys.stderr, flush=True)
                sys.stdout.flush()
                os._exit(0)
            raise KeyboardInterrupt
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    if failure:
        raise failure[0]
    return sent[0]


def _sleep_until(when: float, stop: threading.Event) -> bool:
    """Sleep to ``when`` (perf_counter seconds): the OS sleep for all but the last half millisecond, which
    is waited out on the clock. False if ``stop`` was set meanwhile."""
    while True:
        if stop.is_set():
            return False
        left = when - time.perf_counter()
        if left <= 0:
            return True
        if left > 1e-3:
            stop.wait(left - 5e-4)
        else:
            time.sleep(0)
