"""Whole races in the fast world: every MPC alone on every track at both speeds, an unseen track file,
head-to-head races from the command line in sync and async mode, determinism."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml

import configs
from groundstation.race import RaceSetup, run_race
from groundstation.referee import judge
from sim_hil.execution import ExecutionMode

TRACKS = configs.available("tracks")


@pytest.mark.slow
@pytest.mark.parametrize("speed", ["high", "low"])
@pytest.mark.parametrize("track", TRACKS)
@pytest.mark.parametrize("planner", ["mpc_cvel", "mpc_sopt"])
def test_each_mpc_alone_flies_five_clean_laps(planner, track, speed):
    out = run_race(RaceSetup((planner,), track, speed, ExecutionMode("sync"), seed=0))
    res = out.result
    assert res.violations == []
    assert res.laps == [5] and res.reason == "completed"
    assert len(res.lap_times[0]) == 5
    # An independent re-judging of the recorded states gives the same verdict.
    again = judge(out.track, out.rules, out.log.t, out.log.p, out.log.v, 0, [out.log.progress[0, 0]])
    assert again.laps == res.laps and again.violations == []
    # It races: faster than the defender's limit allows on average (it plans at the attacker's limit).
    mean_speed = out.track.length / np.mean(res.lap_times[0])
    assert mean_speed > out.rules.defender_max_speed_mps


UNSEEN = {
    "name": "unseen rounded triangle",
    "waypoints": [[3.2, -1.8, 1.2], [3.4, 0.2, 1.6], [1.0, 1.9, 2.4], [-1.5, 1.5, 2.6], [-3.3, -0.2, 1.8],
                  [-2.6, -1.9, 1.3], [0.2, -2.1, 1.0]],
    "gates": [{"s": 0.1, "width": 1.4, "height": 1.4}, {"s": 0.45, "width": 1.4, "height": 1.4},
              {"s": 0.8, "width": 1.4, "height": 1.4}],
    "track_limit": 1.8,
    "start": {"s": 0.0},
}


@pytest.mark.slow
@pytest.mark.parametrize("planner", ["mpc_cvel", "mpc_sopt"])
def test_mpc_on_a_track_file_it_has_not_seen(planner, tmp_path):
    path = tmp_path / "unseen.yaml"
    path.write_text(yaml.safe_dump(UNSEEN))
    for speed in ("high", "low"):
        res = run_race(RaceSetup((planner,), str(path), speed, ExecutionMode("sync"), seed=3)).result
        assert res.violations == [] and res.laps == [5]


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "groundstation.cli", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=900)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["sync", "async"])
def test_head_to_head_race_from_the_command_line(mode, tmp_path):
    out = tmp_path / mode
    proc = _cli("race", "--world", "fast", "--players", "mpc_sopt", "mpc_cvel", "--track", "lemniscate", "--speed",
                "high", "--mode", mode, "--seed", "1", "--out", str(out), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    result = json.loads((out / "result.json").read_text())
    assert result["winner"] in (0, 1, None)
    assert result["mode"] == mode and result["track"] == "lemniscate" and result["speed"] == "high"
    assert result["seed"] == 1
    assert [p["planner"] for p in result["players"]] == ["mpc_sopt", "mpc_cvel"]
    for p in result["players"]:
        assert set(p["solve_time_ms"]) == {"p50", "p90", "p99", "max"}
        assert p["failures"] >= 0
    assert len(result["time_as_defender"]) == 2 and len(result["laps"]) == 2
    # the race ran to its end: 5 laps, or a violation
    assert max(result["laps"]) == 5 or result["violations"]
    assert (out / "trajectories.png").stat().st_size > 10_000
    assert "Winner" in proc.stdout or "Draw" in proc.stdout
    # the verdict is reproducible from the recorded states alone
    from groundstation.race import RaceLog
    from planners.rules import load_rules
    from planners.track import load_track

    log = RaceLog.load(out / "trajectories.npz")
    again = judge(load_track("lemniscate"), load_rules("high"), log.t, log.p, log.v, result["attacker0"],
                  list(log.progress[0]))
    assert again.winner == result["winner"] and again.reason == result["reason"]
    assert again.time_as_defender == pytest.approx(result["time_as_defender"], abs=1e-3)


@pytest.mark.slow
def test_same_seed_same_race_and_swap_changes_it():
    setup = RaceSetup(("mpc_cvel", "mpc_cvel"), "train_oval", "high", ExecutionMode("delay", (0.05, 0.0)), seed=7,
                      laps=2, noise=1.0)
    a, b = run_race(setup), run_race(setup)
    np.testing.assert_array_equal(a.log.p, b.log.p)
    assert a.result.to_dict() == b.result.to_dict()
    c = run_race(RaceSetup(setup.players, setup.track, setup.speed, setup.mode, seed=7, swap=True, laps=2,
                           noise=1.0))
    assert c.attacker0 == 1
    np.testing.assert_allclose(c.log.p[0, 0], a.log.p[0, 1])


class _FailsAfter:
    """A real MPC that stops producing plans (FAILED) after its first few: a planner whose solver breaks."""

    def __init__(self, inner, good_steps: int):
        self.inner, self.good, self.name = inner, good_steps, "breaks"

    def reset(self):
        self.inner.reset()

    def plan(self, obs):
        from planners.plan import Plan, PlanStatus

        if self.good > 0:
            self.good -= 1
            return self.inner.plan(obs)
        x = self.inner.plan(obs)
        return Plan(obs.t, x.dt, x.states, x.inputs, PlanStatus.FAILED, None, 0, 0.0, float("nan"), "broken")


def test_a_player_left_without_a_valid_plan_loses_once_its_last_plan_runs_out():
    from planners.mpc import make_mpc_cvel
    from planners.registry import register

    register("breaks", lambda ctx: _FailsAfter(make_mpc_cvel(ctx), 10))
    out = run_race(RaceSetup(("mpc_cvel", "breaks"), "lemniscate", "high", ExecutionMode("sync"), seed=0, laps=1))
    res = out.result
    assert res.winner == 0 and res.reason == "opponent_no_valid_plan", res
    (violation,) = res.violations
    assert violation.player == 1 and violation.rule == "NP"
    # its 10th plan started at 0.45 s and lasts the horizon (2 s); the timeout of configs/world.yaml follows
    horizon = 20 * 0.1
    assert 0.45 + horizon <= violation.t <= 0.45 + horizon + 0.1 + 0.02
