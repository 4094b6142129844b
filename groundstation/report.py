"""``groundstation report DIR``: a Markdown report of a tournament folder — what was raced, win rates with their
95 % Wilson interval and binomial test, win reasons, overtakes, solve times, the plots, and (optionally) the
paper's claims next to what we measured.

Claims come from a YAML list (``--claims``), each ``{id, claim, players: [A, B], mode, speed, paper_win_rate}``
(``paper_win_rate`` the first player's win rate the paper reports, or null where it gives none); a claim is
matched to the races of that pair (either order), mode and speed.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import yaml

from groundstation.stats import WinRate
from groundstation.tournament import load_results, race_loads
from groundstation.tournament_plots import histogram_percentile, plot_all, solve_time_histograms


def _record(group: list[dict], first: str) -> WinRate:
    wins = losses = draws = 0
    for r in group:
        if r["winner"] is None:
            draws += 1
        elif r["task"]["players"][r["winner"]] == first:
            wins += 1
        else:
            losses += 1
    return WinRate(wins, losses, draws)


def _fmt(rec: WinRate) -> str:
    lo, hi = rec.interval
    return f"{rec.rate:.0%} [{lo:.0%}, {hi:.0%}] ({rec.wins}/{rec.n}, p = {rec.p_value:.3g})"


def claims_table(rows: list[dict], claims: list[dict]) -> list[str]:
    lines = ["| claim | paper | ours: win rate [95 % CI] (wins/races, binomial p vs 50 %) | agrees? |",
             "|---|---|---|---|"]
    for c in claims:
        a, b = c["players"]
        group = [r for r in rows if set(r["task"]["players"]) == {a, b} and r["task"]["mode"] == c["mode"]
                 and r["task"]["speed"] == c["speed"]]
        paper = c.get("paper_win_rate")
        paper_txt = "-" if paper is None else f"{a} {paper:.0%}"
        if not group:
            lines.append(f"| {c['id']}: {c['claim']} | {paper_txt} | not raced | - |")
            continue
        rec = _record(group, a)
        lo, hi = rec.interval
        if paper is None:
            verdict = "-"
        elif lo <= paper <= hi:
            verdict = "yes (paper's value inside our interval)"
        else:
            verdict = "no (paper's value outside our interval)"
        lines.append(f"| {c['id']}: {c['claim']} | {paper_txt} | {a}: {_fmt(rec)} | {verdict} |")
    return lines


def write_report(folder: Path | str, claims_file: Path | str | None = None, title: str | None = None) -> Path:
    from groundstation.outputs import atomic_path

    folder = Path(folder)
    rows = list(load_results(folder).values())
    if not rows:
        raise FileNotFoundError(f"{folder}: no races.jsonl with finished races")
    plots = plot_all(rows, folder)
    tasks = [r["task"] for r in rows]
    lines = [f"# {title or 'Tournament report'}: `{folder}`", "",
             f"{len(rows)} races; players {sorted({p for t in tasks for p in t['players']})}; tracks "
             f"{sorted({t['track'] for t in tasks})}; modes {sorted({t['mode'] for t in tasks})}; speeds "
             f"{sorted({t['speed'] for t in tasks})}; {max(t['start'] for t in tasks) + 1} starts per track, each "
             "raced twice with roles and positions swapped.", ""]
    configs_used = sorted({t.get("planner_config") or "configs/planner.yaml" for t in tasks})
    lines += [f"Planner settings: {', '.join(f'`{c}`' for c in configs_used)}.", ""]
    if claims_file:
        claims = yaml.safe_load(Path(claims_file).read_text()) or []
        lines += ["## The paper's claims and our figures", "", *claims_table(rows, claims), ""]
    lines += ["## Win rates", "", "| first | second | mode | speed | track | races | first's win rate [95 % CI] "
              "(wins/races, p) | draws | overtakes / race |", "|---|---|---|---|---|---|---|---|---|"]
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        t = r["task"]
        groups[(*t["players"], t["mode"], t["speed"], t["track"])].append(r)
        groups[(*t["players"], t["mode"], t["speed"], "all")].append(r)
    for key in sorted(groups):
        group = groups[key]
        rec = _record(group, key[0])
        overtakes = sum(r["overtakes"] for r in group) / len(group)
        lines.append(f"| {key[0]} | {key[1]} | {key[2]} | {key[3]} | {key[4]} | {len(group)} | {_fmt(rec)} | "
                     f"{rec.draws} | {overtakes:.2f} |")
    lines += ["", "## Why races were won", "", "| winner | loser | mode | speed | reason | races |",
              "|---|---|---|---|---|---|"]
    reasons: dict[tuple, int] = defaultdict(int)
    for r in rows:
        if r["winner"] is None:
            continue
        t = r["task"]
        winner, loser = t["players"][r["winner"]], t["players"][1 - r["winner"]]
        reasons[(winner, loser, t["mode"], t["speed"], r["reason"])] += 1
    for key, n in sorted(reasons.items()):
        lines.append(f"| {' | '.join(key)} | {n} |")
    lines += ["", "## Solve times (every plan of every race)", "",
              "| planner | mode | plans | p50 ms | p90 ms | p99 ms |", "|---|---|---|---|---|---|"]
    for (planner, mode), counts in sorted(solve_time_histograms(rows).items()):
        p = [histogram_percentile(counts, q) for q in (50, 90, 99)]
        lines.append(f"| {planner} | {mode} | {int(counts.sum())} | {p[0]:.2f} | {p[1]:.2f} | {p[2]:.2f} |")
    lines += ["", "(Percentiles from log-spaced histograms, 10 bins per decade: within ~12 %.)"]
    loads = race_loads(rows)
    if loads:
        p10, p50, p90 = np.percentile(loads, [10, 50, 90])
        lines.append(f"Machine load (1-minute average as each race ended) p10 / p50 / p90: {p10:.1f} / {p50:.1f} / "
                     f"{p90:.1f} (async results move with it).")
    lines += ["", "## Plots", ""]
    lines += [f"![{p.stem}]({p.name})" for p in plots]
    lines.append("")
    out = folder / "report.md"
    with atomic_path(out) as tmp:
        tmp.write_text("\n".join(lines))
    return out
