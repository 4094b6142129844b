"""What a race leaves behind: ``result.json`` (atomic), the printed summary table, percentiles."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from groundstation.race import RaceOutcome


@contextlib.contextmanager
def atomic_path(path: Path | str) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path`` atomically, else is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_json_atomic(path: Path | str, data) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2) + "\n")


def percentiles_ms(samples_s: Sequence[float]) -> dict:
    """``{p50, p90, p99, max}`` in milliseconds (NaN for no samples)."""
    if len(samples_s) == 0:
        return {"p50": float("nan"), "p90": float("nan"), "p99": float("nan"), "max": float("nan")}
    ms = np.asarray(samples_s) * 1e3
    p50, p90, p99 = np.percentile(ms, [50, 90, 99])
    return {"p50": round(float(p50), 3), "p90": round(float(p90), 3), "p99": round(float(p99), 3),
            "max": round(float(ms.max()), 3)}


def result_dict(outcome: RaceOutcome) -> dict:
    """``result.json``: the referee's verdict plus what the race was and how the planners did."""
    setup = outcome.setup
    out = outcome.result.to_dict()
    out.update({
        "track": outcome.track.name,
        "track_file": outcome.track.source,
        "speed": outcome.rules.speed,
        "mode": setup.mode.kind,
        "delays_s": list(setup.mode.delays_s) if setup.mode.kind == "delay" else None,
        "compute_scale": setup.mode.compute_scale if setup.mode.kind == "async" else None,
        "seed": setup.seed,
        "swap": setup.swap,
        "laps_target": outcome.rules.laps,
        "attacker0": outcome.attacker0,
        "wall_time_s": round(outcome.wall_time_s, 3),
        "real_time_factor": round(outcome.real_time_factor, 3),
        "machine_load_1min": outcome.machine_load_1min,
        "players": [
            {
                "planner": log.planner,
                "solve_time_ms": percentiles_ms(log.solve_times_s),
                "cpu_time_ms": percentiles_ms(log.cpu_times_s),
                "plans": len(log.solve_times_s),
                "failures": log.failures,
                "statuses": dict(log.statuses),
                "failure_messages": dict(log.messages),
                "mean_iterations": round(float(np.mean(log.iterations)), 3) if log.iterations else None,
                "guarded": log.guarded,
                "projected": log.projected,
            }
            for log in outcome.players
        ],
    })
    return out


def summary_table(outcome: RaceOutcome) -> str:
    """Human-readable summary of a race."""
    res, setup = outcome.result, outcome.setup
    n = len(outcome.players)
    lines = []
    mode = setup.mode.kind
    if mode == "delay":
        mode += " (" + ", ".join(f"P{i} {d * 1e3:.0f} ms" for i, d in enumerate(setup.mode.delays_s[:n])) + ")"
    elif mode == "async" and setup.mode.compute_scale != 1.0:
        mode += f" (compute x{setup.mode.compute_scale:g})"
    lines.append(f"Race on {outcome.track.name} ({outcome.track.length:.1f} m), {outcome.rules.speed} speed, "
                 f"{mode} mode, seed {setup.seed}{', swapped' if setup.swap else ''}: {outcome.rules.laps} laps")
    head = (f"{'':8s} {'planner':10s} {'start':>8s} {'laps':>4s} {'defender s':>10s} {'best lap s':>10s} "
            f"{'solve ms p50 / p90 / p99 / max':>32s} {'plans':>6s} {'failed':>6s}")
    lines.append(head)
    lines.append("-" * len(head))
    for i, log in enumerate(outcome.players):
        role = "attacker" if i == outcome.attacker0 else "defender"
        laps = res.laps[i]
        best = f"{min(res.lap_times[i]):.2f}" if res.lap_times[i] else "-"
        tad = f"{res.time_as_defender[i]:.2f}" if n == 2 else "-"
        pct = percentiles_ms(log.solve_times_s)
        timing = f"{pct['p50']:.1f} / {pct['p90']:.1f} / {pct['p99']:.1f} / {pct['max']:.1f}"
        lines.append(f"player {i} {log.planner:10s} {role:>8s} {laps:4d} {tad:>10s} {best:>10s} {timing:>32s} "
                     f"{len(log.solve_times_s):6d} {log.failures:6d}")
    lines.append("")
    lines.append(verdict_sentence(outcome))
    for v in res.violations:
        lines.append(f"  violation: player {v.player} {v.rule} at t={v.t:.2f} s: {v.detail}")
    lines.append(f"Simulated {res.duration:.1f} s in {outcome.wall_time_s:.1f} s of wall time: "
                 f"real-time factor {outcome.real_time_factor:.1f}x")
    return "\n".join(lines)


def verdict_sentence(outcome: RaceOutcome) -> str:
    res = outcome.result
    names = [log.planner for log in outcome.players]
    if len(names) == 1:
        if res.reason == "completed":
            return f"Time trial completed: {res.laps[0]} laps, no violation."
        if res.reason == "violation":
            return f"Time trial failed: {res.violations[0].rule} violation."
        return f"Time trial ended after {res.laps[0]} laps without a violation (race time limit)."
    if res.winner is None:
        if res.reason == "both_violated":
            return "Draw: both players violated a rule."
        return "Draw: equal time as defender."
    w, loser = res.winner, 1 - res.winner
    if res.reason == "lead_time":
        why = (f"more time as defender ({res.time_as_defender[w]:.2f} s vs "
               f"{res.time_as_defender[loser]:.2f} s, R8)")
    else:
        why = f"player {loser} violated {res.rule} ({res.reason.removeprefix('opponent_').replace('_', ' ')})"
    return f"Winner: player {w} ({names[w]}) by {why}; {res.overtakes} overtakes."
