"""Recording, replay and live view (issue 7, design.md §9).

* :mod:`.recorder` — :class:`RaceRecorder`, the ``recorder`` hook of ``run_race``: every sample, plan and
  referee event of a race to its sinks;
* :mod:`.mcap_sink` — ``race.mcap``, chunked and indexed, readable up to its last chunk after a crash;
* :mod:`.live` — the same messages over the Foxglove WebSocket protocol (``race --view``);
* :mod:`.schemas`, :mod:`.encode` — topics, schemas (Foxglove's and ours), message building;
* :mod:`.reader` — reading a recording back, complete or cut short;
* :mod:`.replay` — ``groundstation replay``: ``--info``, ``--judge``, ``--plot``, ``--publish``;
* :mod:`.zenoh_io` — topic <-> Zenoh key, and :class:`~.zenoh_io.ZenohTap`, which records the raw traffic of
  Zenoh key expressions (HIL and live races).
"""
