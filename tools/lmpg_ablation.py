"""Ablations of the ``lmpg`` planner (docs/results.md, "What triggers the guard"): which part of it wins races.

Registers planner variants, then runs the ``groundstation`` command line given after ``--`` with them (a
tournament or a race). The variants exist only in this process, so a tournament runs with ``--workers 1``.

    python -m tools.lmpg_ablation -- tournament --players lmpg_cold_repair mpc_cvel --tracks lemniscate \\
        --mode async --starts 10 --seed 1000 --laps 2 --workers 1 --out runs/ablation/cold_repair

* ``lmpg_cold_repair``: the guard's SQP repair starts from zero inputs instead of the policy's strategy;
* ``lmpg_cvel_prediction``: the opponent predicted at constant velocity (as ``mpc_cvel`` does) instead of at
  constant acceleration (``lmpg_guard.prediction``'s default);
* ``lmpg_network_prediction``: the opponent predicted by the policy's opponent network
  (``lmpg_guard.prediction: network``, the default until 2026-12-18);
* ``lmpg_mix``: the ego's network from ``--ego`` and the opponent network (the prediction, as
  ``lmpg_network_prediction``) from ``--prediction`` (checkpoint files; default the track's shipped model for
  both);
* ``mpc_sopt_margin`` / ``mpc_cvel_margin``: the MPCs planning ``--margin`` m/s under the role's speed limit
  (the guard's repair plans at the policy's training margin, ``configs/lmpg.yaml: speed_margin_mps``);
* ``lmpg_sopt_prediction``: the ``--ego`` checkpoint (default the shipped model) predicting the opponent as
  ``mpc_sopt`` does (the opponent's own contouring problem, solved by the SQP);
* ``lmpg_wide_prediction``: the ``--ego`` checkpoint (default the shipped model) with its opponent network's
  prediction of a defender pushed away from the centre line, by ``--widen`` m at the horizon's end (linearly
  from 0 at its start): what the prediction matters for is the attacker's repair (its collision term).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from planners import registry
from planners.dynamics import THETA
from planners.lmpg.planner import LMPGPlanner, model_path
from planners.mpc import ContouringMPC, constant_velocity_prediction


class ColdRepairLMPG(LMPGPlanner):
    """The guard's repair from zero inputs (an SQP cold start), not from the policy's strategy."""

    def _guard(self, obs, ego_state, us, prediction):
        return super()._guard(obs, ego_state, np.zeros_like(us), prediction)


class CvelPredictionLMPG(LMPGPlanner):
    """The opponent moves on at its current velocity, instead of as the opponent network plays it."""

    def predict(self, opp, ego, opp_attacks, opp_rows=None):
        return constant_velocity_prediction(opp, self.model.dt * np.arange(1, self.model.horizon + 1))


class WidePredictionLMPG(LMPGPlanner):
    """The opponent network's prediction of a defender, each predicted position moved away from the centre-line
    point at its progress, by ``widen`` m times the stage's share of the horizon."""

    widen = 0.0

    def predict(self, opp, ego, opp_attacks, opp_rows=None):
        xs = super().predict(opp, ego, opp_attacks, opp_rows)
        if xs is None or opp_attacks or self.widen == 0.0:
            return xs
        xs = xs.copy()
        k = xs.shape[0] - 1
        for i in range(1, k + 1):
            off = xs[i, 0:3] - self.track.position(float(xs[i, THETA]))
            dist = float(np.linalg.norm(off))
            if dist > 1e-3:   # on the centre line: no side to push it to
                xs[i, 0:3] += (self.widen * i / k / dist) * off
        return xs


class SoptPredictionLMPG(LMPGPlanner):
    """The opponent predicted as ``mpc_sopt`` predicts it (``ContouringMPC.predict``: its own contouring problem,
    no collision term, its role's speed limit, solved by the SQP), not by the opponent network."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._sopt = ContouringMPC(self.track, self.rules, self.config, "sopt", kwargs.get("timed", True))
        self._obs = None

    def reset(self) -> None:
        super().reset()
        self._sopt.reset()

    def plan(self, obs):
        self._obs = obs
        return super().plan(obs)

    def predict(self, opp, ego, opp_attacks, opp_rows=None):
        if self._obs is None or self._obs.opponent is None:
            return super().predict(opp, ego, opp_attacks, opp_rows)
        return self._sopt.predict(self._obs, self._obs.opponent)


def network_prediction(config):
    """``config`` with the guard predicting the opponent by its network (``lmpg_guard.prediction: network``)."""
    return replace(config, lmpg_guard=replace(config.lmpg_guard, prediction="network"))


def _checkpoint(path: str | None, ctx) -> Path:
    return Path(path) if path else model_path(f"lmpg_{ctx.track.name}")


def register_variants(ego: str | None = None, prediction: str | None = None, margin: float = 0.5,
                      widen: float = 0.2) -> None:
    """Register the variants of the module docstring under their names."""

    def lmpg(cls, name):
        def make(ctx):
            return cls(ctx.track, ctx.rules, ctx.config, _checkpoint(None, ctx), name, timed=ctx.timed)
        return make

    def mix(ctx):
        config = network_prediction(ctx.config)
        planner = LMPGPlanner(ctx.track, ctx.rules, config, _checkpoint(ego, ctx), "lmpg_mix", timed=ctx.timed)
        other = LMPGPlanner(ctx.track, ctx.rules, config, _checkpoint(prediction, ctx), "lmpg_mix_prediction",
                            guard=False, timed=ctx.timed)
        planner._mlps[1], planner._project[1] = other._mlps[1], other._project[1]
        return planner

    def mpc(kind):
        def make(ctx):
            cfg = replace(ctx.config, margins=replace(ctx.config.margins, speed_mps=margin))
            return ContouringMPC(ctx.track, ctx.rules, cfg, kind, ctx.timed)
        return make

    def wide(ctx):
        planner = WidePredictionLMPG(ctx.track, ctx.rules, network_prediction(ctx.config), _checkpoint(ego, ctx),
                                     "lmpg_wide_prediction", timed=ctx.timed)
        planner.widen = widen
        return planner

    def sopt(ctx):
        return SoptPredictionLMPG(ctx.track, ctx.rules, ctx.config, _checkpoint(ego, ctx), "lmpg_sopt_prediction",
                                  timed=ctx.timed)

    registry.register("lmpg_sopt_prediction", sopt)
    registry.register("lmpg_wide_prediction", wide)
    registry.register("lmpg_cold_repair", lmpg(ColdRepairLMPG, "lmpg_cold_repair"))
    registry.register("lmpg_cvel_prediction", lmpg(CvelPredictionLMPG, "lmpg_cvel_prediction"))
    registry.register("lmpg_mix", mix)
    registry.register("lmpg_network_prediction", lambda ctx: LMPGPlanner(
        ctx.track, ctx.rules, network_prediction(ctx.config), _checkpoint(None, ctx), "lmpg_network_prediction",
        timed=ctx.timed))
    registry.register("mpc_sopt_margin", mpc("sopt"))
    registry.register("mpc_cvel_margin", mpc("cvel"))


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv:
        print("lmpg_ablation: give the groundstation command after --, e.g. -- tournament --players "
              "lmpg_cold_repair mpc_cvel ... --workers 1", file=sys.stderr)
        return 2
    cut = argv.index("--")
    parser = argparse.ArgumentParser(prog="lmpg_ablation", description=__doc__.split("\n\n")[0])
    parser.add_argument("--ego", default=None,
                        help="lmpg_mix, lmpg_wide_prediction, lmpg_sopt_prediction: the ego network's checkpoint")
    parser.add_argument("--prediction", default=None, help="lmpg_mix: the opponent network's checkpoint")
    parser.add_argument("--margin", type=float, default=0.5, help="mpc_*_margin: speed margin, m/s (default 0.5)")
    parser.add_argument("--widen", type=float, default=0.2,
                        help="lmpg_wide_prediction: the defender's push at the horizon's end, m (default 0.2)")
    args = parser.parse_args(argv[:cut])
    command = argv[cut + 1:]
    if "tournament" in command and "--workers" in command and command[command.index("--workers") + 1] != "1":
        print("lmpg_ablation: the variants exist in this process only: use --workers 1", file=sys.stderr)
        return 2
    register_variants(args.ego, args.prediction, args.margin, args.widen)
    from groundstation.cli import main as groundstation

    return groundstation(command)


if __name__ == "__main__":
    sys.exit(main())
