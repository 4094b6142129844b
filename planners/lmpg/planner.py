"""``lmpg`` / ``lmpg_gen``: the learned model predictive game as a planner.

Each planning step encodes the state for both players, runs their networks (plain numpy) and projects each
reference onto the actuation limits with the exact active-set QP (four 20-variable QPs, ``ChannelProjector``):
the ego's strategy is its plan, the opponent's is the prediction (of the bare policy, ``guard=False``). A few
hundred microseconds, no autograd, one thread. ``lmpg`` loads the model trained for the race's track
(``planners/lmpg/models/lmpg_<track>.pt``); ``lmpg_gen`` the generalist trained on the ``train_*`` tracks only.

**Guard** (not in the paper): a learned policy is only approximately optimal, and near a hard rule an approximation
error loses the race on the spot. When the policy's plan, within its first ``lmpg_guard.horizon_s``
(``configs/planner.yaml``), exceeds the role's speed limit minus ``margin_mps`` (R6), or, for the attacker, comes
closer to the predicted defender than R3's radius plus ``collision_margin_m``, or leaves the ``corridor_m`` around
the centre line (gates, R4; track limit, R5; ``unseen_track_corridor_m`` on a track the model was not trained on, as
``lmpg_gen`` races), it is repaired by the MPC's SQP (the problem ``mpc_sopt`` solves: this player's cost against
a prediction of the opponent, at the speed the MPCs plan), warm-started from the policy's strategy. That
prediction (``lmpg_guard.prediction``) is by default kinematic: the opponent keeps its measured acceleration up to
the speed the MPCs plan in its role. The opponent network's strategy is the defender of the policy's own game,
which blocks; an attacker checked and repaired against it followed real defenders that do not for whole lobes of
the track (target 1: 20 of 40 races won against ``mpc_cvel`` with it, 34 of 40 kinematic; docs/results.md).
With ``check_constant_velocity_defender`` the attacker also keeps that distance from the defender flying on at its
measured velocity, and the repair avoids the nearer of the two. It costs an MPC solve in the steps where it
triggers, which ``Plan.extras["guarded"]`` records (and the race log counts); it can be switched off
(``LMPGPlanner(..., guard=False)``) to measure the bare policy. A repair that fails, or stops unconverged (the SQP's
wall-clock budget on a loaded machine) while the plan still breaks one of the guard's conditions, is not flown: the
planner keeps its previous plan (``FALLBACK``, counted in ``guard_rejections``), as the MPCs do when their solve
fails. A converged repair is flown as the MPC would fly it. With ``lmpg_guard.projection_iterations`` > 0 the
guard first projects the network's reference onto the rules it checks (``planners.lmpg.safety_projection``: the
layer's QP with R6, R3 and a corridor added, linearised, R3 and R6 elastic), and only what that cannot repair goes
to the SQP (``Plan.extras["repair"]``: "projection" or "sqp"). Where the actuation
limits cannot meet the rules at all (the drone already too close, or too fast in the first 0.1-0.2 s), a projected
plan is judged against what they could attain there instead (``Plan.extras["tolerated"]``), as a converged SQP
repair is flown: on 368 race states the SQP came no nearer to the rules in any of the 27 such states. Projection
first, in 40 target-1 races: lmpg's race p99 1.4 ms instead of 5.8-8.2, 34 won against 34-39 with the SQP only;
off by default until its emulator races are compared with the SQP's (docs/results.md).
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from planners.dynamics import NU
from planners.lmpg.encoding import ObservationSpec, encode_one, lookahead_rows
from planners.lmpg.policy import NetworkShape, NumpyMLP, PolicyNet
from planners.lmpg.qp_layer import ChannelProjector
from planners.lmpg.safety_projection import Attainable, SafetyProjection
from planners.mpc import SinglePlayerProblem, constant_acceleration_prediction, constant_velocity_prediction
from planners.plan import Observation, Plan, PlanStatus, initial_state
from planners.planner_config import PlannerConfig
from planners.rules import Rules
from planners.track import Track

MODEL_DIR = Path(__file__).resolve().parent / "models"


class ModelNotFound(KeyError):
    pass


def model_path(name: str) -> Path:
    path = MODEL_DIR / f"{name}.pt"
    if not path.is_file():
        shipped = ", ".join(sorted(p.stem for p in MODEL_DIR.glob("*.pt"))) or "none"
        raise ModelNotFound(f"no LMPG model {name!r} (shipped: {shipped}); train one with `groundstation train`")
    return path


def load_networks(path: Path, horizon: int) -> tuple[list[PolicyNet], dict]:
    """The two players' networks of a checkpoint and its metadata."""
    data = torch.load(path, map_location="cpu", weights_only=False)
    net_cfg = data["network"]
    obs = net_cfg.get("observation") or {}
    spec = ObservationSpec(int(obs.get("lookahead_points", 3)), float(obs.get("spacing_m", 0.75)),
                           bool(obs.get("world_position", False)), bool(obs.get("opponent_acceleration", False)))
    shape = NetworkShape(tuple(net_cfg["hidden"]), float(net_cfg["output_gain"]), spec, int(net_cfg.get("basis", 0)))
    if int(data["horizon"]) != horizon:
        raise ValueError(f"{path}: trained for a horizon of {data['horizon']} stages, the planner has {horizon}")
    nets = []
    for state in data["networks"]:
        net = PolicyNet(horizon, shape, np.zeros(NU), torch.Generator().manual_seed(0))
        state = dict(state)
        if state["scale"].numel() != NU:  # checkpoints before the output basis stored the scale per stage
            state["scale"] = state["scale"].reshape(-1, NU)[0]
        net.load_state_dict(state)
        nets.append(net)
    return nets, data


def slow_to_speed(states: np.ndarray, dt: float, v_max: float) -> np.ndarray:
    """Planner-model states (K + 1, 11) at knots ``dt`` apart, retimed along their own path so that no knot
    interval is covered faster than ``v_max`` (m/s): the same positions in the same order, reached later where the
    trajectory was faster. Progress theta follows the path, and velocity, acceleration and ``v_theta`` are
    differenced from the retimed knots; the first knot (the measured state) is kept. Unchanged if already within."""
    p = states[:, 0:3]
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    step = v_max * dt
    if not np.any(seg > step + 1e-9):
        return states
    length = np.concatenate(([0.0], np.cumsum(seg)))
    # the distance along the path at knot k: min(length[k], reached[k - 1] + step), i.e. in closed form
    # min over j <= k of length[j] + (k - j) step
    k = np.arange(len(length))
    reached = k * step + np.minimum.accumulate(length - k * step)
    out = states.copy()
    idx = np.clip(np.searchsorted(length, reached, side="right") - 1, 0, len(seg) - 1)
    frac = np.divide(reached - length[idx], seg[idx], out=np.zeros_like(reached), where=seg[idx] > 0)
    frac = np.clip(frac, 0.0, 1.0)[:, None]
    out[:, 0:3] = p[idx] + frac * (p[idx + 1] - p[idx])
    out[:, 9] = states[idx, 9] + frac[:, 0] * (states[idx + 1, 9] - states[idx, 9])
    out[1:, 3:6] = np.diff(out[:, 0:3], axis=0) / dt
    out[1:, 6:9] = np.diff(out[:, 3:6], axis=0) / dt
    out[1:, 10] = np.maximum(np.diff(out[:, 9]) / dt, 0.0)
    return out


# the projection's attainable values hold to its linearisation's accuracy (an R6 cut under-estimates a speed by
# up to ~5 mm/s where the plan turns): a plan is judged against them this much looser (m, m/s)
_ATTAINABLE_TOL = 0.01


class LMPGPlanner:
    def __init__(self, track: Track, rules: Rules, config: PlannerConfig, checkpoint: Path, name: str = "lmpg",
                 relax: float = 0.0, guard: bool = True, timed: bool = True):
        self.name = name
        self.track, self.rules, self.config = track, rules, config
        self.model = config.point_mass()
        self.limits = config.actuation_limits(rules)
        nets, self.meta = load_networks(checkpoint, self.model.horizon)
        self.observation = nets[0].observation
        self._mlps = [NumpyMLP(net) for net in nets]
        self._project = [ChannelProjector(self.limits, self.model.dt, self.model.horizon) for _ in range(2)]
        self.relax = relax
        self.guard = guard and config.lmpg_guard.enabled
        self.guard_margin = config.lmpg_guard.margin_mps
        self.guard_distance = rules.collision_radius_m + config.lmpg_guard.collision_margin_m
        # a policy off the tracks it learned (lmpg_gen always) strays far more: its own corridor check
        self.on_trained_track = track.name in (self.meta.get("tracks") or ())
        unseen = config.lmpg_guard.unseen_track_corridor_m
        self.guard_corridor = config.lmpg_guard.corridor_m if self.on_trained_track or unseen <= 0 else unseen
        self._guard_stages = max(1, min(self.model.horizon, round(config.lmpg_guard.horizon_s / self.model.dt)))
        self._times = self.model.dt * np.arange(1, self.model.horizon + 1)
        # the repair starts from a strategy the SQP has not seen: give it the iterations of a cold start
        repair_cfg = replace(config, sqp=replace(config.sqp, max_iterations=config.sqp.max_iterations_cold))
        # ... at the speed the MPCs plan (margins.speed_mps), or with repair_at_trained_speed at the policy's
        # training margin (0.5 m/s for the shipped models): a defender then repaired to 1.5 m/s against the MPCs'
        # 1.75 and won 2-3 of 40 target-1 races (20 at the MPCs' speed; docs/results.md)
        trained_margin = (self.meta.get("planner_config") or {}).get("margins", {}).get("speed_mps")
        if trained_margin is not None and config.lmpg_guard.repair_at_trained_speed:
            repair_cfg = replace(repair_cfg, margins=replace(repair_cfg.margins, speed_mps=float(trained_margin)))
        self._repair = SinglePlayerProblem(track, rules, repair_cfg, timed) if self.guard else None
        self._repair_config = repair_cfg
        iterations = config.lmpg_guard.projection_iterations
        self._projection = SafetyProjection(self.model, self.limits, self._guard_stages, iterations) \
            if self.guard and iterations > 0 else None
        self.guarded = 0
        self.projected = 0          # guarded plans repaired by the projection (the rest by the SQP)
        self.tolerated = 0          # ... of which flown short of the guard's rules by what the limits could not meet
        self.guard_rejections = 0   # repairs that failed, or stopped unconverged and still unsafe: previous plan
        self.last: Plan | None = None
        self._last_attacking_t: float | None = None   # the last plan's time (s) as the attacker: R6's grace

    def reset(self) -> None:
        self.last = None
        self._last_attacking_t = None

    def reference(self, slot: int, ego: np.ndarray, opp: np.ndarray | None, attacker: bool,
                  rows: np.ndarray | None = None) -> np.ndarray:
        """Network ``slot``'s reference inputs ``u_hat`` (K, 4) for the ego state against the opponent state
        (planner-model states); ``rows``: the ego's ``lookahead_rows``, if known."""
        return self._mlps[slot](encode_one(self.track, ego, opp, attacker, self.observation, rows))

    def strategy(self, slot: int, ego: np.ndarray, opp: np.ndarray | None, attacker: bool,
                 rows: np.ndarray | None = None) -> np.ndarray | None:
        """Inputs (K, 4) of network ``slot``: its reference projected onto the actuation limits (the layer)."""
        return self._project[slot](self.reference(slot, ego, opp, attacker, rows), ego, self.relax)

    def predict(self, opp: np.ndarray, ego: np.ndarray, opp_attacks: bool,
                opp_rows: np.ndarray | None = None) -> np.ndarray | None:
        """The opponent's predicted states (K + 1, 11), which the guard checks the plan against and repairs
        against. With the guard on and ``lmpg_guard.prediction: constant_acceleration`` (the default), the
        opponent keeping its measured acceleration up to the speed the repair plans at in the opponent's role (R6
        less ``margins.speed_mps``, as the MPCs plan; :func:`~planners.mpc.constant_acceleration_prediction`): up
        to R6's limit itself, an attacker closing on a defender accelerating from the grid expected it 0.25 m/s
        faster than it flew and hit it in HIL. Otherwise its own network's strategy (slot 1)
        rolled out (None if its QP fails); with the guard on and ``lmpg_guard.predict_within_r6``, slowed along its
        path to the opponent's role speed limit: the network predicts a defender over R6's limit in most attacking
        steps (p50 2.25 m/s in the first 0.5 s against its 2.0 limit, 4.75 over the horizon), and an attacker that
        believes it flies into the real one. The network's defender is its Nash counterpart, which blocks: an
        attacker repaired against it follows a defender that does not block for a whole lobe (docs/results.md)."""
        guard = self.config.lmpg_guard
        if self.guard and guard.prediction == "constant_acceleration":
            return constant_acceleration_prediction(opp, self._times,
                                                    self._repair_config.planned_speed(self.rules, opp_attacks))
        u_opp = self.strategy(1, opp, ego, opp_attacks, opp_rows)
        if u_opp is None:
            return None
        states = self.model.rollout(opp, u_opp)
        if self.guard and guard.predict_within_r6:
            states = slow_to_speed(states, self.model.dt, self.rules.max_speed(opp_attacks))
        return states

    def _state(self, player) -> tuple[np.ndarray, np.ndarray]:
        """A player's planner-model state and its lookahead rows (one C call gives both the tangent and the
        centre-line points the encoding needs)."""
        rows = lookahead_rows(self.track, float(player.progress), self.observation)
        tangent = rows[0, 4:7] / np.linalg.norm(rows[0, 4:7])
        return initial_state(player, tangent, self.limits.v_theta_max), rows

    def plan(self, obs: Observation) -> Plan:
        start = time.perf_counter()
        if obs.ego_is_attacker:
            self._last_attacking_t = obs.t
        ego_state, ego_rows = self._state(obs.players[obs.ego])
        opp_index = obs.opponent
        opp_state = opp_rows = None
        if opp_index is not None:
            opp_state, opp_rows = self._state(obs.players[opp_index])
        try:
            u_hat = self.reference(0, ego_state, opp_state, obs.ego_is_attacker, ego_rows)
            us = self._project[0](u_hat, ego_state, self.relax)
            prediction = None
            if opp_state is not None:
                prediction = self.predict(opp_state, ego_state, obs.attacker == opp_index, opp_rows)
        except Exception as exc:  # never crash a race
            return self._fallback(obs, start, f"LMPG raised {type(exc).__name__}: {exc}")
        if us is None:
            return self._fallback(obs, start, "the trajectory QP failed")
        states = self.model.rollout(ego_state, us)
        guarded, repair, tolerated = False, "", False
        defenders = self._defenders(obs, opp_state, prediction)
        if self.guard and self._unsafe(obs, states, defenders):
            # repaired against the defender (hypothesis) the policy's plan comes closest to
            nearest = min(defenders, key=lambda d: self._gap(states, d[1]))[1] if defenders else prediction
            projected = self._project_safely(obs, ego_state, u_hat, us, nearest, defenders)
            if projected is not None:
                us, states, repair = projected, self.model.rollout(ego_state, projected), "projection"
                self.projected += 1
                tolerated = self._projection.tolerated
                self.tolerated += tolerated
            else:
                repaired = self._guard(obs, ego_state, us, nearest)
                problem = ""
                if not repaired.status.has_new_plan:
                    problem = f"the guard's repair failed: {repaired.message}"
                elif repaired.status is not PlanStatus.OK:
                    # an SQP stopped early (its wall-clock budget on a loaded machine: one iteration) can return
                    # the policy's plan almost unchanged; a converged repair is flown as the MPC would fly it
                    unsafe = self._unsafe(obs, repaired.xs, defenders)
                    if unsafe:
                        problem = (f"the guard's repair stopped unconverged ({repaired.status.value}, "
                                   f"{repaired.iterations} iterations) and is still unsafe: {unsafe}")
                if problem:
                    self.guard_rejections += 1
                    return self._fallback(obs, start, problem)
                us, states, repair = repaired.us, repaired.xs, "sqp"
            guarded = True
            self.guarded += 1
        # the guard checked the policy's plan (projected or not) only over its horizon; beyond, it may run far
        # over the limits (55 % of unrepaired plans do): a drone whose planner stalls must not fly on into that
        # (an SQP repair is a solution over the whole horizon)
        checked = None if repair == "sqp" or not self.guard else self._guard_stages * self.model.dt
        plan = Plan(obs.t, self.model.dt, states, us, PlanStatus.OK, prediction, 1, time.perf_counter() - start,
                    extras={"guarded": guarded, "repair": repair, "tolerated": tolerated}, checked_s=checked)
        self.last = plan
        return plan

    def _defenders(self, obs: Observation, opp_state: np.ndarray | None,
                   prediction: np.ndarray | None) -> list[tuple[str, np.ndarray]]:
        """The defender's futures (name, states (K + 1, 11)) the attacker's plan must keep R3's distance from:
        the opponent network's prediction and, with ``lmpg_guard.check_constant_velocity_defender``, the defender
        flying on at its measured velocity (what ``mpc_cvel`` predicts). Empty as the defender (R3 binds the
        attacker)."""
        if not obs.ego_is_attacker or opp_state is None:
            return []
        out = [("predicted", prediction)] if prediction is not None else []
        if self.config.lmpg_guard.check_constant_velocity_defender:
            out.append(("constant-velocity", constant_velocity_prediction(opp_state, self._times)))
        return out

    def _gap(self, states: np.ndarray, defender: np.ndarray) -> float:
        """The least distance (m) of ``states`` from ``defender`` over the guard's horizon."""
        return float(np.min(self._gaps(states, defender)))

    def _gaps(self, states: np.ndarray, defender: np.ndarray) -> np.ndarray:
        """The distances (m) of ``states`` from ``defender`` at the guard's stages (g,)."""
        g = self._guard_stages
        d = states[1:1 + g, 0:3] - defender[1:1 + g, 0:3]
        return np.sqrt(np.einsum("ki,ki->k", d, d))

    def _unsafe(self, obs: Observation, states: np.ndarray, defenders: list[tuple[str, np.ndarray]],
                attainable: Attainable | None = None, against: np.ndarray | None = None) -> str:
        """Why ``states`` (K + 1, 11) must not be flown, within the guard's horizon: '' if they may.
        ``defenders``: the defender's futures to keep clear of (:meth:`_defenders`; empty as the defender).
        With ``attainable`` (the projection's report where the actuation limits could not meet its rules, for
        the defender ``against``), each stage's thresholds are relaxed to what could be attained there."""
        g = self._guard_stages
        limit = self.rules.max_speed(obs.ego_is_attacker) - self.guard_margin
        limits = self._speed_limits(obs, limit)
        if attainable is not None:
            limits = np.maximum(limits, attainable.speed_mps + _ATTAINABLE_TOL)
        v = states[1:1 + g, 3:6]
        over = np.sqrt(np.einsum("ki,ki->k", v, v)) - limits
        k = int(np.argmax(over))
        if over[k] > 0:
            why = "its speed now, within R6's grace" if limits[k] > limit else "R6 less the guard's margin"
            if attainable is not None and limits[k] > limit:
                why = "what the actuation limits attain"
            return f"speed {over[k] + limits[k]:.2f} m/s at {self._times[k]:.2f} s over {limits[k]:.3f} ({why})"
        for which, defender in defenders:
            need = np.full(g, self.guard_distance)
            if attainable is not None and defender is against:
                need = np.minimum(need, attainable.gap_m - _ATTAINABLE_TOL)
            short = need - self._gaps(states, defender)
            k = int(np.argmax(short))
            if short[k] > 0:
                attained = ", or what the limits attain" if need[k] < self.guard_distance else ""
                return (f"{need[k] - short[k]:.2f} m from the {which} defender at {self._times[k]:.2f} s (R3 needs "
                        f"{need[k]:.2f} with the margin{attained})")
        if self._off_corridor(states[1:1 + g, 0:3], obs.players[obs.ego].progress):
            return f"further than {self.guard_corridor} m from the centre line"
        return ""

    def _speed_limits(self, obs: Observation, limit: float) -> np.ndarray:
        """The speed (m/s) the guard allows at each of its stages: ``limit``; with
        ``lmpg_guard.hold_speed_in_r6_grace``, for a new defender within R6's grace (``rules.speed_limit_grace_s``
        from its last plan as the attacker, which was before the referee's switch) its speed now, if higher, until
        ``lmpg_guard.r6_grace_margin_s`` before the grace ends. No plan meets the limit from the first stage on when
        the drone has just overtaken at the attacker's speed."""
        limits = np.full(self._guard_stages, limit)
        if (obs.ego_is_attacker or self._last_attacking_t is None
                or not self.config.lmpg_guard.hold_speed_in_r6_grace):
            return limits
        hold_until = (self._last_attacking_t + self.rules.speed_limit_grace_s
                      - self.config.lmpg_guard.r6_grace_margin_s)
        now = float(np.linalg.norm(obs.players[obs.ego].v))
        limits[obs.t + self._times[:self._guard_stages] < hold_until] = max(limit, now)
        return limits

    def _off_corridor(self, positions: np.ndarray, progress: float) -> bool:
        """Whether any of ``positions`` (n, 3) is further than the guard's corridor from the centre line (gates
        (R4) are 1.6 m wide, the track limit (R5) 2 m)."""
        if self.guard_corridor <= 0:
            return False
        points, _ = self._centre(positions, progress)
        return bool(np.any(np.linalg.norm(positions - points, axis=1) > self.guard_corridor))

    def _project_safely(self, obs: Observation, ego_state: np.ndarray, u_hat: np.ndarray, us: np.ndarray,
                        prediction: np.ndarray | None, defenders: list[tuple[str, np.ndarray]]) -> np.ndarray | None:
        """The network's reference projected onto the guard's rules (``SafetyProjection``), or None (no projection
        configured, or none that passes the guard). It projects to the speed and distance the MPC plans with
        (its margins, tighter than the guard's): the slack absorbs the linearisation's error."""
        if self._projection is None:
            return None
        attacker = obs.ego_is_attacker
        defender = prediction[:, 0:3] if attacker and prediction is not None else None
        cfg = self._repair_config
        speeds = self._speed_limits(obs, cfg.planned_speed(self.rules, attacker))
        return self._projection(ego_state, u_hat, us, speeds, defender, cfg.planned_collision_radius(self.rules),
                                lambda xs: not self._unsafe(obs, xs, defenders),
                                lambda p: self._centre(p, obs.players[obs.ego].progress),
                                self.config.lmpg_guard.projection_corridor_m,
                                lambda xs, attainable: not self._unsafe(obs, xs, defenders, attainable, prediction))

    def _centre(self, positions: np.ndarray, progress: float) -> tuple[np.ndarray, np.ndarray]:
        """The centre-line points nearest to ``positions`` (n, 3), in order from ``progress``, and their unit
        tangents."""
        rows = self.track.taylor_rows(self.track.project_chain(positions, progress))
        return rows[:, 1:4], rows[:, 4:7] / np.linalg.norm(rows[:, 4:7], axis=1, keepdims=True)

    def _guard(self, obs: Observation, ego_state: np.ndarray, us: np.ndarray, prediction: np.ndarray | None):
        """The SQP's answer to this step's problem (any status), from the policy's strategy ``us`` or, with
        ``lmpg_guard.repair_warm_start: previous``, from the plan flown so far shifted to now."""
        k = self.model.horizon
        if prediction is None:
            p_opp, v_theta_opp = np.tile([0.0, 0.0, 1.0e3], (k, 1)), 0.0
        else:
            p_opp, v_theta_opp = prediction[1:, 0:3], prediction[1:, 10]
        attacker = obs.ego_is_attacker
        if (self.config.lmpg_guard.repair_warm_start == "previous" and self.last is not None
                and obs.t < self.last.t_end):
            us = self.last.shifted_inputs(obs.t, k, ego_state)
        result = self._repair.solve(obs.t, ego_state, p_opp, attacker=attacker,
                                    collision=attacker and prediction is not None, v_theta_opp=v_theta_opp,
                                    us_guess=us, time_budget_s=self.config.lmpg_guard.repair_time_budget_s)
        return result

    def _fallback(self, obs: Observation, start: float, message: str) -> Plan:
        elapsed = time.perf_counter() - start
        if self.last is not None and obs.t < self.last.t_end:
            old = self.last
            return Plan(old.t0, old.dt, old.states, old.inputs, PlanStatus.FALLBACK, old.opponent, 0, elapsed,
                        old.cost, message, checked_s=old.checked_s)
        k = self.model.horizon
        x0 = initial_state(obs.players[obs.ego], self.track.tangent(obs.players[obs.ego].progress),
                           self.limits.v_theta_max)
        return Plan(obs.t, self.model.dt, np.tile(x0, (k + 1, 1)), np.zeros((k, NU)), PlanStatus.FAILED, None, 0,
                    elapsed, float("nan"), message)


def make_lmpg(ctx) -> LMPGPlanner:
    """Registry factory of ``lmpg``: the model trained for this race's track."""
    return LMPGPlanner(ctx.track, ctx.rules, ctx.config, model_path(f"lmpg_{ctx.track.name}"), "lmpg",
                       timed=ctx.timed)


def make_lmpg_gen(ctx) -> LMPGPlanner:
    """Registry factory of ``lmpg_gen``: the generalist, for tracks it never saw."""
    return LMPGPlanner(ctx.track, ctx.rules, ctx.config, model_path("lmpg_gen"), "lmpg_gen", timed=ctx.timed)
