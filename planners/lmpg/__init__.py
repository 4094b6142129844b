"""LMPG, the learned model predictive game (paper Sec. V): encoding, policy, QP layer, planner, training maths."""
