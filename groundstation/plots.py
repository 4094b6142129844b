"""Race plots: ``trajectories.png`` — top view and side view of both paths, gates, overtakes marked."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from groundstation.referee import RaceResult
from planners.track import Track

PLAYER_COLOURS = ("#c13037", "#2070ba")  # the paper's MPC red and MPG blue


def plot_trajectories(track: Track, t: np.ndarray, p: np.ndarray, result: RaceResult, names: list[str],
                      path: Path | str, title: str = "") -> None:
    """Top view (x-y) and side view (x-z) of the centre line, the track limits, gates and each player's path."""
    from groundstation.outputs import atomic_path

    fig, (top, side) = plt.subplots(1, 2, figsize=(14, 5.2), gridspec_kw={"width_ratios": [1.35, 1]})
    s = np.linspace(0.0, track.length, 800)
    centre = track.position(s)
    tangent = track.tangent(s)
    normal = np.cross(np.array([0.0, 0.0, 1.0]), tangent)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-9)
    for view, (i, j) in ((top, (0, 1)), (side, (0, 2))):
        view.plot(centre[:, i], centre[:, j], color="0.6", lw=1, ls="--", label="centre line")
    for sign in (-1, 1):
        edge = centre + sign * track.track_limit * normal
        top.plot(edge[:, 0], edge[:, 1], color="0.85", lw=0.8)
    for gate in track.gates:
        for view, axes in ((top, (0, 1)), (side, (0, 2))):
            axis = gate.width_axis if view is top else gate.height_axis
            extent = gate.width if view is top else gate.height
            a = gate.center - 0.5 * extent * axis
            b = gate.center + 0.5 * extent * axis
            view.plot([a[axes[0]], b[axes[0]]], [a[axes[1]], b[axes[1]]], color="k", lw=3, solid_capstyle="butt")
        top.annotate(f"G{gate.index}", gate.center[:2], textcoords="offset points", xytext=(6, 6), fontsize=8)
    start = track.position(track.start_s)
    top.plot(*start[:2], marker="|", ms=18, mew=3, color="green", label="start line")
    for k, name in enumerate(names):
        colour = PLAYER_COLOURS[k % 2]
        label = f"player {k}: {name}"
        top.plot(p[:, k, 0], p[:, k, 1], color=colour, lw=1.2, label=label)
        side.plot(p[:, k, 0], p[:, k, 2], color=colour, lw=1.2)
        top.plot(*p[0, k, :2], marker="o", color=colour, ms=6)
    marked = False
    for ev in result.events:
        if ev.kind == "overtake" and ev.player is not None:
            idx = min(int(np.searchsorted(t, ev.t)), len(t) - 1)
            q = p[idx, ev.player]
            top.plot(q[0], q[1], marker="*", ms=13, color=PLAYER_COLOURS[ev.player % 2], mec="k",
                     label=None if marked else "overtake")
            side.plot(q[0], q[2], marker="*", ms=11, color=PLAYER_COLOURS[ev.player % 2], mec="k")
            marked = True
        if ev.kind == "violation" and ev.player is not None:
            idx = min(int(np.searchsorted(t, ev.t)), len(t) - 1)
            q = p[idx, ev.player]
            top.plot(q[0], q[1], marker="X", ms=12, color="orange", mec="k", label="violation")
    top.set_aspect("equal")
    side.set_aspect("equal")
    top.set_xlabel("x [m]")
    top.set_ylabel("y [m]")
    side.set_xlabel("x [m]")
    side.set_ylabel("z [m]")
    top.set_title("top view")
    side.set_title("side view")
    top.legend(loc="upper left", fontsize=8, bbox_to_anchor=(1.0, 1.0))
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def plot_timing(names: list[str], t: list[np.ndarray], solve_ms: list[np.ndarray], cpu_ms: list[np.ndarray],
                path: Path | str, title: str = "") -> None:
    """``timing.png``: each player's planning wall time (and thread CPU time) over race time, and their
    distributions. ``t`` (s) and the times (ms) per player, one entry per planning step."""
    from groundstation.outputs import atomic_path

    fig, (over_time, hist) = plt.subplots(1, 2, figsize=(14, 4.6), gridspec_kw={"width_ratios": [1.6, 1]})
    top = max([1.0] + [float(np.max(s)) for s in solve_ms if len(s)])
    bins = np.linspace(0.0, top, 50)
    for k, name in enumerate(names):
        colour = PLAYER_COLOURS[k % 2]
        over_time.plot(t[k], solve_ms[k], color=colour, lw=0.8, label=f"player {k}: {name} (wall)")
        over_time.plot(t[k], cpu_ms[k], color=colour, lw=0.6, ls=":", label=f"player {k}: {name} (CPU)")
        if len(solve_ms[k]):
            hist.hist(solve_ms[k], bins=bins, color=colour, alpha=0.5, label=f"player {k}: {name}")
    over_time.set_xlabel("race time [s]")
    over_time.set_ylabel("planning time [ms]")
    over_time.set_title("planning time per step")
    over_time.legend(loc="upper right", fontsize=8)
    hist.set_xlabel("planning wall time [ms]")
    hist.set_ylabel("steps")
    hist.set_title("distribution")
    hist.legend(loc="upper right", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
