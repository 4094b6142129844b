# Recording, replay and live view (groundstation/recording, README "Recording, replay and live view").
# Times in seconds, sizes in bytes, lengths in metres.
recorder:
  batch_samples: 25           # samples stashed, then encoded and written together (cache-friendly; live view: 1)
mcap:
  chunk_size_bytes: 262144    # a chunk is closed once it holds this much (uncompressed) ...
  flush_interval_s: 0.5       # ... or this much wall time after the last one: a crash loses at most this much
  compression: zstd           # zstd | lz4 | none
scene:                        # the Foxglove 3-D scene
  rate_hz: 25.0               # /scene/drones, /tf and referee roles per race second (states: every sample)
  track_period_s: 2.0         # /scene/track is sent again this often (race time), so a late live viewer gets it
  centre_line_step_m: 0.1     # spacing of the drawn centre line and track-limit edges
  drone_radius_m: 0.12
  line_thickness_m: 0.03
  gate_bar_m: 0.06            # thickness of a drawn gate frame
live:                         # groundstation race --view: Foxglove WebSocket server
  host: 127.0.0.1
  port: 8765
  realtime_factor: 1.0        # pace the fast world to this many race seconds per wall second (0: unpaced)
  wait_for_client_s: 0.0      # before the start, wait up to this long for a viewer to subscribe
replay:                       # groundstation replay --publish: Zenoh peer, multicast scouting off
  connect: ["tcp/127.0.0.1:7447"]
  listen: []
  key_prefix: ""              # published key = prefix + topic without its leading "/"
  wait_for_subscriber_s: 2.0  # wait up to this long for a matching subscriber before the first message
