"""LMPG's networks: an MLP per player from the observation ``H^i`` to reference inputs ``u_hat`` over the horizon.

``u_hat = scale * MLP(H^i)`` (tanh hidden layers, a linear output), with ``scale`` the input limits times
``output_gain``; the trajectory-optimisation layer then finds the feasible strategy closest to it. The output
is linear, not squashed: where a reference lies beyond a limit the projection's derivative is zero, and a
saturated tanh would add a second flat region the training cannot leave (``planners.lmpg.game`` pulls such
references back instead). Training runs the torch module; the planner runs :class:`NumpyMLP`, the same weights in plain
numpy (no autograd, one thread: ~15 us for a 26-256-256-80 network).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from planners.dynamics import NU, ActuationLimits
from planners.lmpg.encoding import PAPER, ObservationSpec


@dataclass(frozen=True)
class NetworkShape:
    hidden: tuple[int, ...]
    output_gain: float     # u_hat can reach output_gain x the input limits
    observation: ObservationSpec = PAPER
    basis: int = 0         # 0: one output per stage and input; m > 0: m cubic B-spline coefficients per input


def output_basis(horizon: int, m: int) -> np.ndarray:
    """(K, m) clamped uniform cubic B-spline basis over the horizon's stages (rows sum to one); the identity
    for ``m == 0``. A smooth reference in few coefficients: the network need not learn that neighbouring
    stages' jerks belong together."""
    if m <= 0:
        return np.eye(horizon)
    from scipy.interpolate import BSpline

    degree = min(3, m - 1)
    inner = np.linspace(0.0, 1.0, m - degree + 1)
    knots = np.concatenate([np.zeros(degree), inner, np.ones(degree)])
    x = np.linspace(0.0, 1.0, horizon)
    return BSpline.design_matrix(x, knots, degree).toarray()


def output_scale(limits: ActuationLimits, gain: float) -> np.ndarray:
    _, uub = limits.input_bounds()
    return gain * uub


class PolicyNet(nn.Module):
    """``(B, n_obs) -> (B, K, 4)`` reference inputs, float64."""

    def __init__(self, horizon: int, shape: NetworkShape, scale: np.ndarray, generator: torch.Generator):
        super().__init__()
        self.horizon = horizon
        self.observation = shape.observation
        sizes = (shape.observation.size, *shape.hidden)
        layers: list[nn.Module] = []
        for a, b in itertools.pairwise(sizes):
            layers += [nn.Linear(a, b, dtype=torch.float64), nn.Tanh()]
        n_coef = shape.basis if shape.basis > 0 else horizon
        last = nn.Linear(sizes[-1], n_coef * NU, dtype=torch.float64)
        layers.append(last)
        self.body = nn.Sequential(*layers)
        self.register_buffer("scale", torch.as_tensor(np.asarray(scale, dtype=float)))
        # the basis follows from the shape (stored with the checkpoint's config), so it is not saved itself
        self.register_buffer("basis", torch.as_tensor(output_basis(horizon, shape.basis)), persistent=False)
        with torch.no_grad():  # seeded initialisation (torch's default uses the global generator)
            for module in self.body:
                if isinstance(module, nn.Linear):
                    bound = 1.0 / np.sqrt(module.in_features)
                    module.weight.uniform_(-bound, bound, generator=generator)
                    module.bias.uniform_(-bound, bound, generator=generator)
            last.weight.mul_(0.1)  # start near zero reference inputs
            last.bias.zero_()

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        coef = self.body(obs).reshape(obs.shape[0], -1, NU)          # (B, m, 4)
        return torch.matmul(self.basis, coef) * self.scale           # (B, K, 4)


class NumpyMLP:
    """The same network evaluated in numpy for one observation (the planner's inference path)."""

    def __init__(self, net: PolicyNet):
        self.layers = [(m.weight.detach().numpy().copy(), m.bias.detach().numpy().copy())
                       for m in net.body if isinstance(m, nn.Linear)]
        self.scale = net.scale.numpy().copy()
        self.basis = net.basis.numpy().copy()
        self.horizon = net.horizon

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        h = obs
        for w, b in self.layers[:-1]:
            h = np.tanh(w @ h + b)
        w, b = self.layers[-1]
        return (self.basis @ (w @ h + b).reshape(-1, NU)) * self.scale
