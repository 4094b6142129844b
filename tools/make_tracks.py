"""Write the shipped track files (``configs/tracks/*.yaml``) from parametric curves, and report their geometry.

Each track is sampled at evenly spaced curve parameters into waypoints; the stack then builds its periodic
arc-length spline from those waypoints alone, as for any user's file. Sized for the paper's 8 x 5 x 6 m arena
(x in [-4, 4], y in [-2.5, 2.5], z in [0, 6]).

    python -m tools.make_tracks            # rewrite the files and print a table
    python -m tools.make_tracks --check    # only print the table of the files as they are
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import yaml

import configs
from planners.track import load_track


@dataclass(frozen=True)
class Design:
    name: str
    note: str
    curve: Callable[[np.ndarray], np.ndarray]
    n_waypoints: int
    gates: tuple[float, ...]
    start: float = 0.0
    gate_size: float = 1.6
    track_limit: float = 2.0


def _stack(*cols):
    return np.stack(np.broadcast_arrays(*cols), axis=-1)


def _bernoulli(t, a=3.4, b=4.4):
    """Lemniscate of Bernoulli, stretched in y for rounder lobes (min radius 1.17 m)."""
    d = 1.0 + np.sin(t) ** 2
    return a * np.cos(t) / d, b * np.sin(t) * np.cos(t) / d


DESIGNS = (
    # Paper tracks (Fig. 3): lemniscate, Lissajous, 3-D lemniscate, trefoil.
    Design("lemniscate", "figure eight (lemniscate of Bernoulli), flat at 1.5 m; crosses itself at the origin",
           lambda t: _stack(*_bernoulli(t + 2.5), 1.5),
           28, (0.0, 0.22, 0.5, 0.72)),
    Design("lissajous", "Lissajous curve 1:2 (x = A sin t, y = B sin 2t), flat at 1.6 m; sharper lobes than the "
           "lemniscate; crosses itself at the origin",
           lambda t: _stack(3.5 * np.sin(t + 1.0), 1.55 * np.sin(2 * (t + 1.0)), 1.6),
           36, (0.0, 0.25, 0.5, 0.75)),
    Design("lemniscate3d", "figure eight whose branches pass 1.6 m above each other at the crossing",
           lambda t: _stack(*_bernoulli(t + 2.5), 2.2 + 0.8 * np.sin(t + 2.5)),
           28, (0.0, 0.22, 0.5, 0.72)),
    Design("trefoil", "trefoil knot: three lobes, altitude 1.4-3.0 m, the lobes pass over each other",
           lambda t: _stack(1.35 * (np.sin(t) + 2 * np.sin(2 * t)), 0.85 * (np.cos(t) - 2 * np.cos(2 * t)) + 0.55,
                            2.2 + 0.8 * np.sin(3 * t)),
           36, (0.0, 1 / 6, 1 / 3, 0.5, 2 / 3, 5 / 6)),
    # Training tracks for the generalist policy: shapes none of the paper tracks has.
    Design("train_oval", "convex ellipse, flat at 1.5 m, no crossing",
           lambda t: _stack(3.4 * np.cos(t - 1.2), 2.1 * np.sin(t - 1.2), 1.5),
           14, (0.0, 0.25, 0.5, 0.75)),
    Design("train_peanut", "peanut: two concave waists force S-bends; flat at 1.8 m",
           lambda t: _stack(2.6 * (1 + 0.3 * np.cos(2 * t)) * np.cos(t), 2.4 * (1 + 0.3 * np.cos(2 * t)) * np.sin(t),
                            1.8),
           20, (0.0, 0.3, 0.55, 0.8)),
    Design("train_hill", "ellipse with two climbs and two dives: altitude 0.9-3.3 m",
           lambda t: _stack(3.4 * np.cos(t), 2.0 * np.sin(t), 2.1 + 1.2 * np.sin(2 * t + 0.3)),
           20, (0.0, 0.2, 0.45, 0.7)),
    Design("train_slalom", "oval whose upper straight is a slalom of bends; flat at 1.4 m",
           lambda t: _stack(3.4 * np.cos(t), 1.6 * np.sin(t) + 0.25 * np.sin(5 * t) * ((1 + np.sin(t)) / 2) ** 3,
                            1.4),
           32, (0.0, 0.25, 0.5, 0.75)),
)


def write(design: Design) -> None:
    t = np.linspace(0.0, 2 * np.pi, design.n_waypoints, endpoint=False)
    pts = np.round(design.curve(t), 3)
    data = {
        "name": design.name,
        "waypoints": [[float(v) for v in p] for p in pts],
        "gates": [{"s": round(float(s), 4), "width": design.gate_size, "height": design.gate_size}
                  for s in design.gates],
        "track_limit": design.track_limit,
        "start": {"s": design.start},
    }
    path = configs.CONFIG_DIR / "tracks" / f"{design.name}.yaml"
    header = f"# {design.note}\n# Written by tools/make_tracks.py; edit the design there and re-run it.\n"
    path.write_text(header + yaml.safe_dump(data, sort_keys=False, default_flow_style=None))


def report(names) -> None:
    print(f"{'track':14s} {'length m':>9s} {'gates':>5s} {'min radius m':>12s} {'x range':>14s} "
          f"{'y range':>14s} {'z range':>12s}")
    for name in names:
        track = load_track(name)
        s = np.linspace(0.0, track.length, 4000, endpoint=False)
        _, d1, d2, _ = track.derivatives(s)
        kappa = np.linalg.norm(np.cross(d1, d2), axis=1) / np.linalg.norm(d1, axis=1) ** 3
        p = track.position(s)
        rng = [f"[{p[:, i].min():5.2f},{p[:, i].max():5.2f}]" for i in range(3)]
        print(f"{name:14s} {track.length:9.2f} {len(track.gates):5d} {1.0 / kappa.max():12.2f} "
              f"{rng[0]:>14s} {rng[1]:>14s} {rng[2]:>12s}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only report the shipped files")
    args = parser.parse_args()
    if not args.check:
        for design in DESIGNS:
            write(design)
    report([d.name for d in DESIGNS])


if __name__ == "__main__":
    main()
