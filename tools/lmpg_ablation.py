"""Ablations of the ``lmpg`` planner (docs/results.md, "What triggers the guard"): which part of it wins races.

Registers planner variants, then runs the ``groundstation`` command line given after ``--`` with them (a
tournament or a race). The variants exist only in this process, so a tournament runs with ``--workers 1``.

    python -m tools.lmpg_ablation -- tournament --players lmpg_cold_repair mpc_cvel --tracks lemniscate \\
        --mode async --starts 10 --seed 1000 --laps 2 --workers 1 --out runs/ablation/cold_repair

* ``lmpg_cold_repair``: the guard's SQP repair starts from zero inputs instead of the policy's strategy;
* ``lmpg_cvel_prediction``: the opponent predicted at constant velocity (as ``mpc_cvel`` does) instead of by
  the policy's opponent network;
* ``lmpg_mix``: the ego's network from ``--ego`` and the opponent network (the prediction) from ``--prediction``
  (checkpoint files; default the track's shipped model for both);
* ``mpc_sopt_margin`` / ``mpc_cvel_margin``: the MPCs planning ``--margin`` m/s under the role's speed limit
  (the guard's repair plans at the policy's training margin, ``configs/lmpg.yaml: speed_margin_mps``).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from planners import registry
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


def _checkpoint(path: str | None, ctx) -> Path:
    return Path(path) if path else model_path(f"lmpg_{ctx.track.name}")


def register_variants(ego: str | None = None, prediction: str | None = None, margin: float = 0.5) -> None:
    """Register the variants of the module docstring under their names."""

    def lmpg(cls, name):
        def make(ctx):
            return cls(ctx.track, ctx.rules, ctx.config, _checkpoint(None, ctx), name, timed=ctx.timed)
        return make

    def mix(ctx):
        planner = LMPGPlanner(ctx.track, ctx.rules, ctx.config, _checkpoint(ego, ctx), "lmpg_mix", timed=ctx.timed)
        other = LMPGPlanner(ctx.track, ctx.rules, ctx.config, _checkpoint(prediction, ctx), "lmpg_mix_prediction",
                            guard=False, timed=ctx.timed)
        planner._mlps[1], planner._project[1] = other._mlps[1], other._project[1]
        return planner

    def mpc(kind):
        def make(ctx):
            cfg = replace(ctx.config, margins=replace(ctx.config.margins, speed_mps=margin))
            return ContouringMPC(ctx.track, ctx.rules, cfg, kind, ctx.timed)
        return make

    registry.register("lmpg_cold_repair", lmpg(ColdRepairLMPG, "lmpg_cold_repair"))
    registry.register("lmpg_cvel_prediction", lmpg(CvelPredictionLMPG, "lmpg_cvel_prediction"))
    registry.register("lmpg_mix", mix)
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
    parser.add_argument("--ego", default=None, help="lmpg_mix: the ego network's checkpoint")
    parser.add_argument("--prediction", default=None, help="lmpg_mix: the opponent network's checkpoint")
    parser.add_argument("--margin", type=float, default=0.5, help="mpc_*_margin: speed margin, m/s (default 0.5)")
    args = parser.parse_args(argv[:cut])
    command = argv[cut + 1:]
    if "tournament" in command and "--workers" in command and command[command.index("--workers") + 1] != "1":
        print("lmpg_ablation: the variants exist in this process only: use --workers 1", file=sys.stderr)
        return 2
    register_variants(args.ego, args.prediction, args.margin)
    from groundstation.cli import main as groundstation

    return groundstation(command)


if __name__ == "__main__":
    sys.exit(main())
