"""The game over network weights (paper Eq. 7) and its simultaneous gradient play (Eq. 8) — the maths of
LMPG's training, no I/O.

Two players, each with its own network ``W^i``. For a batch of game states both networks produce their
strategies (MLP -> reference inputs -> trajectory-optimisation layer), and each player's loss is its racing cost
``J^i`` (``planners.cost``, the same cost as every planner) of its own strategy against the other's strategy,
which enters as data: ``loss = mean J^0(U^0; X^1) + mean J^1(U^1; X^0)`` with the opponents' trajectories
detached, so that one backward pass gives each network exactly ``grad_{W^i} J^i`` (Eq. 8).

Where a network's reference ``u_hat`` lies beyond a limit, the layer's output does not move with it (its
derivative there is zero): a network that drifts out there stops learning. Training therefore adds
``projection_weight * |(u_hat - U) / limit|^2`` to each player's loss. It is zero for every reference the layer
leaves unchanged, so it does not change which strategies are optimal: ``u_hat = U*`` attains ``J^i(U*)`` with no
penalty; it only points references that overshoot back towards the feasible set.

Game states are ``(B, 2, 11)`` planner-model states of players 0 and 1 and ``attacker`` (B,), the index of the
attacking player. Players are symmetric: roles are drawn at random, and a network learns both roles (the
attacker flag is part of its observation).
"""

from __future__ import annotations

import numpy as np
import torch

from planners.cost import RacingCost
from planners.dynamics import THETA, PointMassModel
from planners.lmpg.batch_cost import BatchRacingCost
from planners.lmpg.encoding import encode
from planners.lmpg.policy import NetworkShape, PolicyNet, output_scale
from planners.lmpg.qp_layer import TrajectoryQPLayer, channel_bounds
from planners.planner_config import PlannerConfig
from planners.rules import Rules
from planners.track import Track


class LMPGGame:
    def __init__(self, tracks: list[Track], rules: Rules, config: PlannerConfig, shape: NetworkShape, seed: int):
        self.tracks = tracks
        self.rules = rules
        self.config = config
        self.observation = shape.observation
        self.model: PointMassModel = config.point_mass()
        self.limits = config.actuation_limits(rules)
        k = self.model.horizon
        generator = torch.Generator().manual_seed(seed)
        scale = output_scale(self.limits, shape.output_gain)
        self.nets = [PolicyNet(k, shape, scale, generator) for _ in range(2)]
        self.layer = TrajectoryQPLayer(self.limits, self.model.dt, k)
        self.costs = [RacingCost(track, config.cost, k) for track in tracks]
        self.batch_costs = [BatchRacingCost(cost, self.model) for cost in self.costs]
        self.r_col = config.planned_collision_radius(rules)
        self._limit = torch.as_tensor(self.limits.input_bounds()[1])

    def planned_speed(self, attacker_flags: np.ndarray) -> np.ndarray:
        return np.where(attacker_flags, self.config.planned_speed(self.rules, True),
                        self.config.planned_speed(self.rules, False))

    def strategies(self, track_id: int, states: np.ndarray, attacker: np.ndarray, relax: float = 0.0,
                   with_residual: bool = False):
        """Both players' inputs ``U`` (B, 2, K, 4) (torch, differentiable in the networks' weights); with
        ``with_residual`` also each player's ``|(u_hat - U) / limit|^2`` (B, 2)."""
        track = self.tracks[track_id]
        out, residual = [], []
        for i in range(2):
            obs = encode(track, states[:, i], states[:, 1 - i], attacker == i, self.observation)
            u_hat = self.nets[i](torch.as_tensor(obs))
            bounds = channel_bounds(self.limits, self.model.dt, self.model.horizon, states[:, i], relax)
            u = self.layer(u_hat, bounds)
            out.append(u)
            residual.append((((u_hat - u) / self._limit) ** 2).sum((1, 2)))
        us = torch.stack(out, dim=1)
        return (us, torch.stack(residual, dim=1)) if with_residual else us

    def losses(self, track_id: int, states: np.ndarray, attacker: np.ndarray, us: torch.Tensor) -> torch.Tensor:
        """``J^i`` (B, 2) of each player's strategy against the other's (detached) trajectory."""
        cost = self.batch_costs[track_id]
        xs = [cost.states(states[:, i], us[:, i]) for i in range(2)]
        out = []
        for i in range(2):
            other = xs[1 - i].detach().numpy()
            is_att = attacker == i
            theta = xs[i][:, :, THETA].detach().numpy()
            weights = self.costs[track_id].weight_rows(theta, is_att, self.planned_speed(is_att), self.r_col,
                                                       other[:, :, 10])
            out.append(cost(states[:, i], us[:, i], other[:, :, 0:3], weights))
        return torch.stack(out, dim=1)

    def parameters(self, i: int):
        return self.nets[i].parameters()
