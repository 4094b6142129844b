# An Agilicious-class racing quadrotor (Foehn et al., "Agilicious", Science Robotics 2022; agilib
# types/quadrotor and its public "kingfisher"-style parameter files). SI units, body FLU, rotors in cross
# configuration in agilib's order: front-right, back-left, back-right, front-left.
name: agilicious
mass_kg: 0.752
inertia_kgm2: [0.0025, 0.0021, 0.0043]      # principal moments about body x, y, z
rotor_positions_m:                          # rotor hubs in the body frame (arm 0.125 m at 45 degrees)
  - [0.0884, -0.0884, 0.0]
  - [-0.0884, 0.0884, 0.0]
  - [-0.0884, -0.0884, 0.0]
  - [0.0884, 0.0884, 0.0]
rotor_yaw_signs: [1, 1, -1, -1]             # sign of each rotor's drag torque about body z
thrust_coeff: 1.562522e-6                   # thrust = c * omega^2, N/(rad/s)^2 (agilib thrust_map)
torque_coeff: 1.908873e-8                   # drag torque = c * omega^2, N m/(rad/s)^2 (agilib torque_map)
omega_min_radps: 150.0                      # armed idle
omega_max_radps: 2330.0                     # 8.5 N per rotor: thrust-to-weight 4.6
motor_time_constant_s: 0.033                # first-order rotor speed lag
drag_coeff: [0.25, 0.25, 0.1]               # linear (rotor) drag in the body frame, N/(m/s)
