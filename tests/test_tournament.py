"""Tournaments: the plan of races, resuming a killed run, the Dask backend against the local one, statistics."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from groundstation.stats import WinRate, binomial_p_value, wilson_interval
from groundstation.tournament import (
    RACES_FILE,
    ResultsFile,
    load_results,
    pair_records,
    plan_tournament,
    run_tournament,
    summary_dict,
)

PLAYERS = ("mpc_cvel", "mpc_sopt")
TIMING = ("wall_time_s", "real_time_factor", "players", "machine_load_1min")  # measured: differ run to run


def _tasks():
    return plan_tournament(PLAYERS, ["lemniscate"], "high", "sync", starts=2, seed=5, laps=1)


def _comparable(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in TIMING}


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("local")
    rows = run_tournament(_tasks(), folder, workers=1, progress=False)
    return folder, rows


def test_the_plan_races_every_pair_from_every_start_both_ways():
    tasks = plan_tournament(["a", "b", "c"], ["t1", "t2"], starts=3, seed=10)
    assert len(tasks) == 3 * 2 * 3 * 2
    assert len({t.key for t in tasks}) == len(tasks)
    pair = [t for t in tasks if t.players == ("a", "b") and t.track == "t1" and t.start == 1]
    assert [t.swap for t in pair] == [False, True] and {t.seed for t in pair} == {11}  # same draw, roles swapped
    with pytest.raises(ValueError):
        plan_tournament(["a"], ["t1"])


def test_a_killed_tournament_resumes_to_the_same_results(local_run, tmp_path):
    _, rows = local_run
    cmd = [sys.executable, "-m", "groundstation.cli", "tournament", "--players", *PLAYERS, "--tracks", "lemniscate",
           "--starts", "2", "--seed", "5", "--laps", "1", "--workers", "1", "--quiet", "--out", str(tmp_path)]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 240
        path = tmp_path / RACES_FILE
        while time.monotonic() < deadline and proc.poll() is None:
            if path.exists() and path.read_text().count("\n") >= 1:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the tournament finished before it could be killed"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    first = load_results(tmp_path)
    assert 1 <= len(first) < 4
    with open(tmp_path / RACES_FILE, "ab") as fh:  # a line cut short by the kill
        fh.write(b'{"key": "half a li')
    resumed = run_tournament(_tasks(), tmp_path, workers=1, progress=False)
    assert sorted(json.dumps(_comparable(r), sort_keys=True) for r in resumed) == \
        sorted(json.dumps(_comparable(r), sort_keys=True) for r in rows)
    lines = (tmp_path / RACES_FILE).read_text().splitlines()
    assert len(lines) == 4 and all(json.loads(line) for line in lines)  # the partial line is gone


def _children(pid: int) -> list[int]:
    """PIDs of the live (not zombie) processes whose parent is ``pid`` (Linux /proc)."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                state, ppid = entry.joinpath("stat").read_text().rsplit(")", 1)[1].split()[:2]
            except (OSError, ValueError):
                continue
            if int(ppid) == pid and state != "Z":
                out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_tournament_killed_with_sigkill_leaves_no_workers_behind(tmp_path):
    """Its process pool's workers get SIGTERM from the kernel when it dies (they used to run on, orphaned)."""
    cmd = [sys.executable, "-m", "groundstation.cli", "tournament", "--players", *PLAYERS, "--tracks", "lemniscate",
           "--starts", "2", "--seed", "5", "--laps", "1", "--workers", "2", "--quiet", "--out", str(tmp_path)]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None and len(workers) < 2:
            workers = [c for c in _children(proc.pid)
                       if "spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes().decode(errors="replace")]
            time.sleep(0.05)
        assert len(workers) == 2 and proc.poll() is None, "the pool's two workers did not start"
        time.sleep(1.0)  # past their initializer
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.05)
    left = [w for w in workers if _alive(w)]
    for w in left:  # the test stops what it started, whatever the verdict
        os.kill(w, signal.SIGKILL)
    assert not left, f"workers {left} outlived their tournament"


def test_the_dask_backend_gives_the_local_results_and_listens_on_loopback_only(local_run, tmp_path):
    pytest.importorskip("distributed")
    import psutil

    _, rows = local_run
    listening: set[str] = set()
    me = psutil.Process()

    def sample(_row=None):
        for proc in [me, *me.children(recursive=True)]:
            try:
                for conn in proc.net_connections(kind="inet"):
                    if conn.status == psutil.CONN_LISTEN:
                        listening.add(conn.laddr.ip)
            except psutil.Error:
                pass

    from groundstation import tournament

    original = tournament.ResultsFile.append

    def append_and_sample(self, row):
        sample()
        original(self, row)

    tournament.ResultsFile.append = append_and_sample
    try:
        distributed_rows = run_tournament(_tasks(), tmp_path, workers=2, progress=False, backend="dask")
    finally:
        tournament.ResultsFile.append = original
    assert sorted(json.dumps(_comparable(r), sort_keys=True) for r in distributed_rows) == \
        sorted(json.dumps(_comparable(r), sort_keys=True) for r in rows)
    assert listening and listening <= {"127.0.0.1"}, listening
    assert (tmp_path / ".dask").is_dir()  # its files stay under the tournament folder


def test_wilson_interval_and_binomial_test_against_hand_computed_values():
    # 7 of 10, z = 1.959964: centre (0.7 + z^2/20) / (1 + z^2/10), half z sqrt(0.021 + z^2/400) / (1 + z^2/10)
    z = 1.959963984540054
    centre = (0.7 + z * z / 20) / (1 + z * z / 10)
    half = z * math.sqrt(0.7 * 0.3 / 10 + z * z / 400) / (1 + z * z / 10)
    lo, hi = wilson_interval(7, 10)
    assert lo == pytest.approx(centre - half, abs=1e-12) and hi == pytest.approx(centre + half, abs=1e-12)
    assert (round(lo, 4), round(hi, 4)) == (0.3968, 0.8922)
    assert binomial_p_value(9, 10) == pytest.approx(2 * 11 / 1024)   # P(X >= 9) + P(X <= 1)
    assert binomial_p_value(5, 10) == pytest.approx(1.0)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    r = WinRate(3, 1, 2)
    assert r.n == 6 and r.rate == pytest.approx(4 / 6) and r.p_value == pytest.approx(binomial_p_value(3, 4))


def test_pair_records_count_wins_reasons_and_overtakes():
    def row(winner, reason, overtakes, track="t"):
        player = {"solve_time_ms": {"p50": 1.0, "p99": 2.0}, "failures": 0}
        return {"task": {"players": ["a", "b"], "track": track}, "winner": winner, "reason": reason,
                "overtakes": overtakes, "players": [player, player]}

    rows = [row(0, "lead_time", 2), row(0, "opponent_collision", 4), row(1, "lead_time", 0), row(None, "draw", 1)]
    rec = pair_records(rows)[("a", "b")]
    assert rec["median_load_1min"] is None                  # rows recorded before the field
    for r, load in zip(rows, (0.5, 2.0, 3.0, 7.5), strict=True):
        r["machine_load_1min"] = load
    assert pair_records(rows)[("a", "b")]["median_load_1min"] == pytest.approx(2.5)
    assert (rec["record"].wins, rec["record"].losses, rec["record"].draws) == (2, 1, 1)
    assert rec["reasons"] == {"a": {"lead_time": 1, "opponent_collision": 1}, "b": {"lead_time": 1}}
    assert rec["overtakes_per_race"] == pytest.approx(7 / 4)


def test_results_file_appends_whole_lines(tmp_path):
    results = ResultsFile(tmp_path)
    results.append({"key": "a", "x": 1})
    results.append({"key": "b", "x": 2})
    assert set(load_results(tmp_path)) == {"a", "b"}


def test_a_planner_config_file_reaches_every_race(local_run, tmp_path):
    """``--planner-config``: every race plans with that file (here both MPCs 1 m/s under the speed limits instead
    of 0.25, so each race's lap takes longer than the same race's with the default file) and the tasks' keys name
    it; without it the keys have the fields they had before the option (old folders resume); a bad file fails
    before any race, naming the file and the field, exit code 2."""
    import yaml

    from configs import CONFIG_DIR

    _, rows = local_run
    default = {r["key"]: r for r in rows}
    assert all("planner_config" not in json.loads(k) for k in default)
    slow = yaml.safe_load((CONFIG_DIR / "planner.yaml").read_text())
    slow["margins"]["speed_mps"] = 1.0
    path = tmp_path / "slow.yaml"
    path.write_text(yaml.safe_dump(slow))
    tasks = plan_tournament(PLAYERS, ["lemniscate"], "high", "sync", starts=2, seed=5, laps=1, planner_config=path)
    assert all(json.loads(t.key)["planner_config"] == str(path.resolve()) for t in tasks)
    slow_rows = run_tournament(tasks, tmp_path / "slow", workers=1, progress=False)
    for task, row in zip(_tasks(), slow_rows, strict=True):
        assert row["duration"] > default[task.key]["duration"], (row["duration"], default[task.key]["duration"])
    slow["margins"]["speed_mps"] = -1.0
    path.write_text(yaml.safe_dump(slow))
    proc = subprocess.run([sys.executable, "-m", "groundstation.cli", "tournament", "--players", *PLAYERS,
                           "--starts", "1", "--laps", "1", "--planner-config", str(path), "--out",
                           str(tmp_path / "bad")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and str(path) in proc.stderr and "speed_mps" in proc.stderr, proc.stderr
    assert not (tmp_path / "bad" / RACES_FILE).exists()
    from groundstation.report import write_report

    assert f"Planner settings: `{path.resolve()}`." in write_report(tmp_path / "slow").read_text()


def test_every_race_records_the_machine_load(local_run):
    _, rows = local_run
    assert rows and all(isinstance(r["machine_load_1min"], float) and r["machine_load_1min"] >= 0 for r in rows)
    assert summary_dict(rows)[0]["median_load_1min"] == pytest.approx(
        float(np.median([r["machine_load_1min"] for r in rows])), abs=0.006)


def test_the_report_has_its_tables_and_plots(local_run, tmp_path):
    import shutil

    from groundstation.report import write_report

    folder, rows = local_run
    copy = tmp_path / "t"
    shutil.copytree(folder, copy)
    claims = tmp_path / "claims.yaml"
    claims.write_text("- {id: X1, claim: sopt beats cvel, players: [mpc_sopt, mpc_cvel], mode: sync, speed: high, "
                      "paper_win_rate: 0.5}\n")
    report = write_report(copy, claims).read_text()
    wins = sum(1 for r in rows if r["winner"] == 0)
    assert f"({wins}/4," in report and "| mpc_cvel | mpc_sopt | sync | high | all | 4 |" in report
    assert "Planner settings: `configs/planner.yaml`." in report
    assert "X1: sopt beats cvel" in report
    median_load = float(np.median([r["machine_load_1min"] for r in rows]))
    assert "p10 / p50 / p90: " in report and f" / {median_load:.1f} / " in report
    for name in ("win_rates.png", "solve_times.png"):
        assert (copy / name).stat().st_size > 10_000 and f"]({name})" in report
    assert list(copy.glob("overlay_lemniscate_*.png"))  # start 0 keeps its trajectories
