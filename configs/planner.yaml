# Planner settings shared by mpc_cvel, mpc_sopt, mpg and lmpg (design.md §4). SI units.
model:
  horizon: 20             # K stages
  dt_s: 0.1               # stage length: a 2 s horizon
  replan_period_s: 0.05   # a new plan every 50 ms
limits:                   # h(u) >= 0
  jerk_max: 50.0          # m/s^3, per axis
  accel_xy_max: 8.0       # m/s^2
  accel_z_min: -7.0       # m/s^2 (gravity-compensated)
  accel_z_max: 5.0        # m/s^2
  dv_theta_max: 7.0       # m/s^2
  v_theta_max_factor: 1.3 # v_theta <= 1.3 x the attacker's speed limit
cost:                     # paper Eq. 4
  q_c: 10.0
  q_c_gate_gain: 2.0      # contouring weight x3 at a gate (Romero et al. 2022 raise it near gates)
  q_c_gate_width_m: 0.5
  q_l: 100.0
  q_jerk: 0.01
  q_dv_theta: 0.1
  mu: 5.0               # progress reward: high enough that overtaking beats following
  q_col: 3000.0
  q_vel: 100.0
  collision_smoothing_m: 0.03   # Omega, Psi are squares made C2 at zero over these widths (planners.cost)
  speed_smoothing_m2_s2: 0.2
margins:
  collision_m: 0.15       # plan with r_col + 0.15 m
  speed_mps: 0.25         # plan 0.25 m/s under the role's limit
sqp:
  max_iterations: 8
  max_iterations_cold: 40
  step_tolerance: 0.05      # m/s^3 of jerk: below this a step moves a knot by < 1e-5 m
  cost_tolerance: 1.0e-3    # ... or the predicted decrease is below 0.1 % of the cost
  time_budget_s: 0.05
  regularisation: 1.0e-6
  line_search_steps: 8
  qp_eps_abs: 1.0e-7
  exact_hessian: false      # Gauss-Newton steps (the MPC planners); true: Newton where the Hessian is PD
mpg:                      # the model predictive game (planners.mpg)
  tolerance: 1.0e-3       # natural residual of the game's MCP (gradient units: cost per m/s^3 of jerk)
  max_iterations: 30
  time_budget_s: 0.05
  best_response_sweeps: 1 # the defender's problem does not involve the attacker: one sweep is exact
  best_response_iterations: 20
  best_response_cost_tolerance: 1.0e-7  # the crash's SQPs converge (Newton steps, below) and hand the MCP
  best_response_step_tolerance: 0.001   # a KKT point with its multipliers: on bench_mpg's 1250 plans MCP
  best_response_exact_hessian: true     # iterations 8.0 -> 1.4, unconverged 54 -> 10, p50 18.0 -> 16.5 ms
                          # (1e-4 / 0.05 / Gauss-Newton before; see planners.mpg._best_responses)
  reschedule_tolerance: 1.0e-3  # q_c moved by more along the best response: solve it again on that schedule
  multistart_distance_m: 0.3  # near the defender, try a fresh start for the attacker's best response too
lmpg_guard:               # lmpg's guard (planners/lmpg/planner.py)
  enabled: true
  margin_mps: 0.125       # repair a plan that comes within this of the role's speed limit (R6), or, as the
  collision_margin_m: 0.1 # attacker, closer to the predicted defender than R3's radius plus this, or further
  corridor_m: 0.0         # than this from the centre line (0: off; 0.6 cost lmpg 57 % -> 35 % in async) ...
  unseen_track_corridor_m: 0.6  # ... or than this on a track the model was not trained on (lmpg_gen on every
                          # race track; 0: corridor_m there too). Without it lmpg_gen lost 20 of 40 async races
                          # against mpc_sopt by leaving the track (R5) or missing a gate (R4), with it none (won 6
                          # and 5 of 40; docs/results.md, C6)
  horizon_s: 0.5          # ... in its first 0.5 s (replanning every 50 ms plus the longest delay flown, 0.3 s)
  repair_time_budget_s: 0.15  # the repair's SQP budget (wall clock); a repair stopped by it while still
                          # unsafe is not flown (previous plan instead). 0.05 (sqp.time_budget_s) cut most repairs on
                          # the 2-core machine during HIL races (planner solve p50 36-67 ms there)
  projection_iterations: 0  # repair first by projecting the network's reference onto the guard's rules,
                          # linearised (planners/lmpg/safety_projection.py: R3 and R6 elastic, the corridor hard),
                          # up to this many times, the SQP where that fails (0: SQP only). 4, 2026-12-22 night, 40
                          # async target-1 races: 34 won (33-35 over three versions) against 34-39 with the SQP only,
                          # lmpg's race p99 1.4 ms against 5.8-8.2, no rule broken by lmpg in the fast world. On the
                          # emulator, seeds 1-6 each way in one hour: 1 own rule broken in 120 s of racing (R6) against
                          # 2 in 112 s (R4, R4) with the SQP only; 2 against 0 earlier on a starved host. Off until a
                          # larger comparison there (docs/results.md)
  projection_corridor_m: 0.5  # ... keeping the plan within this of the centre line (linearised). Without it
                          # the slowed plans missed gates (4 of 4 sync races lost by R4); 0.7: 5 of 40 won
  prediction: constant_acceleration  # the opponent's future that the guard checks the plan against and its
                          # repair avoids: constant_acceleration (its measured acceleration kept up to the speed
                          # the MPCs plan in its role; planners.mpc.constant_acceleration_prediction) or network
                          # (its own network's strategy, a defender that blocks). 2026-12-18, 40 async races each:
                          # vs mpc_cvel (target 1) 34-36 of 40 against 20, vs mpc_sopt 21 against 6; HIL vs
                          # mpc_sopt, 20 seeds: 9 won against 4 (its seeds 1-10 from that afternoon), one own R6
                          # after an overtake against none
  predict_within_r6: true # (network only) slow the opponent network's predicted trajectory along its path to
                          # the opponent's role speed limit (R6) before the guard and its repair use it. Off, the attacker
                          # believes a defender at up to 3 m/s (limit 2) and rammed the real one in 4 of 5 HIL
                          # races within 3 s; on, 5 of 5 flew to their verdict, and lmpg won 1-2 of 40 target-1
                          # races against mpc_cvel instead of 30 in the same hour (docs/results.md)
  repair_at_trained_speed: false  # the repair (SQP or projection) plans at margins.speed_mps under R6, as the
                          # MPCs do; true: at the policy's training margin (0.5 for the shipped models), i.e. a
                          # defender at 1.5 m/s against the MPCs' 1.75. On 2026-12-18, same hour, target 1
                          # (lmpg vs mpc_cvel, 40 async races): 2-3 of 40 with true, 20 of 40 with false; HIL
                          # lmpg vs mpc_sopt: true lost 4 of 8 seeds by its own R3, false none of 10
  repair_warm_start: policy  # the repair's SQP starts from the policy's strategy (policy) or from the plan flown
                          # so far, shifted to now, as the MPCs warm-start (previous; the policy's where there is
                          # none). 2026-12-22, 40 async races each on the lemniscate, previous / policy: vs mpc_cvel
                          # (target 1) 29 and 29 / 38; vs mpc_sopt 40 / 16 and 24; on lissajous, lemniscate3d and
                          # trefoil vs mpc_sopt (30 races) 19 / 20; lmpg_gen vs mpc_sopt (target 2) 8 / 7-8
  hold_speed_in_r6_grace: false  # a new defender (lmpg has just overtaken) within R6's grace (rules:
                          # speed_limit_grace_s, counted from its last plan as the attacker, no later than the
                          # referee's switch): its plan may be no faster than the drone flies now, and is held to
                          # the limit less margin_mps only from r6_grace_margin_s before the grace ends (the drones'
                          # tracking lag, a replanning period). false: the limit from the first stage on, which no
                          # plan meets from 2.7 m/s, so the SQP repairs every step of the first ~0.5 s after an
                          # overtake and brakes as hard as it can. 2026-12-22, 40 async races each on the lemniscate,
                          # true / false: vs mpc_cvel (target 1) 26 / 38 (false: 18 of them by mpc_cvel's R3 into
                          # the braking drone), vs mpc_sopt 25 and 24 / 16 and 24; lmpg_gen vs mpc_sopt (target 2,
                          # the four paper tracks) 7 / 8; HIL vs mpc_sopt, seeds 1-5: the same verdicts (docs/results.md)
  r6_grace_margin_s: 0.3  # s (with hold_speed_in_r6_grace)
  check_constant_velocity_defender: false  # the attacker also keeps R3's distance (plus collision_margin_m)
                          # from the defender flying on at its measured velocity, as mpc_cvel predicts it, not
                          # only from the network's prediction (the repair then avoids the nearer of the two).
                          # On: 15 of 40 target-1 races instead of 20, in HIL 1 own R3 in 9 seeds (off: 0 in 10)
