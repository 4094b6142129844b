# The HIL world (design.md §1, §8): the emulator that stands in for drones, flight controllers and mocap,
# and what the groundstation does around a race on it. SI units; times in seconds.
emulator:
  vehicle: agilicious            # configs/vehicles/<name>.yaml (or a path)
  physics_dt_s: 0.001            # rigid-body integration step (1 kHz)
  ground_z_m: 0.0                # the ground plane
  crash_speed_mps: 1.0           # a touchdown faster than this is a crash
  truth_rate_hz: 100.0           # sim/<drone>/truth
  max_catch_up_steps: 50         # physics steps done at most per wake-up when the loop fell behind
  scheduling_priority: 9         # SCHED_FIFO priority of the emulator process (0: normal scheduling; falls back to it if refused),
                                 # below the onboard loop's (configs/onboard.yaml: 10): at each mocap frame three real-time
                                 # processes wake on two cores, and at equal priority the second drone's pose waited
                                 # ~0.6 ms for a core (two-drone races: capture-to-command p99 1.65-2.26 ms, 4 of 12
                                 # drones over the 2 ms target; below it 0.84-1.25, loop jitter p99 0.41-0.93 ->
                                 # 0.75-1.02 ms; README, Benchmarks, 2026-12-22)
  catch_up_priority: 11          # SCHED_FIFO priority while the loop catches up more than an IMU period (0: none): above
                                 # the onboard loops, whose wake-up on each caught-up tick's IMU frame preempted every
                                 # tick of the catch-up at 9. With 20 % of each core stolen in 20 ms bursts
                                 # (tools/cpu_thief.py), 4 races each: poses published up to 7-24 ms late against
                                 # 10-175 ms, no clock slip against 2 in one race; unloaded, 1-7 catch-ups a race
                                 # and the same latencies (docs/hil_benchmarks.md, 2026-12-22)
  zenoh_thread_priority: 0       # SCHED_FIFO priority of its Zenoh threads (0: the loop's); 11 cut mocap latency 0.3 ms but its threads then delayed the IMU stream (onboard period jitter p99 0.3 -> 1.1 ms; tools/bench_hil)
  imu:
    rate_hz: 500.0               # HIGHRES_IMU and ACTUATOR_OUTPUT_STATUS
    accel_noise_std_mps2: 0.05   # white noise per sample
    gyro_noise_std_radps: 0.003
    accel_bias_walk_mps2_sqrts: 0.002   # bias random walk, per sqrt(s)
    gyro_bias_walk_radps_sqrts: 0.0002
    accel_bias_init_std_mps2: 0.05      # initial bias draw
    gyro_bias_init_std_radps: 0.005
  flight_controller:
    command_timeout_s: 0.1       # watchdog: no command for this long while armed -> motors cut
    heartbeat_rate_hz: 1.0
    landed_state_rate_hz: 50.0   # EXTENDED_SYS_STATE
    rate_gain: [20.0, 20.0, 10.0]  # collective-thrust-and-rate mode: body-rate P gain, 1/s
  mocap:
    rate_hz: 100.0
    position_noise_std_m: 0.0005
    attitude_noise_std_rad: 0.002
    latency_s: 0.003             # capture -> publication
    dropout_probability: 0.0     # each frame lost with this probability
    phase_s: 0.0                 # the cameras' frame clock after the IMU's samples (0: a frame at every 5th IMU
                                 # sample, the worst case for the onboard: pose and IMU sample arrive together;
                                 # tools/bench_hil --mocap-phase sweeps it)
groundstation:
  takeoff_height_m: 1.0          # above the pad
  goto_speed_mps: 1.0            # average speed of the transfer to the start position
  start_tolerance_m: 0.15        # a drone is at its start when this close and slower than start_speed_mps
  start_speed_mps: 0.15
  land_timeout_s: 15.0           # after the race: wait this long for every drone to land
  startup_timeout_s: 60.0        # processes up, estimates fresh
  stage_timeout_s: 30.0          # takeoff and transfer each
  process_stop_timeout_s: 5.0    # SIGINT -> wait -> SIGTERM -> wait -> SIGKILL
  planner_nice: -10              # planner processes' niceness (negative: ahead of other work on the machine)
  groundstation_nice: -10        # this process's niceness while racing (its referee and drone link): at 0 it got
                                 # 3 % of a core behind the planners once and ended a race "d0 lost (no state for
                                 # 1.30 s)" (2026-12-18; the referee's judged state age is in result.json)
  groundstation_priority: 0      # SCHED_FIFO priority of this process's threads while racing (0: none, niceness
                                 # only), below the emulator's. 5 kept the referee on time on a machine with 10-15 %
                                 # of its cores stolen (judged after its tick p99 0.2-21 ms against 38-868 ms, where
                                 # 1 s ends a race), and unloaded (0.3-11 ms against 3-118) but the planners, which
                                 # it then preempts, solved 30 % slower (p50 over 6 races each; docs/hil_benchmarks.md)
  state_timeout_s: 1.0           # racing, a drone whose state (100 Hz) has not arrived for this long is lost:
                                 # the race ends (the referee would judge a stale, extrapolated state). Zenoh's
                                 # lease alone takes 10 s; 0.3 s ended a race here at load 5 (the groundstation
                                 # process starved behind the planners at nice -10)
  referee_max_state_age_s: 0.05  # the referee judges a tick on a drone's estimates no further than this from it
                                 # (interpolated, or extrapolated from the newest); ticks without are counted
                                 # (result.json: hil.referee.stale_ticks). A starved groundstation once judged
                                 # states 0.25-1.6 s old and gave R4 / R5 verdicts nobody earned (2026-12-18)
  referee_max_lag_s: 1.0         # a referee this far behind the race (its thread starved) ends it: its roles reach
                                 # the planners too late (as long as state_timeout_s: as bad as a silent drone).
                                 # Check races: 1-6 ms after a tick (p50), 22-118 ms at most, `make race` on a
                                 # loaded machine 372 ms; beside two CPU hogs 0.5-5 s (docs/hil_benchmarks.md)
  max_clock_gap_s: 0.1           # a drone's state stamps further than this from this machine's clock at receipt
                                 # (best case): the race does not start (stamps are per-machine monotonic clocks)
