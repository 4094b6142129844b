"""The game over network weights (paper Eq. 7) and its simultaneous gradient play (Eq. 8) — the maths of
LMPG's training, no I/O.

Two players, each with its own network ``W^i``. For a batch of game states both networks produce their
strategies (MLP -> reference inputs -> trajectory-optimisation layer), and each player's loss is its racing cost
``J^i`` (``planners.cost``, the same cost as every planner) of its own strategy against the other's strategy,
which enters as data: ``loss = mean J^0(U^0; X^1) + mean J^1(U^1; X^0)`` with the opponents' trajectories
detached, so that one backward pass gives each network exactly ``grad_{W^i} J^i`` (Eq. 8).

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

    def planned_speed(self, attacker_flags: np.ndarray) -> np.ndarray:
        return np.where(attacker_flags, self.config.planned_speed(self.rules, True),
                        self.config.planned_speed(self.rules, False))

    def strategies(self, track_id: int, states: np.ndarray, attacker: np.ndarray, relax: float = 0.0):
        """Both players' inputs ``U`` (B, 2, K, 4) (torch, differentiable in the networks' weights)."""
        track = self.tracks[track_id]
        out = []
        for i in range(2):
            obs = encode(track, states[:, i], states[:, 1 - i], attacker == i)
            u_hat = self.nets[i](torch.as_tensor(obs))
            bounds = channel_bounds(self.limits, self.model.dt, self.model.horizon, states[:, i], relax)
            out.append(self.layer(u_hat, bounds))
        return torch.stack(out, dim=1)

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
