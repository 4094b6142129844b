"""MPG: the two-player model predictive game (paper Eq. 2), a local Nash equilibrium solved as an MCP.

Each player ``i`` solves ``min J^i(x^i, u^i, x^-i)`` s.t. its own dynamics and actuation limits ``h^i >= 0``,
with ``J^i`` the racing cost of ``planners.cost`` (the attacker's includes the collision term in the
defender's positions: that is the coupling). The planner stacks both players' first-order conditions into one
mixed complementarity problem and solves it with ``planners.mcp``.

Formulation. The dynamics are linear, so each player's states are the exact affine function
``X^i = Sx x0^i + Su U^i`` of its inputs (condensing); its dynamics multipliers are then implied and
recoverable (:meth:`GameMCP.dynamics_multipliers`), and the MCP has per player the inputs ``U^i`` (boxed by the
jerk and ``dv_theta`` limits: MCP bounds) and multipliers ``mu_lo^i, mu_hi^i >= 0`` of the state limits
``lo <= C U^i + c0^i <= hi`` (acceleration box, ``0 <= v_theta <= v_max``):

    F_U^i   = dJ^i/dU^i - C^T (mu_lo^i - mu_hi^i)        _|_  u_lb <= U^i <= u_ub
    F_lo^i  = C U^i + c0^i - lo                          _|_  mu_lo^i >= 0
    F_hi^i  = hi - C U^i - c0^i                          _|_  mu_hi^i >= 0

``dJ^i/dU^i = Su^T dJ/dX + dJ/dU`` and the Jacobian's blocks ``Su^T J_xx Su + ...`` (own) and
``Su^T J_xp Su_pos`` (cross) are assembled from per-stage gradients and exact Hessians of the stage cost,
generated from ``planners.cost.stage_cost`` to C and cached on disk. The track is re-centred at every
evaluation (``RacingCost.track_params``), so ``F`` and ``J`` are those of the exact-spline problem.
"""

from __future__ import annotations

import time
import weakref
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import nnls

from planners.cost import W_QC, W_QCOL, RacingCost, StageContext
from planners.dynamics import NU, NX, POS, THETA
from planners.mcp import MCPResult, natural_residual, solve_mcp
from planners.mpc import _NO_OPPONENT, SinglePlayerProblem
from planners.plan import Observation, Plan, PlanStatus
from planners.planner_config import PlannerConfig
from planners.qp import DenseQP
from planners.rules import Rules
from planners.sqp import condensed_hessian
from planners.track import Track

#: The state components the stage cost depends on (position, velocity, progress, progress rate); its Hessian is
#: zero in the others and between states and inputs (planners.cost.stage_terms).
_COST_STATES = np.array([0, 1, 2, 3, 4, 5, 9, 10])


_TEMPLATES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _multiplier_template(sqp, m: int) -> np.ndarray:
    """The Jacobian's constant part for ``m`` players (the state-limit rows ``C`` and their multipliers'
    columns ``-C^T, C^T``), built once per problem and player count and shared (read-only) by every
    :class:`GameMCP` of that shape."""
    per_problem = _TEMPLATES.setdefault(sqp, {})
    if m not in per_problem:
        c = sqp._c
        nc, nu = c.shape
        n = m * nu + 2 * m * nc
        template = np.zeros((n, n))
        for i in range(m):
            rows = slice(i * nu, (i + 1) * nu)
            base = m * nu + 2 * i * nc
            template[rows, base:base + nc] = -c.T
            template[rows, base + nc:base + 2 * nc] = c.T
            template[base:base + nc, rows] = c
            template[base + nc:base + 2 * nc, rows] = -c
        template.flags.writeable = False
        per_problem[m] = template
    return per_problem[m]


@dataclass
class PlayerBlock:
    """One player's part of the game at one planning step."""

    x0: np.ndarray          # (11,) initial state
    ctx: object             # StageContext (weights; p_opp is overwritten from the opponent's variables)
    lo: np.ndarray          # (K*4,) lower bounds of the constrained state rows
    hi: np.ndarray          # (K*4,) upper bounds
    c0: np.ndarray          # (K*4,) the constrained rows of Sx x0
    free_x: np.ndarray      # (K, 11) Sx x0 reshaped: the zero-input trajectory
    attacker: bool


class GameMCP:
    """The MCP of one planning step: ``F``, ``J`` (dense numpy callables), ``lb``, ``ub``, ``z0``.

    Layout of ``z``: ``[U^0, U^1, mu_lo^0, mu_hi^0, mu_lo^1, mu_hi^1]`` (one player: ``[U^0, mu_lo^0, mu_hi^0]``),
    ``U^i`` stage-major (K, 4), multipliers stage-major (K, 4: a_x, a_y, a_z, v_theta). Both players' stage
    terms are evaluated in one call of the compiled kernels (``cost``, mapped over ``n_players * K`` stages).
    """

    def __init__(self, problem: SinglePlayerProblem, cost: RacingCost, players: list[PlayerBlock], z0: np.ndarray,
                 opponent_positions: np.ndarray | None = None):
        self.problem = problem
        self.players = players
        self._fixed_opponent = opponent_positions  # a lone player's opponent held fixed: (K, 3)
        self.n_players = m = len(players)
        sqp = problem.sqp
        self.k = k = sqp.k
        if cost.horizon != m * k:
            raise ValueError(f"the game's cost kernels must map over {m * k} stages, not {cost.horizon}")
        self.nu = nu = k * NU
        self.nc = nc = sqp._c.shape[0]
        self._su = sqp.su
        self._su3 = sqp._su3
        self._c = sqp._c
        self._cost = cost
        ulb, uub = problem.limits.input_bounds()
        self.n = m * nu + 2 * m * nc
        self.lb = np.concatenate([np.tile(ulb, k)] * m + [np.zeros(2 * m * nc)])
        self.ub = np.concatenate([np.tile(uub, k)] * m + [np.full(2 * m * nc, np.inf)])
        self.z0 = np.clip(np.asarray(z0, dtype=float), self.lb, self.ub)
        self._su_cost3 = np.ascontiguousarray(self._su3[:, _COST_STATES, :])
        self._su_cost = self._su_cost3.reshape(-1, nu)
        self._su_pos3 = np.ascontiguousarray(self._su3[:, POS, :])
        self._free = np.stack([p.free_x for p in players])                       # (m, K, 11)
        self._weights = np.ascontiguousarray(np.vstack([p.ctx.weights for p in players]))
        self._lo = np.stack([p.lo for p in players])
        self._hi = np.stack([p.hi for p in players])
        self._c0 = np.stack([p.c0 for p in players])
        self._template = _multiplier_template(sqp, m)  # the constant blocks of J (shared, read-only)
        #: Blocks of players whose own MCP the crash has solved already (slot -> its result; their answer is z0's).
        self.solved_blocks: dict[int, MCPResult] = {}

    # ------------------------------------------------------------------ layout
    def inputs(self, z: np.ndarray, i: int) -> np.ndarray:
        return z[i * self.nu:(i + 1) * self.nu].reshape(self.k, NU)

    def multipliers(self, z: np.ndarray, i: int) -> tuple[np.ndarray, np.ndarray]:
        base = self.n_players * self.nu + 2 * i * self.nc
        return z[base:base + self.nc], z[base + self.nc:base + 2 * self.nc]

    def states(self, z: np.ndarray, i: int) -> np.ndarray:
        """x[1..K] of player ``i`` (K, 11)."""
        return self._free[i] + (self._su @ z[i * self.nu:(i + 1) * self.nu]).reshape(self.k, NX)

    def _all_states(self, z: np.ndarray) -> np.ndarray:
        """x[1..K] of every player, (m, K, 11)."""
        m, nu = self.n_players, self.nu
        moved = self._su @ z[:m * nu].reshape(m, nu).T                            # (K*11, m)
        return self._free + moved.T.reshape(m, self.k, NX)

    def trajectories(self, z: np.ndarray) -> list[np.ndarray]:
        """Each player's full trajectory x[0..K] (K + 1, 11)."""
        return [np.vstack([p.x0[None], self.states(z, i)]) for i, p in enumerate(self.players)]

    def _stage_args(self, z: np.ndarray):
        """Stacked stage arguments of all players: states, inputs, opponents' positions, a context."""
        m, k = self.n_players, self.k
        xs = self._all_states(z)
        if m == 2:
            p_opp = xs[::-1, :, 0:3].reshape(m * k, 3)
        elif self._fixed_opponent is not None:
            p_opp = self._fixed_opponent
        else:
            p_opp = np.tile(_NO_OPPONENT, (k, 1))
        ctx = StageContext(np.ascontiguousarray(p_opp), self._weights)
        return xs, xs.reshape(m * k, NX), z[:m * self.nu].reshape(m * k, NU), ctx

    # ------------------------------------------------------------------ F and J
    def F(self, z: np.ndarray) -> np.ndarray:
        m, nu, nc = self.n_players, self.nu, self.nc
        _, xs, us, ctx = self._stage_args(z)
        j_x, j_u = self._cost.gradients(xs, us, ctx)
        u_all = z[:m * nu].reshape(m, nu)
        mu = z[m * nu:].reshape(m, 2, nc)
        grad = (self._su.T @ j_x.reshape(m, -1).T).T + j_u.reshape(m, nu)          # (m, nu)
        grad -= (mu[:, 0] - mu[:, 1]) @ self._c
        rows = self._c0 + u_all @ self._c.T                                        # (m, nc)
        out = np.empty(self.n)
        out[:m * nu] = grad.ravel()
        limits = np.stack([rows - self._lo, self._hi - rows], axis=1)              # (m, 2, nc)
        out[m * nu:] = limits.ravel()
        return out

    def J(self, z: np.ndarray) -> np.ndarray:
        m, nu, k = self.n_players, self.nu, self.k
        _, xs, us, ctx = self._stage_args(z)
        _, _, j_xx, _, j_uu, j_xp = self._cost.hessians(xs, us, ctx)
        jac = self._template.copy()  # the constant multiplier blocks, filled once
        n_cost = len(_COST_STATES)
        # The stage cost involves the state only through position, velocity and progress, and has no
        # state-input cross term: condense only those rows (tests assert the Jacobian by finite differences).
        h = j_xx[:, _COST_STATES[:, None], _COST_STATES[None, :]].reshape(m, k, n_cost, n_cost)
        h_xp = j_xp[:, _COST_STATES, :].reshape(m, k, n_cost, 3)
        for i in range(m):
            rows = slice(i * nu, (i + 1) * nu)
            jac[rows, rows] = condensed_hessian(h[i], j_uu[i * k:(i + 1) * k], self._su_cost, self._su_cost3)
            if m == 2 and np.any(h_xp[i]):
                j = 1 - i
                jac[rows, j * nu:(j + 1) * nu] = self._su_cost.T @ np.matmul(h_xp[i], self._su_pos3).reshape(
                    k * n_cost, nu)
        return jac

    # ------------------------------------------------------------------ structure
    def coupled(self, i: int) -> bool:
        """Whether player ``i``'s conditions involve the other player's decisions (its collision term is on)."""
        k = self.k
        return self.n_players == 2 and bool(np.any(self._weights[i * k:(i + 1) * k, W_QCOL] > 0.0))

    def player_mcp(self, i: int, z: np.ndarray, opponent_positions: np.ndarray | None,
                   cost: RacingCost) -> GameMCP:
        """Player ``i``'s own block of the MCP, the opponent's positions fixed (``cost`` over K stages), from
        ``z``'s values of its variables."""
        mu_lo, mu_hi = self.multipliers(z, i)
        z0 = np.concatenate([z[i * self.nu:(i + 1) * self.nu], mu_lo, mu_hi])
        opp = None if opponent_positions is None else np.ascontiguousarray(opponent_positions, dtype=float)
        return GameMCP(self.problem, cost, [self.players[i]], z0, opp)

    def with_multiplier_estimates(self, z: np.ndarray, active_tol: float = 1e-6) -> np.ndarray:
        """``z`` with every player's multipliers replaced by the first-order estimate at its decisions.

        Stationarity reads ``F_u = grad_u J^i - C^T (mu_lo - mu_hi)``: zero for the inputs off their bounds,
        ``>= 0`` / ``<= 0`` for those at their lower / upper bounds (within ``active_tol``). The estimate is the
        least-squares fit of the former subject to the latter and ``mu >= 0``, nonzero only on the constraint
        rows within ``active_tol`` of a bound: a small QP, with a tiny ridge that picks the smallest multipliers
        where the free inputs leave them undetermined.

        The crash's SQP answers come without multipliers; the previous equilibrium's, kept there, are wrong
        where the active set changed, and the MCP started far from a solution at a nearly optimal primal point
        (natural residual ~0.3 where the SQP's own was 1e-4) and could wander off to a worse one.
        """
        m, nu, nc = self.n_players, self.nu, self.nc
        out = np.asarray(z, dtype=float).copy()
        out[m * nu:] = 0.0
        grad = self.F(out)  # multipliers zero: the inputs' rows are the cost gradient
        for i in range(m):
            u = out[i * nu:(i + 1) * nu]
            g = grad[i * nu:(i + 1) * nu]
            rows = self._c0[i] + u @ self._c.T
            act_lo = np.flatnonzero(rows - self._lo[i] <= active_tol)
            act_hi = np.flatnonzero(self._hi[i] - rows <= active_tol)
            n_act = len(act_lo) + len(act_hi)
            if not n_act or not np.all(np.isfinite(g)):
                continue
            a = np.hstack([self._c[act_lo].T, -self._c[act_hi].T])           # F_u = g - a mu
            at_lo = u <= self.lb[i * nu:(i + 1) * nu] + active_tol
            at_hi = u >= self.ub[i * nu:(i + 1) * nu] - active_tol
            free = ~(at_lo | at_hi)
            a_f = a[free]
            h = 2.0 * a_f.T @ a_f
            h[np.diag_indices(n_act)] += 1e-12 * max(1.0, float(np.trace(h)))
            bound = at_lo | at_hi
            # exact active set or the plain fit below: proxsuite, the DenseQP's fallback, ran for seconds on
            # some of these (unbounded multipliers) and hung a HIL planner
            qp = DenseQP(n_act, a[bound], fallback=False)
            mu = qp.solve(-2.0 * a_f.T @ g[free], np.where(at_hi[bound], g[bound], -np.inf),
                          np.where(at_lo[bound], g[bound], np.inf), np.zeros(n_act), np.full(n_act, np.inf), h=h)
            if mu is None:  # the sign conditions cannot all hold: the plain non-negative fit
                mu, _ = nnls(a_f, g[free])
            base = m * nu + 2 * i * nc
            out[base + act_lo] = mu[:len(act_lo)]
            out[base + nc + act_hi] = mu[len(act_lo):]
        return out

    def join(self, parts: dict[int, np.ndarray]) -> np.ndarray:
        """The joint ``z`` from each player's own-block solution (layout of :meth:`player_mcp`)."""
        z = np.empty(self.n)
        m, nu, nc = self.n_players, self.nu, self.nc
        for i, zi in parts.items():
            z[i * nu:(i + 1) * nu] = zi[:nu]
            base = m * nu + 2 * i * nc
            z[base:base + 2 * nc] = zi[nu:]
        return z

    # ------------------------------------------------------------------ checks
    def costs(self, z: np.ndarray) -> list[float]:
        """Each player's J^i at ``z`` (exact spline)."""
        m, k = self.n_players, self.k
        _, xs, us, ctx = self._stage_args(z)
        stage = self._cost.stage_values(xs, us, ctx)
        return [float(np.sum(stage[i * k:(i + 1) * k])) for i in range(m)]

    def dynamics_multipliers(self, z: np.ndarray, i: int) -> np.ndarray:
        """The multipliers ``lambda`` (K, 11) of player ``i``'s dynamics ``x[k+1] = A x[k] + B u[k]`` in the
        non-condensed KKT system (Lagrangian ``J - mu_lo (c - lo) - mu_hi (hi - c) - sum lambda_k^T
        (x[k+1] - A x[k] - B u[k])``), recovered from the condensed solution by the adjoint recursion
        ``lambda_{K-1} = g_K``, ``lambda_{k-1} = g_k + A^T lambda_k``, ``g_k = dJ/dx_k - dc/dx_k (mu_lo - mu_hi)``."""
        k = self.k
        _, xs, us, ctx = self._stage_args(z)
        j_x, _ = self._cost.gradients(xs, us, ctx)
        g = j_x[i * k:(i + 1) * k].copy()
        mu_lo, mu_hi = self.multipliers(z, i)
        g[:, self.problem.sqp._idx] -= (mu_lo - mu_hi).reshape(k, -1)
        a = self.problem.model.A
        lam = np.zeros((k, NX))
        lam[-1] = g[-1]
        for s in range(k - 2, -1, -1):
            lam[s] = g[s] + a.T @ lam[s + 1]
        return lam


class MPGPlanner:
    """``mpg``: plays its part of a local Nash equilibrium of the two-player game, and predicts the opponent by it.

    Each planning step: (1) a crash point — one Gauss-Seidel sweep of best responses (each player's own
    problem by the SQP, with Newton steps and multiplier estimates, the defender first; its problem does not
    involve the attacker), warm-started from the previous equilibrium shifted in time; (2) the game's MCP
    (:class:`GameMCP`) solved from there by the semismooth Newton method of ``planners.mcp`` to the configured
    natural residual, within the time budget.
    When the MCP does not reach its tolerance, the better (lower natural residual) of its best iterate and the
    crash point is played, with status MAX_ITER / TIME_LIMIT and its residual in ``Plan.extras``, as the MPC
    does with an unconverged SQP; a solver exception or a non-finite point keeps the previous plan (FALLBACK),
    as the MPC planners do.
    """

    name = "mpg"

    def __init__(self, track: Track, rules: Rules, config: PlannerConfig, timed: bool = True):
        self.timed = timed  # False: no wall-clock budget (see planners.registry.PlannerContext)
        self.problem = SinglePlayerProblem(track, rules, config)
        self.track, self.rules, self.config = track, rules, config
        self.settings = config.mpg
        # The crash's best responses: the MPC's SQP, run further (its stopping rule is for 50 ms replanning).
        mpg = config.mpg
        crash_sqp = replace(config.sqp, max_iterations=mpg.best_response_iterations,
                            max_iterations_cold=max(config.sqp.max_iterations_cold, mpg.best_response_iterations),
                            cost_tolerance=mpg.best_response_cost_tolerance,
                            exact_hessian=mpg.best_response_exact_hessian,
                            step_tolerance=mpg.best_response_step_tolerance)
        self._crash = [SinglePlayerProblem(track, rules, replace(config, sqp=crash_sqp), timed) for _ in range(2)]
        k = config.model.horizon
        self._game_costs = {m: RacingCost(track, config.cost, m * k) for m in (1, 2)}  # kernels over m*K stages
        for cost in self._game_costs.values():
            cost.load_game_kernels()  # at start-up: a first-time compile inside plan() was a 0.5 s first step
        self.last: Plan | None = None
        self.last_result: MCPResult | None = None
        self._last_z: np.ndarray | None = None
        self._last_mcp: GameMCP | None = None
        self._last_key: tuple = ()

    def reset(self) -> None:
        self.last = None
        self._last_z = None
        self._last_mcp = None
        self._last_key = ()
        for pb in self._crash:
            pb.reset()

    # ------------------------------------------------------------------ the MCP
    def build_mcp(self, obs: Observation, crash: bool = True, deadline: float | None = None) -> GameMCP:
        """The game of this planning step as an MCP; MCP player 0 is the ego, player 1 its opponent.

        ``z0`` is the crash point (``crash=True``) or the previous equilibrium shifted in time (zeros on a
        cold start). Every other solver can be run on exactly this problem. ``deadline`` (a
        ``time.perf_counter()`` value) bounds the crash's own MCP solve (see :meth:`_best_responses`).
        """
        order = (obs.ego,) if obs.opponent is None else (obs.ego, obs.opponent)
        warm_u, warm_mu = self._warm_start(obs, order)
        if not crash:
            return self._game(obs, order, warm_u, warm_mu)
        return self._best_responses(obs, order, warm_u, warm_mu, deadline)

    def _block(self, obs: Observation, order: tuple[int, ...], slot: int, us_guess: np.ndarray):
        """Player ``order[slot]``'s :class:`PlayerBlock` (its stage weights scheduled along ``us_guess``'s
        rollout) and its inputs made feasible."""
        pb, sqp = self.problem, self.problem.sqp
        k = pb.model.horizon
        idx = order[slot]
        x0 = pb.state_of(obs.players[idx])
        attacker = obs.attacker == idx
        us0 = sqp.make_feasible(x0, us_guess)
        ctx = pb.cost.context(sqp.rollout(x0, us0)[:, THETA], np.tile(_NO_OPPONENT, (k, 1)),
                              attacker=attacker and len(order) == 2,
                              v_max=self.config.planned_speed(self.rules, attacker),
                              r_col=self.config.planned_collision_radius(self.rules))
        lo, hi = sqp.state_bounds(x0)
        free = sqp.sx @ x0
        rows = (np.arange(k)[:, None] * NX + sqp._idx[None, :]).ravel()
        return PlayerBlock(x0, ctx, lo.ravel(), hi.ravel(), free[rows], free.reshape(k, NX), attacker), us0

    def _game(self, obs: Observation, order: tuple[int, ...], guesses: list[np.ndarray],
              mus: list[np.ndarray], blocks: dict[int, PlayerBlock] | None = None) -> GameMCP:
        """The MCP from each player's inputs and multipliers; ``blocks`` (by slot) are players already set up
        (their inputs feasible)."""
        players, z_u = [], []
        for slot in range(len(order)):
            if blocks and slot in blocks:
                block = blocks[slot]
                us0 = self.problem.sqp.make_feasible(block.x0, guesses[slot])
            else:
                block, us0 = self._block(obs, order, slot, guesses[slot])
            players.append(block)
            z_u.append(np.asarray(us0).ravel())
        return GameMCP(self.problem, self._game_costs[len(order)], players, np.concatenate(z_u + list(mus)))

    def _warm_start(self, obs: Observation, order: tuple[int, ...]):
        """Previous equilibrium's inputs shifted to ``obs.t`` and its multipliers; zeros when there is none."""
        k = self.problem.model.horizon
        nc = self.problem.sqp._c.shape[0]
        key = (order, obs.attacker)
        prev, z_prev = self._last_mcp, self._last_z
        if prev is None or z_prev is None or key != self._last_key or obs.t >= self.last.t_end:
            return [np.zeros((k, NU)) for _ in order], [np.zeros(2 * nc) for _ in order]
        us, mus = [], []
        for slot in range(len(order)):
            plan = Plan(self.last.t0, self.problem.model.dt, prev.trajectories(z_prev)[slot],
                        prev.inputs(z_prev, slot), PlanStatus.OK)
            us.append(plan.shifted_inputs(obs.t, k))
            mu_lo, mu_hi = prev.multipliers(z_prev, slot)
            mus.append(np.concatenate([mu_lo, mu_hi]))
        return us, mus

    def _best_responses(self, obs: Observation, order: tuple[int, ...], warm: list[np.ndarray],
                        warm_mu: list[np.ndarray], deadline: float | None = None) -> GameMCP:
        """The crash: Gauss-Seidel sweeps of best responses, the defender (or lone player) first.

        In a two-player game the defender's conditions do not involve the attacker (no collision term), so its
        block of the MCP is solved exactly (its own MCP, from its SQP best response) before the attacker's best
        response is computed: the attacker then answers the defender's equilibrium trajectory itself. (Against
        the SQP's defender, which the MCP still moves by up to ~0.1 m, the attacker's stiff collision term left
        its best response far from stationary, and its MCP block took many Newton iterations or none converged.)

        Each best response is the SQP (Newton steps, ``mpg.best_response_exact_hessian``) on exactly the
        problem of that player's block of the MCP (its weights scheduled from the same guess), and it hands the
        MCP its multipliers too (:meth:`GameMCP.with_multiplier_estimates`): the MCP then starts at a KKT
        point of each block to the SQP's accuracy and mostly only polishes it. The MCP's semismooth Newton
        method, globalised on the merit ``|Phi|^2``, stalls at that merit's non-KKT stationary points where the
        Hessian is indefinite, as near the track's sharper turns; the SQP descends the cost itself.
        """
        k = self.problem.model.horizon
        s = self.settings
        guesses = {idx: warm[slot] for slot, idx in enumerate(order)}
        mus = {idx: warm_mu[slot] for slot, idx in enumerate(order)}
        trajectories: dict[int, np.ndarray] = {}
        blocks: dict[int, PlayerBlock] = {}
        solved: dict[int, MCPResult] = {}
        for _ in range(s.best_response_sweeps):
            for idx in sorted(order, key=lambda j: j == obs.attacker):
                slot = order.index(idx)
                pb = self._crash[slot]
                x0 = pb.state_of(obs.players[idx])
                attacker = idx == obs.attacker
                others = [j for j in order if j != idx]
                if others:
                    other = others[0]
                    p_opp = (trajectories[other][1:, POS] if other in trajectories
                             else pb.sqp.rollout(pb.state_of(obs.players[other]), guesses[other])[:, POS])
                else:
                    p_opp = np.tile(_NO_OPPONENT, (k, 1))
                collision = attacker and bool(others)
                # The player's block of the game is the problem its SQP solves: the contouring weight's schedule
                # (q_c along theta) from the same guess. (Re-scheduled along the SQP's answer after it, the MCP
                # had a different problem to solve from there, natural residual ~1-6 at its start, and stalled
                # on some: its merit's non-KKT stationary points where the Hessian is indefinite.)
                block, _ = self._block(obs, order, slot, guesses[idx])
                blocks[slot] = block
                ctx = StageContext(np.ascontiguousarray(p_opp), block.ctx.weights)
                res = self._best_response(pb, x0, guesses[idx], ctx, deadline)
                if collision and res.status.has_new_plan and self._near(res.xs[1:, POS], p_opp):
                    # Near the opponent the attacker's problem has several local optima (which side, before or
                    # behind); the equilibrium's own basin need not hold the best one. Try a fresh start too.
                    fresh = self._best_response(pb, x0, np.zeros((k, NU)), ctx, deadline)
                    if fresh.status.has_new_plan and fresh.cost < res.cost:
                        res = fresh
                if res.status.has_new_plan:
                    # Where the answer moved the schedule (a cold start, a gate coming into the horizon), the
                    # problem scheduled along the answer, as a warm-started MPC would have it next step: the SQP
                    # again, from its answer (a few Newton steps). From a cold start the warm guess's schedule
                    # alone settled the attacker in worse basins (tests/test_mpg.py's best-response check).
                    q_c = block.ctx.weights[:, W_QC]
                    q_c_moved = self.problem.cost.contour_weight(res.xs[1:, THETA])  # _block's schedule of res.us
                    if np.max(np.abs(q_c_moved - q_c)) > s.reschedule_tolerance * np.max(q_c):
                        block, _ = self._block(obs, order, slot, res.us)
                        blocks[slot] = block
                        ctx = StageContext(np.ascontiguousarray(p_opp), block.ctx.weights)
                        again = self._best_response(pb, x0, res.us, ctx, deadline)
                        if again.status.has_new_plan:
                            res = again
                    guesses[idx] = res.us
                    trajectories[idx] = res.xs
                    alone = GameMCP(self.problem, self._game_costs[1], [block],
                                    np.concatenate([res.us.ravel(), mus[idx]]), p_opp if collision else None)
                    mus[idx] = alone.with_multiplier_estimates(alone.z0)[alone.nu:]
                if others and not collision:
                    # The defender: solve its own block of the game exactly, with its own MCP.
                    us0 = pb.sqp.make_feasible(x0, guesses[idx])
                    own = GameMCP(self.problem, self._game_costs[1], [block], np.concatenate([us0.ravel(), mus[idx]]))
                    r = solve_mcp(own.F, own.J, own.lb, own.ub, own.z0, tol=s.tolerance, max_iter=s.max_iterations,
                                  time_limit=self._remaining(deadline))
                    if np.all(np.isfinite(r.z)) and np.all(np.isfinite(own.F(r.z))):
                        guesses[idx] = own.inputs(r.z, 0).copy()
                        mus[idx] = r.z[own.nu:].copy()
                        trajectories[idx] = np.vstack([x0[None], own.states(r.z, 0)])
                        solved[slot] = r
                    else:
                        guesses[idx] = us0
                        solved.pop(slot, None)
        game = self._game(obs, order, [guesses[idx] for idx in order], [mus[idx] for idx in order], blocks)
        game.solved_blocks = solved
        return game

    def _best_response(self, pb: SinglePlayerProblem, x0: np.ndarray, us_guess: np.ndarray, ctx: StageContext,
                       deadline: float | None):
        """The crash SQP's answer from ``us_guess`` to the problem of ``ctx`` (a player's block's weights, the
        opponent's positions), within what is left of the planning step."""
        s = pb.config.sqp
        iterations = s.max_iterations_cold if not np.any(us_guess) else s.max_iterations
        budget = self._remaining(deadline) if self.timed else float("inf")
        return pb.sqp.solve(x0, us_guess, ctx, iterations, budget)

    def _remaining(self, deadline: float | None) -> float | None:
        """Seconds left before ``deadline`` (at least a tenth of the budget, as the MCP solve gets), or None."""
        if deadline is None:
            return None
        budget = self.settings.time_budget_s
        return max(deadline - time.perf_counter(), 0.1 * budget)

    def _near(self, positions: np.ndarray, opponent: np.ndarray) -> bool:
        """Whether a planned trajectory comes within the planned collision radius plus its width of the opponent."""
        reach = self.config.planned_collision_radius(self.rules) + self.settings.multistart_distance_m
        return bool(np.min(np.linalg.norm(positions - opponent, axis=1)) < reach)

    # ------------------------------------------------------------------ planning
    def plan(self, obs: Observation) -> Plan:
        start = time.perf_counter()
        try:
            mcp = self.build_mcp(obs, deadline=start + self.settings.time_budget_s if self.timed else None)
            result = self._solve(mcp, start)
        except Exception as exc:  # a solver exception must never crash a race
            return self._fallback(obs, time.perf_counter() - start, f"MPG raised {type(exc).__name__}: {exc}")
        self.last_result = result
        z, status = result.z, PlanStatus.OK
        if not result.solved:
            # Play the better of the solver's best iterate and the crash point (itself a pair of best responses
            # by the SQP): an approximate equilibrium, reported as such, as the MPC reports an unconverged SQP.
            crash_residual = natural_residual(mcp.z0, mcp.F(mcp.z0), mcp.lb, mcp.ub)
            if not crash_residual >= result.residual:
                z = mcp.z0
            if not np.all(np.isfinite(mcp.F(z))):
                return self._fallback(obs, time.perf_counter() - start, f"MCP {result.status}: no finite point",
                                      result.iterations)
            status = PlanStatus.TIME_LIMIT if result.status == "time_limit" else PlanStatus.MAX_ITER
        trajs = mcp.trajectories(z)
        costs = mcp.costs(z)
        ego_inputs = mcp.inputs(z, 0).copy()
        x0 = mcp.players[0].x0
        if status is not PlanStatus.OK:  # an unconverged iterate may cross a state limit: saturate it
            ego_inputs = self.problem.sqp.make_feasible(x0, ego_inputs)
            trajs[0] = np.vstack([x0[None], self.problem.sqp.rollout(x0, ego_inputs)])
        opponent = trajs[1] if len(trajs) > 1 else None
        plan = Plan(obs.t, self.problem.model.dt, trajs[0], ego_inputs, status, opponent, result.iterations,
                    time.perf_counter() - start, costs[0],
                    "" if status is PlanStatus.OK else f"MCP {result.status}; played the best iterate",
                    extras={"residual": natural_residual(z, mcp.F(z), mcp.lb, mcp.ub),
                            "opponent_cost": costs[1] if len(costs) > 1 else None})
        self.last = plan
        self._last_z = z.copy()
        self._last_mcp = mcp
        self._last_key = ((obs.ego,) if obs.opponent is None else (obs.ego, obs.opponent), obs.attacker)
        return plan

    def _solve(self, mcp: GameMCP, start: float) -> MCPResult:
        """Solve the game's MCP within the time budget.

        When one player's conditions do not involve the other's decisions (the defender's: its cost has no
        collision term), the MCP's Jacobian is block-triangular and it is solved exactly as such: that
        player's block first, then the other's with it fixed; each half is half the size. The joint natural
        residual of the combined answer is what is reported.
        """
        s = self.settings

        def remaining():
            if not self.timed:
                return None
            return max(s.time_budget_s - (time.perf_counter() - start), 0.1 * s.time_budget_s)

        if mcp.n_players == 2 and mcp.coupled(0) != mcp.coupled(1):
            leader = 0 if not mcp.coupled(0) else 1
            follower = 1 - leader
            first = mcp.player_mcp(leader, mcp.z0, None, self._game_costs[1])
            r1 = mcp.solved_blocks.get(leader)  # the crash has solved it already (its answer is in z0)
            if r1 is None:
                r1 = solve_mcp(first.F, first.J, first.lb, first.ub, first.z0, tol=s.tolerance,
                               max_iter=s.max_iterations, time_limit=remaining())
            leader_positions = first.states(r1.z, 0)[:, POS]
            second = mcp.player_mcp(follower, mcp.z0, leader_positions, self._game_costs[1])
            r2 = solve_mcp(second.F, second.J, second.lb, second.ub, second.z0, tol=s.tolerance,
                           max_iter=s.max_iterations, time_limit=remaining())
            z = mcp.join({leader: r1.z, follower: r2.z})
            residual = natural_residual(z, mcp.F(z), mcp.lb, mcp.ub)
            statuses = (r1.status, r2.status)
            status = "solved" if residual <= s.tolerance else next(
                (x for x in ("time_limit", "failed", "max_iter") if x in statuses), "max_iter")
            return MCPResult(z, status, r1.iterations + r2.iterations, residual, time.perf_counter() - start,
                             "; ".join(m for m in (r1.message, r2.message) if m), r1.newton_steps + r2.newton_steps,
                             r1.fallback_steps + r2.fallback_steps)
        return solve_mcp(mcp.F, mcp.J, mcp.lb, mcp.ub, mcp.z0, tol=s.tolerance, max_iter=s.max_iterations,
                         time_limit=remaining())

    def _fallback(self, obs: Observation, elapsed: float, message: str, iterations: int = 0) -> Plan:
        """As the MPC planners: the previous plan (FALLBACK) while it lasts, else FAILED."""
        self._last_z = None  # the next step starts again from best responses alone
        if self.last is not None and obs.t < self.last.t_end:
            old = self.last
            return Plan(old.t0, old.dt, old.states, old.inputs, PlanStatus.FALLBACK, old.opponent, iterations,
                        elapsed, old.cost, message)
        k = self.problem.model.horizon
        x0 = self.problem.state_of(obs.players[obs.ego])
        return Plan(obs.t, self.problem.model.dt, np.tile(x0, (k + 1, 1)), np.zeros((k, NU)), PlanStatus.FAILED,
                    None, iterations, elapsed, float("nan"), message)


def make_mpg(ctx) -> MPGPlanner:
    """Registry factory of ``mpg``."""
    return MPGPlanner(ctx.track, ctx.rules, ctx.config, ctx.timed)
