"""The paper's simulation experiments (Sec. VI) as tournaments, and the tables of ``docs/results.md``.

Each experiment is one or more ``groundstation tournament`` runs into ``runs/experiments/<id>/<part>``; a
re-run resumes them. ``--starts`` and ``--laps`` scale them down (the paper: 20 starts per track, 3 tracks, 5
laps = 120 races per comparison). After the races, each folder gets its ``report.md`` and plots, and a summary
of every comparison is printed as Markdown (what ``docs/results.md`` quotes).

    python -m tools.experiments --list
    python -m tools.experiments C1 C3 --starts 5 --laps 2 --workers 2
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

TRACKS = ("lemniscate", "lissajous", "trefoil")


@dataclass(frozen=True)
class Part:
    name: str
    players: tuple[str, ...]
    mode: str
    speed: str
    tracks: tuple[str, ...] = TRACKS
    extra: tuple[str, ...] = ()


@dataclass(frozen=True)
class Experiment:
    id: str
    title: str
    parts: tuple[Part, ...] = field(default_factory=tuple)


DELAYS = ("0,0", "0.05,0", "0.1,0", "0.2,0", "0.3,0")
EXPERIMENTS = (
    Experiment("C1", "sync: MPG vs MPC (cvel), both speeds", (
        Part("high", ("mpg", "mpc_cvel"), "sync", "high"), Part("low", ("mpg", "mpc_cvel"), "sync", "low"))),
    Experiment("C2", "artificial delay of MPG's plans vs MPC (cvel), high speed", (
        Part("high", ("mpg", "mpc_cvel"), "delay", "high", ("lemniscate",), ("--delays", *DELAYS)),)),
    Experiment("C3", "async: MPG vs MPC (cvel), both speeds", (
        Part("high", ("mpg", "mpc_cvel"), "async", "high"), Part("low", ("mpg", "mpc_cvel"), "async", "low"))),
    Experiment("C4", "LMPG vs MPC (cvel), MPG, MPC (sopt), high speed, sync and async", (
        Part("sync", ("lmpg", "mpc_cvel", "mpg", "mpc_sopt"), "sync", "high"),
        Part("async", ("lmpg", "mpc_cvel", "mpg", "mpc_sopt"), "async", "high"))),
    Experiment("C6", "LMPG-GEN vs MPC (sopt) zero-shot, high speed, sync and async", (
        Part("sync", ("lmpg_gen", "mpc_sopt"), "sync", "high", (*TRACKS, "lemniscate3d")),
        Part("async", ("lmpg_gen", "mpc_sopt"), "async", "high", (*TRACKS, "lemniscate3d")))),
    Experiment("C8", "async MPG vs MPC (cvel) at high speed against compute scale", tuple(
        Part(f"scale{s}", ("mpg", "mpc_cvel"), "async", "high", ("lemniscate",), ("--compute-scale", s))
        for s in ("0.25", "0.5", "1", "2", "4"))),
)


def run(exp: Experiment, root: Path, starts: int, laps: int, workers: int, seed: int) -> list[Path]:
    folders = []
    for part in exp.parts:
        out = root / exp.id / part.name
        cmd = [sys.executable, "-m", "groundstation.cli", "tournament", "--players", *part.players, "--tracks",
               *part.tracks, "--mode", part.mode, "--speed", part.speed, "--starts", str(starts), "--laps",
               str(laps), "--seed", str(seed), "--workers", str(workers), "--out", str(out), *part.extra]
        print("$", " ".join(cmd[2:]), file=sys.stderr, flush=True)
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        subprocess.run([sys.executable, "-m", "groundstation.cli", "report", str(out), "--claims",
                        str(Path(__file__).resolve().parents[1] / "docs" / "claims.yaml"),
                        "--title", f"{exp.id} {exp.title} ({part.name})"], check=True, stdout=subprocess.DEVNULL)
        folders.append(out)
    return folders


def summary(exp: Experiment, folders: list[Path]) -> str:
    from groundstation.report import _fmt, _record
    from groundstation.tournament import load_results

    lines = [f"### {exp.id}: {exp.title}", "", "| part | first | second | races | first's win rate [95 % CI] "
             "(wins/races, p vs 50 %) | overtakes / race |", "|---|---|---|---|---|---|"]
    for part, folder in zip(exp.parts, folders, strict=True):
        rows = list(load_results(folder).values())
        groups: dict[tuple, list[dict]] = {}
        for r in rows:
            key = tuple(r["task"]["players"])
            if r["task"]["mode"] == "delay":
                key += (f"delays {r['task']['delays_s']}",)
            groups.setdefault(key, []).append(r)
        for key, group in sorted(groups.items()):
            rec = _record(group, key[0])
            label = part.name + (f", {key[2]}" if len(key) > 2 else "")
            lines.append(f"| {label} | {key[0]} | {key[1]} | {len(group)} | {_fmt(rec)} | "
                         f"{sum(r['overtakes'] for r in group) / len(group):.1f} |")
    lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("ids", nargs="*", help="experiments to run (default: all)")
    parser.add_argument("--list", action="store_true")
    parser.add_argument("--starts", type=int, default=20)
    parser.add_argument("--laps", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--root", default="runs/experiments")
    args = parser.parse_args(argv)
    chosen = [e for e in EXPERIMENTS if not args.ids or e.id in args.ids]
    if args.list:
        for e in EXPERIMENTS:
            print(f"{e.id}: {e.title}: " + "; ".join(f"{p.name} {p.players} {p.mode} {p.speed} {p.tracks} "
                                                     f"{' '.join(p.extra)}" for p in e.parts))
        return 0
    for exp in chosen:
        folders = run(exp, Path(args.root), args.starts, args.laps, args.workers, args.seed)
        print(summary(exp, folders), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
