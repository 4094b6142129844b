"""Plots of a tournament folder (paper Figs. 3, 4, 5): win-rate bars split by reason, win rate against artificial
delay, solve-time distributions, trajectory overlays. PNG files written atomically into the folder."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from groundstation.stats import WinRate
from groundstation.tournament import SOLVE_BINS_MS

REASON_STYLE = {  # colour shade and hatch per win reason; collision wins hatched as in paper Fig. 5
    "lead_time": ("", 1.0),
    "opponent_collision": ("///", 0.75),
    "opponent_track_limit": ("..", 0.55),
    "opponent_speed_limit": ("xx", 0.45),
    "opponent_gate": ("\\\\", 0.35),
    "opponent_no_valid_plan": ("oo", 0.25),
}
COLOURS = ("#2070ba", "#c13037")


def _save(fig, path: Path) -> Path:
    from groundstation.outputs import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)
    return path


def _group_key(row: dict) -> tuple:
    t = row["task"]
    return (t["players"][0], t["players"][1], t["mode"], t["speed"])


def plot_win_rates(rows: list[dict], path: Path) -> Path | None:
    """One bar per (pair, mode, speed): A's wins by reason from the left, B's from the right, draws between."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        groups[_group_key(r)].append(r)
    if not groups:
        return None
    keys = sorted(groups)
    fig, ax = plt.subplots(figsize=(9.5, 0.7 * len(keys) + 1.6))
    for y, key in enumerate(keys):
        group = groups[key]
        n = len(group)
        left = 0.0
        for side in (0, 1):
            counts = defaultdict(int)
            for r in group:
                if r["winner"] == side:
                    counts[r["reason"]] += 1
            order = [k for k in REASON_STYLE if k in counts] + sorted(k for k in counts if k not in REASON_STYLE)
            if side == 1:
                draws = n - sum(1 for r in group if r["winner"] is not None)
                if draws:
                    ax.barh(y, draws / n, left=left, color="0.8", edgecolor="white")
                    left += draws / n
                order = order[::-1]
            for reason in order:
                hatch, alpha = REASON_STYLE.get(reason, ("++", 0.3))
                width = counts[reason] / n
                ax.barh(y, width, left=left, color=COLOURS[side], alpha=alpha, hatch=hatch, edgecolor="white")
                left += width
        record = WinRate(sum(r["winner"] == 0 for r in group), sum(r["winner"] == 1 for r in group),
                         sum(r["winner"] is None for r in group))
        lo, hi = record.interval
        ax.errorbar(record.rate, y, xerr=[[record.rate - lo], [hi - record.rate]], fmt="k|", capsize=4, lw=1)
        ax.text(1.01, y, f"{record.rate:.0%} (n={n})", va="center", fontsize=9)
    ax.axvline(0.5, color="k", lw=0.6, ls=":")
    ax.set_yticks(range(len(keys)), [f"{a} vs {b}\n{mode}, {speed}" for a, b, mode, speed in keys], fontsize=9)
    ax.set_xlim(0, 1)
    ax.set_xlabel("share of races won (blue: first planner, red: second; whisker: 95 % Wilson interval of the first)")
    handles = [plt.Rectangle((0, 0), 1, 1, facecolor="0.5", alpha=a, hatch=h, edgecolor="white")
               for h, a in REASON_STYLE.values()]
    ax.legend(handles, [k.replace("opponent_", "opponent ").replace("_", " ") for k in REASON_STYLE],
              loc="upper center", bbox_to_anchor=(0.5, -0.18), ncol=5, fontsize=8, frameon=False)
    ax.set_title("Win rates by reason (paper Fig. 5 a-h)")
    return _save(fig, path)


def plot_delay_sweep(rows: list[dict], path: Path) -> Path | None:
    """The first planner's win rate against its artificial delay (paper Fig. 3), one line per pair and speed."""
    delayed = [r for r in rows if r["task"]["mode"] == "delay"]
    if not delayed:
        return None
    lines: dict[tuple, dict[float, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for r in delayed:
        t = r["task"]
        lines[(t["players"][0], t["players"][1], t["speed"], t["delays_s"][1])][t["delays_s"][0]].append(r)
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for (a, b, speed, d_b), by_delay in sorted(lines.items()):
        xs = sorted(by_delay)
        rates, lo, hi = [], [], []
        for x in xs:
            g = by_delay[x]
            rec = WinRate(sum(r["winner"] == 0 for r in g), sum(r["winner"] == 1 for r in g),
                          sum(r["winner"] is None for r in g))
            rates.append(rec.rate)
            lo.append(rec.rate - rec.interval[0])
            hi.append(rec.interval[1] - rec.rate)
        ax.errorbar(np.array(xs) * 1e3, rates, yerr=[lo, hi], marker="o", capsize=3,
                    label=f"{a} vs {b} ({speed}; {b} delayed {d_b * 1e3:.0f} ms)")
    ax.axhline(0.5, color="k", lw=0.6, ls=":")
    ax.set_xlabel("artificial delay of the first planner's plans, ms")
    ax.set_ylabel("win rate of the first planner")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    ax.set_title("Win rate against artificial delay (paper Fig. 3)")
    return _save(fig, path)


def solve_time_histograms(rows: list[dict]) -> dict[tuple[str, str], np.ndarray]:
    """Summed solve-time histogram counts per (planner, mode)."""
    out: dict[tuple[str, str], np.ndarray] = {}
    for r in rows:
        for player in r["players"]:
            counts = player.get("solve_time_histogram")
            if counts is None:
                continue
            key = (player["planner"], r["task"]["mode"])
            out[key] = out.get(key, 0) + np.asarray(counts)
    return out


def histogram_percentile(counts: np.ndarray, q: float) -> float:
    """The ``q``-th percentile (0-100) of a histogram on ``SOLVE_BINS_MS``, interpolated in log space."""
    total = counts.sum()
    if total == 0:
        return float("nan")
    cum = np.cumsum(counts) / total
    i = int(np.searchsorted(cum, q / 100.0))
    i = min(i, len(counts) - 1)
    below = cum[i - 1] if i > 0 else 0.0
    frac = (q / 100.0 - below) / max(cum[i] - below, 1e-12)
    lo, hi = np.log10(SOLVE_BINS_MS[i]), np.log10(SOLVE_BINS_MS[i + 1])
    return float(10 ** (lo + np.clip(frac, 0.0, 1.0) * (hi - lo)))


def plot_solve_times(rows: list[dict], path: Path) -> Path | None:
    """Distribution of every plan's solve time per planner and mode (paper Fig. 5 j), log scale."""
    hists = solve_time_histograms(rows)
    if not hists:
        return None
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    centres = np.sqrt(SOLVE_BINS_MS[:-1] * SOLVE_BINS_MS[1:])
    used = np.nonzero(sum(hists.values()))[0]
    ax.set_xlim(SOLVE_BINS_MS[max(used[0] - 1, 0)], SOLVE_BINS_MS[min(used[-1] + 2, len(SOLVE_BINS_MS) - 1)])
    for (planner, mode), counts in sorted(hists.items()):
        share = counts / max(counts.sum(), 1)
        med = histogram_percentile(counts, 50)
        ax.step(centres, share, where="mid", label=f"{planner} ({mode}): median {med:.2f} ms")
    ax.set_xscale("log")
    ax.set_xlabel("solve time per plan, ms")
    ax.set_ylabel("share of plans")
    ax.legend(fontsize=8)
    ax.set_title("Solve-time distributions (paper Fig. 5 j)")
    return _save(fig, path)


def plot_overlays(rows: list[dict], folder: Path, per_track: int = 2) -> list[Path]:
    """Trajectory plots of the traced races (paper Fig. 4), ``per_track`` per pair and track."""
    from groundstation.plots import plot_trajectories
    from groundstation.race import RaceLog
    from groundstation.referee import RaceResult
    from planners.track import load_track

    out = []
    seen: dict[tuple, int] = defaultdict(int)
    for r in sorted(rows, key=lambda r: r["key"]):
        if "trace" not in r or not (folder / r["trace"]).exists():
            continue
        t = r["task"]
        key = (tuple(t["players"]), t["track"], t["mode"], t["speed"])
        if seen[key] >= per_track:
            continue
        seen[key] += 1
        log = RaceLog.load(folder / r["trace"])
        result = RaceResult(r["winner"], r["reason"], r["time_as_defender"], r["laps"], [], r["duration"],
                            r["lap_times"], r["overtakes"], r.get("rule"))
        name = f"overlay_{t['track']}_{t['players'][0]}_vs_{t['players'][1]}_{t['mode']}_{seen[key]}.png"
        title = (f"{t['players'][0]} vs {t['players'][1]} on {t['track']} ({t['mode']}, {t['speed']}), start "
                 f"{t['start']}{' swapped' if t['swap'] else ''}: winner "
                 f"{t['players'][r['winner']] if r['winner'] is not None else 'none'} ({r['reason']})")
        plot_trajectories(load_track(r["track_file"]), log.t, log.p, result, list(t["players"]), folder / name,
                          title)
        out.append(folder / name)
    return out


def plot_all(rows: list[dict], folder: Path) -> list[Path]:
    folder = Path(folder)
    made = [plot_win_rates(rows, folder / "win_rates.png"), plot_delay_sweep(rows, folder / "delay_sweep.png"),
            plot_solve_times(rows, folder / "solve_times.png")]
    return [p for p in made if p is not None] + plot_overlays(rows, folder)
