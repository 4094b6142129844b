"""``race.mcap``: a chunked, indexed, compressed MCAP file that a crash leaves readable up to its last chunk.

The ``mcap`` writer keeps the chunk in progress in memory and writes each finished chunk (with its message
indexes) to the file in one piece. It writes through :class:`_WriteThrough`, which hands every write to the OS
at once (no user-space buffer), so a process killed with SIGKILL loses only the chunk in progress; a chunk is
closed when it holds ``chunk_size_bytes`` or ``flush_interval_s`` of wall time after the previous one.
Metadata records (what the race is) are written, outside chunks, as soon as they are added.
:meth:`McapSink.close` writes the summary (chunk indexes, statistics) and the footer, and syncs the file.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from mcap.writer import CompressionType, Writer

from groundstation.recording.config import McapSettings
from groundstation.recording.schemas import Topic

LIBRARY = "racing-stack groundstation.recording"
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


class _WriteThrough:
    """A minimal binary file for the MCAP writer: ``write`` goes straight to the file descriptor."""

    def __init__(self, path: Path):
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0

    def write(self, data) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        self._pos += len(data)
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def sync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class McapSink:
    """Writes recorded messages to an MCAP file. Not thread-safe: the recorder serialises calls."""

    def __init__(self, path: Path | str, settings: McapSettings):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._settings = settings
        self._file = _WriteThrough(self.path)
        self._writer = Writer(self._file, chunk_size=settings.chunk_size_bytes,
                              compression=_COMPRESSION[settings.compression])
        self._writer.start(profile="", library=LIBRARY)
        self._schemas: dict[tuple[str, str], int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self._last_flush = time.monotonic()
        self._closed = False

    def declare(self, topic: Topic) -> int:
        """Register ``topic``'s channel (and its schema, once); its channel id."""
        channel = self._channels.get(topic.name)
        if channel is not None:
            return channel
        key = (topic.schema.name, topic.schema.encoding)
        schema_id = 0 if not topic.schema.encoding else self._schemas.get(key)  # 0: a channel without schema
        if schema_id is None:
            schema_id = self._writer.register_schema(topic.schema.name, topic.schema.encoding, topic.schema.data)
            self._schemas[key] = schema_id
        channel = self._writer.register_channel(topic.name, topic.schema.message_encoding, schema_id)
        self._channels[topic.name] = channel
        self._sequence[channel] = 0
        return channel

    def write(self, topic: Topic, t_ns: int, data: bytes) -> None:
        channel = self._channels.get(topic.name)
        if channel is None:
            channel = self.declare(topic)
        seq = self._sequence[channel] = self._sequence[channel] + 1
        self._writer.add_message(channel, t_ns, data, t_ns, seq)
        if time.monotonic() - self._last_flush >= self._settings.flush_interval_s:
            self.flush()

    def metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record, on disk at once."""
        self._writer.add_metadata(name, data)

    def flush(self) -> None:
        """Close the chunk in progress: everything so far survives a crash."""
        self._writer.flush()
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Summary, indexes and footer; the file is complete. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
            self._file.sync()
        finally:
            self._file.close()
