"""Live view: the recorded messages served over the Foxglove WebSocket protocol (``foxglove-sdk``).

:class:`LiveView` is a sink like :class:`~groundstation.recording.mcap_sink.McapSink`: it gets the very bytes
the file gets, on the same topics with the same schemas, so Foxglove shows a live race exactly as it shows its
recording. It binds to 127.0.0.1 unless told otherwise. A viewer that subscribes late is sent the latest
message of each *latched* topic (the track) at once. :meth:`pace` holds the fast world to a chosen real-time
factor so a race can be watched as it happens (the simulated clock, and so the race, is unaffected).
"""

from __future__ import annotations

import threading
import time

import foxglove
from foxglove.websocket import Capability

from groundstation.recording.config import LiveSettings
from groundstation.recording.schemas import Topic


class _Listener:
    """foxglove-sdk server listener: counts subscriptions and replays latched messages to new subscribers."""

    def __init__(self, view: LiveView):
        self._view = view

    def on_subscribe(self, client, channel) -> None:
        self._view._subscribed(channel.topic)

    def on_unsubscribe(self, client, channel) -> None:
        return None


class LiveView:
    """A Foxglove WebSocket server on ``host:port`` (port 0: a free one, see :attr:`port`)."""

    def __init__(self, settings: LiveSettings, latched: tuple[str, ...] = (), host: str | None = None,
                 port: int | None = None, name: str = "racing-stack race"):
        self._settings = settings
        self._context = foxglove.Context()
        self._channels: dict[str, foxglove.Channel | None] = {}
        self._latched_topics = set(latched)
        self._latest: dict[str, tuple[int, bytes]] = {}
        self._lock = threading.Lock()
        self._any_subscription = threading.Event()
        self._server = foxglove.start_server(
            name=name, host=host or settings.host, port=settings.port if port is None else port,
            context=self._context, server_listener=_Listener(self), capabilities=[Capability.Time])
        self._wall0: float | None = None
        self._t0 = 0.0

    @property
    def port(self) -> int:
        return self._server.port

    def declare(self, topic: Topic) -> None:
        """Advertise ``topic`` to viewers; a topic without a schema (the raw wire traffic of a HIL race, which a
        viewer could not decode) is not served."""
        if topic.name in self._channels:
            return
        if not topic.schema.encoding and topic.schema.message_encoding not in ("", "json"):
            self._channels[topic.name] = None
            return
        schema = (foxglove.Schema(name=topic.schema.name, encoding=topic.schema.encoding, data=topic.schema.data)
                  if topic.schema.encoding else None)
        self._channels[topic.name] = foxglove.Channel(topic.name, schema=schema,
                                                      message_encoding=topic.schema.message_encoding,
                                                      context=self._context)

    def write(self, topic: Topic, t_ns: int, data: bytes) -> None:
        if topic.name not in self._channels:
            self.declare(topic)
        channel = self._channels[topic.name]
        if channel is None:
            return
        if topic.name in self._latched_topics:
            with self._lock:
                self._latest[topic.name] = (t_ns, data)
        channel.log(data, log_time=t_ns)

    def _subscribed(self, topic: str) -> None:
        with self._lock:
            latest = self._latest.get(topic)
        if latest is not None:
            self._channels[topic].log(latest[1], log_time=latest[0])
        self._any_subscription.set()

    def wait_for_viewer(self, timeout_s: float) -> bool:
        """Block until some viewer subscribes to a topic (or ``timeout_s`` passes); whether one did."""
        return self._any_subscription.wait(timeout_s)

    def pace(self, t_s: float) -> None:
        """Tell viewers the race time ``t_s``; sleep so that it is not ahead of the wall clock times
        ``realtime_factor``."""
        self._server.broadcast_time(round(t_s * 1e9))
        factor = self._settings.realtime_factor
        if factor <= 0:
            return
        now = time.monotonic()
        if self._wall0 is None:
            self._wall0, self._t0 = now, t_s
            return
        ahead = self._wall0 + (t_s - self._t0) / factor - now
        if ahead > 0:
            time.sleep(ahead)

    def metadata(self, name: str, data: dict[str, str]) -> None:
        """Viewers get no file metadata; nothing to do."""

    def close(self) -> None:
        self._server.stop()
