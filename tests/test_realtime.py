"""The HIL tests' rerun on a machine that did not keep real time (tests/realtime.py): scripted emulator metrics."""

from __future__ import annotations

import json

import pytest

from tests.realtime import ATTEMPTS, emulator_slips, referee_starved, rerun_if_the_emulator_slipped


def _metrics(folder, slips: int) -> None:
    (folder / "race").mkdir()
    (folder / "race" / "emulator-metrics.json").write_text(json.dumps(
        {"ticks": 1000, "slips": slips, "late_ticks": 120, "tick_lateness_ms": {"p99": 40.0},
         "pose_publish_delay_ms": {"p90": 28.0}}))


def test_a_failure_where_the_emulator_slipped_is_run_again_in_a_fresh_folder(tmp_path):
    seen = []

    @rerun_if_the_emulator_slipped
    def flaky(tmp_path):
        seen.append(tmp_path)
        _metrics(tmp_path, slips=26 if len(seen) == 1 else 0)
        assert len(seen) == 2, "timed out waiting for every drone to hover"

    with pytest.warns(UserWarning, match="did not keep real time.*26 clock slips.*12.0% of 1000"):
        flaky(tmp_path=tmp_path)
    assert [p.name for p in seen] == ["attempt-1", "attempt-2"]


def test_a_failure_on_a_machine_that_kept_real_time_is_not_run_again(tmp_path):
    seen = []

    @rerun_if_the_emulator_slipped
    def broken(tmp_path):
        seen.append(tmp_path)
        _metrics(tmp_path, slips=0)
        raise AssertionError("the referee gave no verdict")

    with pytest.raises(AssertionError, match="no verdict"):
        broken(tmp_path=tmp_path)
    assert len(seen) == 1 and emulator_slips(seen[0]) == ""


def test_a_machine_that_slips_on_every_attempt_fails_with_what_the_emulator_measured(tmp_path):
    seen = []

    @rerun_if_the_emulator_slipped
    def starved(tmp_path):
        seen.append(tmp_path)
        _metrics(tmp_path, slips=3)
        raise AssertionError("timed out")

    with pytest.warns(UserWarning), pytest.raises(AssertionError) as info:
        starved(tmp_path=tmp_path)
    assert len(seen) == ATTEMPTS
    assert any(f"on all {ATTEMPTS} attempts" in note and "3 clock slips" in note for note in info.value.__notes__)


def _result(folder, detail: str) -> None:
    (folder / "race").mkdir(exist_ok=True)
    (folder / "race" / "result.json").write_text(json.dumps(
        {"reason": "lead_time", "events": [{"t": 0.21, "kind": "finish", "player": None, "detail": detail}]}))


def test_a_failure_where_the_referee_fell_behind_is_run_again_and_another_verdict_is_not(tmp_path):
    """The referee node's own verdict that it fell behind (the groundstation starved) counts as a machine that did
    not keep real time, even with the emulator on time; a race that ended for any other reason does not."""
    seen = []

    @rerun_if_the_emulator_slipped
    def flaky(tmp_path):
        seen.append(tmp_path)
        _metrics(tmp_path, slips=0)
        _result(tmp_path, "the referee fell 1.25 s behind the race (this computer starved the groundstation)"
                if len(seen) == 1 else "R8")
        assert len(seen) == 2, "no violation: the race ended by lead time"

    with pytest.warns(UserWarning, match="did not keep real time.*referee fell 1.25 s behind"):
        flaky(tmp_path=tmp_path)
    assert [p.name for p in seen] == ["attempt-1", "attempt-2"]

    other = tmp_path / "other"
    other.mkdir()
    _result(other, "player 1 completed 5 laps")
    assert referee_starved(other) == ""
