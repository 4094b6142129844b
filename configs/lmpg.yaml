# LMPG (paper Sec. V, Alg. 1): the networks and their training. SI units.
network:
  hidden: [256, 256]
  output_gain: 1.2          # u_hat can ask for 1.2 x the input limits; the QP layer makes it feasible
training:
  epochs: 30
  episodes_per_epoch: 16
  episode_s: 3.0            # each rollout: 60 planning steps of 50 ms
  batch_size: 128
  learning_rate: 1.0e-3
  delay_probability: 0.5    # Alg. 1: Bernoulli(0.5) delay per player per step
  noise_fraction: 0.05      # Gaussian input noise, 5 % of each limit
  relax_fraction: 0.05      # epsilon: limits relaxed by 5 % during collection
  validation_states: 256
  eval_every: 10            # epochs between evaluation races against mpc_cvel
  eval_races: 2
  eval_laps: 1
  start:
    gap_min_m: 0.3
    gap_max_m: 2.5
    lateral_m: 0.4
    speed_min_fraction: 0.3
    speed_max_fraction: 1.0
