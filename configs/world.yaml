# The fast point-mass world (design.md §1, §7). SI units.
sim_dt_s: 0.01            # plant and low-level tracker at 100 Hz
input_noise_std: 0.0      # Gaussian jerk noise on the plant input, m/s^3 (0: none); --noise overrides
no_plan_timeout_s: 0.1    # a drone left this long without a valid plan (its last one ran out) loses the race
tracker:                  # reference-tracking linear MPC, a QP per step (proxsuite)
  horizon: 10
  dt_s: 0.02              # 0.2 s look-ahead
  q_pos: 400.0
  q_vel: 40.0
  q_acc: 1.0
  r_jerk: 0.001
start:                    # paper Sec. VI-A: starts drawn in 0.15 m spheres behind the start line
  attacker_behind_m: 1.5
  defender_behind_m: 0.5
  radius_m: 0.15
