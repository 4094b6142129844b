"""The HIL tests' precondition: a machine that runs the emulator in real time.

The emulator stands in for the physical world, which never falls behind. When this machine cannot give it the CPU
it needs (two cores shared with other work, slowed 1.5-3x for minutes at a time: seen on CI, 2026-12-22), it slips
its clock (``slips`` in its metrics: it fell more than ``max_catch_up_steps`` behind and skipped the lost time), its
poses reach the drones 30-100 ms late, and the onboards' safety rightly lands drones on stale estimates. A test that
fails then has measured the machine, not the code: ``rerun_if_the_emulator_slipped`` runs it again in a fresh
folder. So it does when the race's referee ended it because it fell behind the race (``referee_node``: "this
computer starved the groundstation"; the emulator kept time, the groundstation's threads did not get a core: seen
on CI at a race's start, 0.2 s in, 2026-12-22). A failure on a machine that kept real time, or one that was
starved on every attempt, fails as it is, with what was measured added to the failure.
"""

from __future__ import annotations

import functools
import json
import warnings
from pathlib import Path

ATTEMPTS = 3


def emulator_slips(folder: Path) -> str:
    """What the emulators whose metrics lie under ``folder`` say about real time ("" if none slipped)."""
    found = []
    for path in sorted(folder.rglob("emulator-metrics.json")):
        try:
            m = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if m.get("slips", 0) > 0:
            late = m.get("late_ticks", 0) / max(1, m.get("ticks", 1))
            found.append(f"{path.relative_to(folder)}: {m['slips']} clock slips, {late:.1%} of {m.get('ticks')} "
                         f"IMU ticks late, tick lateness p99 {m.get('tick_lateness_ms', {}).get('p99')} ms, pose "
                         f"publication delay p90 {m.get('pose_publish_delay_ms', {}).get('p90')} ms")
    return "; ".join(found)


_STARVED_REFEREE = "this computer starved the groundstation"   # groundstation.referee_node's verdict text


def referee_starved(folder: Path) -> str:
    """The races under ``folder`` (their ``result.json``) that their referee ended because it fell behind the
    race ("" if none)."""
    found = []
    for path in sorted(folder.rglob("result.json")):
        try:
            events = json.loads(path.read_text()).get("events", [])
        except (OSError, json.JSONDecodeError, AttributeError):
            continue
        for e in events:
            if e.get("kind") == "finish" and _STARVED_REFEREE in str(e.get("detail", "")):
                found.append(f"{path.relative_to(folder)}: at t = {e.get('t')} s {e['detail']}")
    return "; ".join(found)


def rerun_if_the_emulator_slipped(test):
    """Run ``test`` (which takes ``tmp_path``) up to ``ATTEMPTS`` times, each in a fresh subfolder, while it fails
    on a machine whose emulator slipped its clock or whose race's referee fell behind (``referee_starved``); each
    rerun is a pytest warning that says why."""

    @functools.wraps(test)
    def run(*args, tmp_path: Path, **kwargs):
        for attempt in range(1, ATTEMPTS + 1):
            folder = tmp_path / f"attempt-{attempt}"
            folder.mkdir()
            try:
                return test(*args, tmp_path=folder, **kwargs)
            except Exception as exc:
                slipped = emulator_slips(folder) or referee_starved(folder)
                if not slipped:
                    raise
                if attempt == ATTEMPTS:
                    exc.add_note(f"the machine did not keep real time on all {ATTEMPTS} attempts (the emulator "
                                 f"slipped its clock or the referee fell behind); the last: {slipped}")
                    raise
                warnings.warn(f"{test.__name__}: attempt {attempt} failed on a machine that did not keep real "
                              f"time ({slipped}); running it again. The failure: {str(exc)[:300]}", stacklevel=1)
        raise AssertionError("unreachable")

    return run
