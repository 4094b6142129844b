"""The race recorder: the ``recorder`` hook of :func:`groundstation.race.run_race`, writing every referee sample,
every plan and every referee event to its sinks (``race.mcap``, the live view, or both).

What goes where (topics and schemas: :mod:`groundstation.recording.schemas`):

* at the start, MCAP metadata ``race`` (setup, players, seed, the track file's content, rules, planner and
  world configs, the starting attacker and start progress: all that re-judging needs) and ``provenance`` (git
  revision, model checkpoints with their SHA-256, versions);
* every referee sample: every drone's state with the referee's roles and scores, and its new events; at
  ``scene.rate_hz`` the drones' scene and ``/tf``; every ``scene.track_period_s`` the track's scene;
* every plan: the plan (horizon, opponent prediction, timing, status) and its scene;
* at the finish: ``/race/result`` and metadata ``result``, both ``result.json``'s dictionary.

HIL and live races add the raw traffic of the Zenoh key space (mocap, estimates, motor commands) through
:meth:`RaceRecorder.write_raw`, which is thread-safe (see :class:`groundstation.recording.zenoh_io.ZenohTap`).
"""

from __future__ import annotations

import hashlib
import json
import platform
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np

from groundstation.recording import encode, schemas
from groundstation.recording.config import RecordingConfig, load_recording_config
from groundstation.recording.schemas import SchemaDef, Topic
from planners.config import to_mapping

#: MCAP metadata record names.
META_RACE, META_PROVENANCE, META_RESULT = "race", "provenance", "result"
#: Topics a late live viewer is sent at once.
LATCHED_TOPICS = (schemas.SCENE_TRACK,)

_REPO = Path(__file__).resolve().parents[2]


def git_revision(cwd: Path = _REPO) -> dict[str, str]:
    """``{"revision": <sha or "unknown">, "dirty": "true"/"false"/"unknown"}`` of the checkout at ``cwd``."""
    def git(*args: str) -> str | None:
        try:
            out = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=5)
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout.strip() if out.returncode == 0 else None

    rev = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no") if rev else None
    return {"revision": rev or "unknown", "dirty": "unknown" if status is None else str(bool(status)).lower()}


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _checkpoints(players: Sequence[str], track_name: str) -> dict[str, dict | None]:
    from planners.registry import checkpoint_path

    out: dict[str, dict | None] = {}
    for name in players:
        path = checkpoint_path(name, track_name)
        out[name] = None if path is None else {"path": str(path), "sha256": _sha256(path)}
    return out


class RaceRecorder:
    """Records one race to ``sinks`` (each with ``declare``, ``write``, ``metadata``, ``close``; a sink may
    also ``pace`` the race and ``wait_for_viewer``). Use as the ``recorder`` of ``run_race``; it closes its
    sinks when the race finishes (or on :meth:`close`, e.g. after an error).

    The hooks copy what they are shown and return; the copies are encoded and written every
    ``recorder.batch_samples`` samples, in one go (encoding in a tight loop runs about twice as fast as
    interleaved with the planners). A pacing sink (the live view) gets every sample at once.
    """

    def __init__(self, sinks: Sequence, config: RecordingConfig | None = None, extra_metadata: dict | None = None):
        self.config = config or load_recording_config()
        self.sinks = list(sinks)
        self.extra_metadata = dict(extra_metadata or {})
        self.busy_s = 0.0            # wall time spent in this recorder's hooks (the cost of recording)
        self._lock = threading.Lock()
        self._topics: dict[str, Topic] = {}
        self._names: list[str] = []
        self._pending: list[tuple] = []
        self._next_scene = 0.0
        self._next_track = 0.0
        self._track = None
        self._track_msg = None
        self._rules = None
        self._closed = False
        self._pacers = [s for s in self.sinks if hasattr(s, "pace")]
        self._batch = 1 if self._pacers else self.config.recorder.batch_samples

    # ------------------------------------------------------------------ run_race hooks
    def start(self, race) -> None:
        """The race is set up (``race``: :class:`groundstation.race.RaceStart`); nothing has moved yet."""
        t_start = time.perf_counter()
        setup = race.setup
        self._names = list(setup.players)
        self._track, self._rules = race.track, race.rules
        topics = schemas.race_topics(len(self._names))
        self._topics = {t.name: t for t in topics}
        self._scene_period = 1.0 / self.config.scene.rate_hz
        race_meta = {
            "setup": json.dumps(asdict(setup)),
            "players": json.dumps(self._names),
            "seed": str(setup.seed),
            "attacker0": str(race.attacker0),
            "start_progress": json.dumps([float(x) for x in race.start_progress]),
            "sim_dt_s": repr(float(race.sim_dt_s)),
            "track_name": race.track.name,
            "track_source": race.track.source,
            "track_spec": json.dumps(to_mapping(race.track.spec)),
            "rules": json.dumps(to_mapping(race.rules)),
            "planner_config": json.dumps(to_mapping(race.planner_config)),
            "world_config": json.dumps(to_mapping(race.world_config)),
            "recording_config": json.dumps(to_mapping(self.config)),
            **{k: str(v) for k, v in self.extra_metadata.items()},
        }
        provenance = {**{f"git_{k}": v for k, v in git_revision().items()},
                      "checkpoints": json.dumps(_checkpoints(self._names, race.track.name)),
                      "python": platform.python_version(), "numpy": np.__version__,
                      "command": json.dumps(sys.argv), "created_unix_ns": str(time.time_ns())}
        with self._lock:
            for sink in self.sinks:
                for topic in topics:
                    sink.declare(topic)
                sink.metadata(META_RACE, race_meta)
                sink.metadata(META_PROVENANCE, provenance)
        self.busy_s += time.perf_counter() - t_start
        if self._pacers and self.config.live.wait_for_client_s > 0:
            self._write(0, [(schemas.SCENE_TRACK, self._track_scene(0))])
            for sink in self._pacers:
                sink.wait_for_viewer(self.config.live.wait_for_client_s)

    def sample(self, t: float, p: np.ndarray, v: np.ndarray, a: np.ndarray, referee, events) -> None:
        """One referee sample: positions, velocities, accelerations (n, 3) at race time ``t`` (s), the
        referee after judging it, and the events it raised."""
        t_start = time.perf_counter()
        n = referee.n
        self._pending.append((
            _SAMPLE, t, p.copy(), v.copy(), a.copy(), referee.progress.copy(),
            [referee.laps_completed(i) for i in range(n)], referee.attacker if n == 2 else None, referee.defender,
            referee.time_as_defender.copy(), referee.overtakes, referee.finished, tuple(events)))
        if len(self._pending) >= self._batch:
            self._drain()
        self.busy_s += time.perf_counter() - t_start
        for sink in self._pacers:
            sink.pace(t)

    def plan(self, t: float, player: int, plan, wall_s: float, cpu_s: float, activation_s: float) -> None:
        """A planning step of ``player`` observed at ``t``: its plan, wall and thread-CPU seconds, and when the
        world applies it."""
        t_start = time.perf_counter()
        self._pending.append((_PLAN, t, player, plan, wall_s, cpu_s, activation_s))
        self.busy_s += time.perf_counter() - t_start

    def finish(self, outcome) -> None:
        """The race is over (``outcome``: :class:`groundstation.race.RaceOutcome`): write the verdict, close."""
        from groundstation.outputs import result_dict

        t_start = time.perf_counter()
        self._drain()
        data = json.dumps(result_dict(outcome)).encode()
        with self._lock:
            for sink in self.sinks:
                sink.write(self._topics[schemas.RESULT], schemas.to_ns(outcome.result.duration), data)
                sink.metadata(META_RESULT, {"result": data.decode()})
        self.busy_s += time.perf_counter() - t_start
        self.close()

    # ------------------------------------------------------------------ encoding
    def _drain(self) -> None:
        """Encode and write everything the hooks stashed, in order."""
        pending, self._pending = self._pending, []
        out = []
        for item in pending:
            if item[0] is _SAMPLE:
                self._encode_sample(item, out)
            else:
                _, t, player, plan, wall_s, cpu_s, activation_s = item
                t_ns = schemas.to_ns(t)
                out.append((t_ns, schemas.plan_topic(player), encode.plan_message(
                    t_ns, player, self._names[player], plan, wall_s, cpu_s, activation_s)))
                if plan.status.has_new_plan:
                    out.append((t_ns, schemas.SCENE_PLANS, encode.plan_scene(t_ns, player, plan, self.config.scene)))
        with self._lock:
            for t_ns, name, msg in out:
                topic = self._topics[name]
                data = msg if isinstance(msg, bytes) else msg.SerializeToString()
                for sink in self.sinks:
                    sink.write(topic, t_ns, data)

    def _encode_sample(self, item: tuple, out: list) -> None:
        _, t, p, v, a, progress, laps, attacker, defender, tad, overtakes, finished, events = item
        t_ns = schemas.to_ns(t)
        out.append((t_ns, schemas.SAMPLE, encode.sample_message(t_ns, p, v, a, progress, laps, attacker, defender,
                                                                tad, overtakes, finished)))
        out.extend((t_ns, schemas.EVENTS, encode.event_message(event)) for event in events)
        if t >= self._next_track - 1e-9:
            self._next_track = t + self.config.scene.track_period_s
            out.append((t_ns, schemas.SCENE_TRACK, self._track_scene(t_ns)))
        if t >= self._next_scene - 1e-9:
            self._next_scene = t + self._scene_period
            attitudes = [encode.flat_attitude(ai, vi) for ai, vi in zip(a.tolist(), v.tolist(), strict=True)]
            labels = [f"P{i} {name}" + ("" if attacker is None else (" A" if i == attacker else " D"))
                      for i, name in enumerate(self._names)]
            out.append((t_ns, schemas.SCENE_DRONES, encode.drones_scene(
                t_ns, p, attitudes, labels, defender, self._rules.collision_radius_m, self.config.scene)))
            out.append((t_ns, schemas.TF, encode.transforms(t_ns, p, attitudes)))

    def _track_scene(self, t_ns: int):
        """The track's scene, built once; later copies differ only in their time stamps."""
        if self._track_msg is None:
            self._track_msg = encode.track_scene(self._track, self.config.scene, t_ns)
        for entity in self._track_msg.entities:
            schemas.stamp(entity.timestamp, t_ns)
        return self._track_msg.SerializeToString()

    def _write(self, t_ns: int, messages) -> None:
        with self._lock:
            for name, data in messages:
                for sink in self.sinks:
                    sink.write(self._topics[name], t_ns, data)

    # ------------------------------------------------------------------ other traffic
    def write_raw(self, topic: str, t_ns: int, data: bytes, message_encoding: str = "",
                  schema: SchemaDef | None = None) -> None:
        """Record a message that arrived from elsewhere (e.g. a Zenoh sample), from any thread, at once."""
        with self._lock:
            if self._closed:
                return
            entry = self._topics.get(topic)
            if entry is None:
                entry = self._topics[topic] = Topic(topic, schema or SchemaDef("", "", b"", message_encoding))
            for sink in self.sinks:
                sink.write(entry, t_ns, bytes(data))

    def close(self) -> None:
        """Write what is pending and close every sink (idempotent)."""
        if self._closed:
            return
        errors = []
        try:
            self._drain()
        except Exception as exc:  # close the sinks all the same
            errors.append(exc)
        with self._lock:
            self._closed = True
            for sink in self.sinks:
                try:
                    sink.close()
                except Exception as exc:
                    errors.append(exc)
        if errors:
            raise errors[0]

    def __enter__(self) -> RaceRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_SAMPLE, _PLAN = object(), object()


def mcap_recorder(path: Path | str, config: RecordingConfig | None = None, live=None) -> RaceRecorder:
    """A recorder writing ``path`` (and serving ``live``, a :class:`~groundstation.recording.live.LiveView`,
    if given)."""
    from groundstation.recording.mcap_sink import McapSink

    config = config or load_recording_config()
    sinks = [McapSink(path, config.mcap)]
    if live is not None:
        sinks.append(live)
    return RaceRecorder(sinks, config)
