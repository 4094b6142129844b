"""Settings of recording, replay and live view (``configs/recording.yaml``), as typed frozen dataclasses."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import configs
from planners.config import load_config, require


@dataclass(frozen=True)
class McapSettings:
    """How ``race.mcap`` is written: chunked, indexed, compressed per chunk."""

    chunk_size_bytes: int                         # a chunk closes once it holds this much, uncompressed
    flush_interval_s: float                       # ... or this much wall time after the previous one
    compression: Literal["zstd", "lz4", "none"]

    def __post_init__(self):
        require(self.chunk_size_bytes >= 1024, "chunk_size_bytes", "must be at least 1024 bytes")
        require(self.flush_interval_s > 0, "flush_interval_s", "must be positive seconds")


@dataclass(frozen=True)
class RecorderSettings:
    batch_samples: int           # samples stashed before they are encoded and written together

    def __post_init__(self):
        require(self.batch_samples >= 1, "batch_samples", "must be >= 1")


@dataclass(frozen=True)
class SceneSettings:
    """The Foxglove 3-D scene: rates in race time, sizes in metres."""

    rate_hz: float               # /scene/drones and /tf
    track_period_s: float        # /scene/track re-sent this often
    centre_line_step_m: float
    drone_radius_m: float
    line_thickness_m: float
    gate_bar_m: float

    def __post_init__(self):
        require(self.rate_hz > 0, "rate_hz", "must be positive")
        require(self.track_period_s > 0, "track_period_s", "must be positive seconds")
        for name in ("centre_line_step_m", "drone_radius_m", "line_thickness_m", "gate_bar_m"):
            require(getattr(self, name) > 0, name, "must be positive metres")


@dataclass(frozen=True)
class LiveSettings:
    """``race --view``: the Foxglove WebSocket server."""

    host: str
    port: int                    # 0: any free port
    realtime_factor: float       # race seconds per wall second the fast world is paced to (0: unpaced)
    wait_for_client_s: float     # wait this long at the start for a viewer to subscribe

    def __post_init__(self):
        require(0 <= self.port <= 65535, "port", f"must be a TCP port, got {self.port}")
        require(self.realtime_factor >= 0, "realtime_factor", "must be >= 0")
        require(self.wait_for_client_s >= 0, "wait_for_client_s", "must be >= 0 seconds")


@dataclass(frozen=True)
class ReplaySettings:
    """``replay --publish``: the Zenoh peer it opens (multicast scouting off, explicit endpoints)."""

    connect: tuple[str, ...]
    listen: tuple[str, ...]
    key_prefix: str
    wait_for_subscriber_s: float

    def __post_init__(self):
        require(bool(self.connect) or bool(self.listen), "connect", "give at least one connect or listen endpoint")
        require(self.wait_for_subscriber_s >= 0, "wait_for_subscriber_s", "must be >= 0 seconds")


@dataclass(frozen=True)
class RecordingConfig:
    recorder: RecorderSettings
    mcap: McapSettings
    scene: SceneSettings
    live: LiveSettings
    replay: ReplaySettings


def load_recording_config(path: str | Path | None = None) -> RecordingConfig:
    """``configs/recording.yaml``, or the file at ``path``."""
    return load_config(RecordingConfig, path if path is not None else configs.CONFIG_DIR / "recording.yaml")
