# LMPG (paper Sec. V, Alg. 1): the networks and their training. SI units.
network:
  hidden: [256, 256]
  output_gain: 1.0          # a network output of 1 asks for the input limit; the QP layer makes it feasible
  basis: 0                  # 0: an output per stage; m > 0: m cubic B-spline coefficients per input
  observation:
    lookahead_points: 8     # centre-line points ahead (paper: 3, which reach 2.25 m of a 6 m horizon)
    spacing_m: 0.75         # paper: 0.75 m
    world_position: true    # also the arena position (paper's p^i): a track-specific policy recalls the track
    opponent_acceleration: false  # also the opponent's acceleration (not in the paper; tools/lmpg_distill.py)
training:
  epochs: 0                 # Alg. 1 epochs after the warm start (0: the shipped recipe; see docs/results.md)
  episodes_per_epoch: 16
  episode_s: 3.0            # each rollout: 60 planning steps of 50 ms
  start_states_per_epoch: 512  # Alg. 1 stores each episode's random start; we add this many more per epoch
  loss_scale: 1000.0        # a state costing more counts as if it cost this (states about to crash swamp the rest)
  batch_size: 32
  passes_per_epoch: 3       # Alg. 1 makes one pass; rollouts cost ~3 ms a state here, an update 0.3 ms a state
  learning_rate: 1.0e-3
  lr_half_life_steps: 20000 # the learning rate halves every 20k steps after the warmup (0: constant)
  warmup_steps: 100         # linear ramp of the learning rate
  max_grad_norm: 1000.0
  projection_weight: 10.0   # pulls references beyond the limits back (does not move the optimum)
  delay_probability: 0.5    # Alg. 1: Bernoulli(0.5) delay per player per step
  noise_fraction: 0.05      # Gaussian input noise, 5 % of each limit
  relax_fraction: 0.05      # epsilon: limits relaxed by 5 % during collection
  validation_states: 256
  speed_margin_mps: 0.5     # planner.yaml plans 0.25 under R6's limit; the policy gets 0.5
  eval_every: 10            # epochs between evaluation races against mpc_cvel (and the final checkpoint; 0: none)
  eval_races: 4             # pairs of races from one start, roles swapped
  eval_laps: 1
  start:
    gap_min_m: 0.3
    gap_max_m: 2.5
    far_fraction: 0.2       # starts with the defender 2.5 m to half a lap ahead (time trials, far apart)
    lateral_m: 0.4
    speed_min_fraction: 0.0   # from rest (a race starts there) to the planned speed
    speed_max_fraction: 1.0
    accel_std_mps2: 0.0       # initial acceleration per axis, Gaussian (0: from a = 0)
  warm_start:               # not in the paper: fit both networks to MPG's equilibria first (groundstation/warm_start.py)
    states_per_track: 2048
    passes: 40
    learning_rate: 1.0e-3
    position_scale_m: 0.0   # > 0: the fit matches the equilibrium's trajectory too (0: inputs only; 0.05 m and
    velocity_scale_mps: 0.0 # 0.05 m/s won 2 of 8 races against mpc_cvel, inputs only 3 of 8)
    dagger_rounds: 0        # > 0: label the states the fitted policy's rollouts visit, and refit (DAgger; 2 rounds
                            # added ~390 states near collisions and lost 8 of 8 races by collisions)
    dagger_episodes: 16     # 16 rollouts of 3 s: ~960 states a round
    workers: 2
