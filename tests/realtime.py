"""The HIL tests' precondition: a machine that runs the emulator in real time.

The emulator stands in for the physical world, which never falls behind. When this machine cannot give it the CPU
it needs (two cores shared with other work, slowed 1.5-3x for minutes at a time: seen on CI, 2026-12-22), it slips
its clock (``slips`` in its metrics: it fell more than ``max_catch_up_steps`` behind and skipped the lost time), its
poses reach the drones 30-100 ms late, and the onboards' safety rightly lands drones on stale estimates. A test that
fails then has measured the machine, not the code: ``rerun_if_the_emulator_slipped`` runs it again in a fresh
folder. A failure on a machine that kept real time, or one that slipped on every attempt, fails as it is, with what
the emulator measured added to the failure.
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


def rerun_if_the_emulator_slipped(test):
    """Run ``test`` (which takes ``tmp_path``) up to ``ATTEMPTS`` times, each in a fresh subfolder, while it fails
    on a machine whose emulator slipped its clock; each rerun is a pytest warning that says why."""

    @functools.wraps(test)
    def run(*args, tmp_path: Path, **kwargs):
        for attempt in range(1, ATTEMPTS + 1):
            folder = tmp_path / f"attempt-{attempt}"
            folder.mkdir()
            try:
                return test(*args, tmp_path=folder, **kwargs)
            except Exception as exc:
                slipped = emulator_slips(folder)
                if not slipped:
                    raise
                if attempt == ATTEMPTS:
                    exc.add_note(f"the emulator slipped its clock on all {ATTEMPTS} attempts (this machine did not "
                                 f"run it in real time); the last: {slipped}")
                    raise
                warnings.warn(f"{test.__name__}: attempt {attempt} failed on a machine that did not keep real "
                              f"time ({slipped}); running it again. The failure: {str(exc)[:300]}", stacklevel=1)
        raise AssertionError("unreachable")

    return run
