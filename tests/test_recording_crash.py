"""A race killed with SIGKILL mid-race leaves a recording that replay reads and judges up to its last chunk, and
what it holds is exactly what the race saw (checked against the same seeded race run again)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from groundstation.race import RaceSetup, run_race
from groundstation.recording.reader import race_data, read_mcap
from groundstation.recording.replay import rejudge
from sim_hil.execution import ExecutionMode

ROOT = Path(__file__).resolve().parents[1]
PLAYERS = ("mpc_cvel", "mpc_sopt")


class _Enough(Exception):
    pass


def _states_until(t_end: float, seed: int, laps: int) -> tuple[np.ndarray, np.ndarray]:
    """Times and positions of the same race, run again in this process up to ``t_end``."""
    ts, ps = [], []

    def on_tick(t, referee, world, events):
        if t > t_end + 1e-9:
            raise _Enough
        ts.append(t)
        ps.append(world.positions.copy())

    try:
        run_race(RaceSetup(PLAYERS, "lemniscate", "high", ExecutionMode("sync"), seed=seed, laps=laps),
                 on_tick=on_tick)
    except _Enough:
        pass
    return np.array(ts), np.array(ps)


def test_sigkilled_race_leaves_a_readable_judgeable_recording(tmp_path):
    out = tmp_path / "race"
    path = out / "race.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "groundstation.cli", "race", "--world", "fast", "--players",
                             *PLAYERS, "--laps", "3", "--seed", "4", "--out", str(out), "--quiet"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if path.exists() and read_mcap(path).chunks >= 3:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the race ended before it could be killed: " + proc.stderr.read().decode()
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert not (out / "result.json").exists()
    rec = read_mcap(path)
    assert not rec.complete and rec.chunks >= 3
    race = race_data(rec)
    assert race.result is None and len(race.t) > 50
    # What the file holds is what the race saw: the same seeded race gives the same states to the last sample.
    t, p = _states_until(float(race.t[-1]), 4, 3)
    assert len(t) == len(race.t) and np.max(np.abs(t - race.t)) <= 1e-9
    assert np.array_equal(p, race.p)
    report = rejudge(race)
    assert report.agrees and not report.complete, report.differences
    info = subprocess.run([sys.executable, "-m", "groundstation.cli", "replay", "--info", str(path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert info.returncode == 0 and "INCOMPLETE" in info.stdout and "none recorded" in info.stdout
    judge = subprocess.run([sys.executable, "-m", "groundstation.cli", "replay", "--judge", str(path)], cwd=ROOT,
                           capture_output=True, text=True, timeout=60)
    assert judge.returncode == 0, judge.stdout + judge.stderr
    assert f"re-judged {len(race.t)} samples" in judge.stdout and "agrees with the recorded events" in judge.stdout
