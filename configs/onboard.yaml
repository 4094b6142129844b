# The drone computer (design.md §8): estimator, controller and safety. SI units; times in seconds.
vehicle: agilicious                  # configs/vehicles/<name>.yaml: the model the controller uses
loop:
  nominal_rate_hz: 500.0             # the IMU rate that drives the loop
  state_rate_hz: 100.0               # race/<drone>/state
  max_dt_s: 0.01                     # an IMU gap longer than this is not integrated in one step
  scheduling_priority: 10            # SCHED_FIFO priority of the process (0: normal scheduling; falls back to it if refused)
  zenoh_thread_priority: 11          # SCHED_FIFO priority of the Zenoh runtime and callback threads: above the loop's, so that a pose or a command moves while the loop computes (0: the loop's; tools/bench_hil measured a small gain, mocap-to-command p99 2.2 -> 2.1 ms)
link:                                # MAVLink from the flight controller: a value beyond these is corrupt (dropped, counted)
  imu_max_accel_mps2: 160.0          # the IMU's range (+-16 g)
  imu_max_rate_radps: 35.0           # (+-2000 deg/s)
  max_rotor_radps: 10000.0
clock_sync:                          # the drone's clock against the ground clock (the groundstation's; onboard/clock_sync.py)
  rate_hz: 10.0                      # requests per second (race/<drone>/clock/request)
  window: 50                         # the offset of the shortest round trip among the last 50 exchanges (5 s)
  min_samples: 3                     # until then no pose is fused and no reference taken: no arming
  max_rtt_s: 0.01                    # a longer round trip is not used: its error bound rtt / 2 must stay within estimator.max_pose_lead_s
  rate_min_span_s: 2.0               # the clocks' rate difference (crystals, an NTP daemon's slewing) is fitted once the window spans 2 s
estimator:
  accel_noise_std_mps2: 0.3          # process noise, per sample at the nominal rate (covers model error)
  gyro_noise_std_radps: 0.01
  accel_bias_walk_mps2_sqrts: 0.01
  gyro_bias_walk_radps_sqrts: 0.001
  mocap_position_std_m: 0.002
  mocap_attitude_std: 0.004          # quaternion component std
  initial_velocity_std_mps: 0.1
  initial_accel_bias_std_mps2: 0.2
  initial_gyro_bias_std_radps: 0.02
  history_s: 0.3                     # IMU history kept to fuse late poses at their capture time
  pose_timeout_s: 0.1                # no pose for this long: the estimate is stale
  arm_freshness_s: 0.05              # arming needs a pose this recent
  gate_sigma: 6.0                    # a pose whose innovation is beyond this many sigma is rejected
  divergence_rejections: 20          # this many rejected poses in a row: diverged
  max_position_std_m: 0.5            # position std beyond this: diverged
  accel_filter_hz: 15.0              # low-pass of the published acceleration
  no_imu_accel_std_mps2: 3.0        # without IMU samples (FC link lost): the unknown acceleration, per sample at the nominal rate
  no_imu_rate_std_radps: 1.0        # and the unknown body rate
  max_pose_lead_s: 0.005            # a pose stamped further than this after its arrival is rejected: a mocap on
                                    # another clock (a future stamp would keep the estimate "fresh" forever and
                                    # move the filter's time past every IMU sample)
controller:
  kp: [10.0, 10.0, 12.0]             # position gain, 1/s^2
  kv: [5.5, 5.5, 6.0]                # velocity gain, 1/s
  ki: [1.0, 1.0, 2.0]                # integral gain, 1/s^3
  integral_limit_mps2: 1.5           # |ki * integral| per axis
  max_tilt_deg: 60.0
  max_accel_mps2: 20.0               # |commanded acceleration|
  k_att: [9.0, 9.0, 3.0]             # attitude error -> body rate, 1/s (roll, pitch, yaw)
  k_rate: [14.0, 14.0, 8.0]          # body rate error -> angular acceleration, 1/s
  max_rate_radps: [8.0, 8.0, 3.0]
  gyro_filter_hz: 40.0               # INDI: gyro and rotor speeds through the same low-pass
  feedforward_lead_s: 0.03           # reference acceleration and jerk sampled this far ahead (rotor lag)
  drag_compensation: true            # add the vehicle's linear drag to the thrust
  yaw_torque_share: 0.3              # at most this share of the thrust range may go to yaw torque
safety:
  geofence_min_m: [-6.0, -4.5, -0.5] # the box the estimate must stay in while airborne
  geofence_max_m: [6.0, 4.5, 4.0]
  geofence_margin_m: 0.3             # hover this far inside the box after a breach
  hover_before_land_s: 2.0           # hover after a lost reference or a breach, then land
  takeoff_speed_mps: 0.6             # average climb speed
  land_speed_mps: 0.4                # descent speed
  landed_confirm_s: 0.3              # on the ground this long -> disarm
  reference_max_age_s: 0.5           # a reference that starts further in the past is rejected
  reference_max_lead_s: 0.1          # ... or further in the future: planners start a reference at the drone's
                                     # own state stamp, so only a sender on another clock gets there
  idle_command: 0.08                 # armed on the ground: rotor command (fraction of omega_max)
  fc_link_timeout_s: 0.15            # nothing from the flight controller this long (75 IMU periods) while airborne -> land (the emulator on a loaded 2-core machine stalls up to ~50 ms)
  fc_link_lost_land_speed_mps: 0.2  # the descent then (thrust and rates through the FC's rate loop, velocity from mocap alone)
