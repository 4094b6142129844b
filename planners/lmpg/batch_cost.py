"""The racing cost J^i for batches of horizons, differentiable in torch — evaluated by the very compiled stage
kernels every other planner uses (``planners.cost``), not a torch transcription.

The stage cost and its gradient come from the CasADi functions ``stage_cost_function`` and
``stage_gradient_function`` (generated C, mapped over a chunk of stages); a ``torch.autograd.Function`` hands
their values forward and their gradients backward. States are the exact affine function of the inputs
(condensing), written in torch, so ``dJ/dU`` flows from the kernels' ``dJ/dx``, ``dJ/du``. The opponent's
positions enter as data (simultaneous gradient play: player i descends J^i in its own network's weights only).
"""

from __future__ import annotations

import numpy as np
import torch

from planners.casadi_fast import FastFunction, compile_function
from planners.cost import RacingCost, stage_cost_function, stage_gradient_function
from planners.dynamics import NU, NX, THETA, PointMassModel

CHUNK = 1024  # stages per kernel call (the last chunk is padded)


class _StageKernels:
    def __init__(self, cost: RacingCost):
        self.cost = cost
        self.value = FastFunction(compile_function(stage_cost_function().map(CHUNK)))
        self.grad = FastFunction(compile_function(stage_gradient_function().map(CHUNK)))

    def _chunks(self, n):
        for start in range(0, n, CHUNK):
            yield start, min(start + CHUNK, n)

    @staticmethod
    def _pad(a, count):
        if a.shape[0] == count:
            return a
        out = np.zeros((count, a.shape[1]))
        out[:a.shape[0]] = a
        if a.shape[0]:
            out[a.shape[0]:] = a[-1]
        return out

    def evaluate(self, xs, us, p_opp, weights, with_gradient: bool):
        """Stage costs (N,) and, optionally, their gradients in x (N, 11) and u (N, 4)."""
        n = xs.shape[0]
        track = self.cost.track_params(xs[:, THETA])
        values = np.empty(n)
        gx = np.empty((n, NX)) if with_gradient else None
        gu = np.empty((n, NU)) if with_gradient else None
        for a, b in self._chunks(n):
            args = [self._pad(arr[a:b], CHUNK) for arr in (xs, us, p_opp, track, weights)]
            (v,) = self.value(*args)
            values[a:b] = v.ravel()[: b - a]
            if with_gradient:
                j_x, j_u = self.grad(*args)
                gx[a:b] = j_x[: b - a]
                gu[a:b] = j_u[: b - a]
        return values, gx, gu


class _StageCostFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, xs, us, kernels, p_opp, weights):
        values, gx, gu = kernels.evaluate(xs.detach().numpy(), us.detach().numpy(), p_opp, weights,
                                          with_gradient=True)
        ctx.save_for_backward(torch.as_tensor(gx), torch.as_tensor(gu))
        return torch.as_tensor(values)

    @staticmethod
    def backward(ctx, grad_out):
        gx, gu = ctx.saved_tensors
        return grad_out[:, None] * gx, grad_out[:, None] * gu, None, None, None


class BatchRacingCost:
    """``J(x0, U; opponent, weights)`` for B horizons at once: ``x0`` (B, 11), ``U`` (B, K, 4) torch,
    ``p_opp`` (B, K, 3) and ``weights`` (B, K, 12) numpy (``RacingCost.context`` rows)."""

    def __init__(self, cost: RacingCost, model: PointMassModel):
        self.cost = cost
        self.k = model.horizon
        sx, su = model.condensed
        self._sx = sx
        self._su_t = torch.as_tensor(su.T.copy())
        self._kernels = _StageKernels(cost)

    def states(self, x0: np.ndarray, us: torch.Tensor) -> torch.Tensor:
        """x[1..K] (B, K, 11) in torch, exact for the planner model."""
        b = us.shape[0]
        free = torch.as_tensor((x0 @ self._sx.T).reshape(b, self.k, NX))
        return free + (us.reshape(b, -1) @ self._su_t).reshape(b, self.k, NX)

    def __call__(self, x0: np.ndarray, us: torch.Tensor, p_opp: np.ndarray, weights: np.ndarray) -> torch.Tensor:
        b = us.shape[0]
        xs = self.states(x0, us)
        stage = _StageCostFn.apply(xs.reshape(b * self.k, NX), us.reshape(b * self.k, NU), self._kernels,
                                   np.ascontiguousarray(p_opp.reshape(b * self.k, 3)),
                                   np.ascontiguousarray(weights.reshape(b * self.k, -1)))
        return stage.reshape(b, self.k).sum(1)
