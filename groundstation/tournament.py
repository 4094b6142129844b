"""Tournaments (paper Sec. VI): every pair of planners races on every track from the same sampled starts, twice
per start with roles and positions swapped.

A tournament is a list of :class:`RaceTask` — each one race with its own seed, fully described by its fields —
run by a backend (a local process pool, or Dask distributed: a local cluster or one joined by address) and
streamed to ``DIR/races.jsonl``, one ``result.json``-shaped
line per race, each line written with one ``write`` of the whole line. Re-running with the same ``DIR`` skips the
races whose keys are already there, so a killed tournament resumes; a line cut short by a kill is dropped.
Races are independent and seeded (start draw and noise from the task's seed), so the results do not depend on
the backend, the number of workers or the order in which races finish (sync and delay modes; async mode
measures compute times and is as reproducible as the machine's timing).
"""

from __future__ import annotations

import itertools
import json
import os
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from groundstation.stats import WinRate

RACES_FILE = "races.jsonl"
RECORDINGS_DIR = "recordings"
TRACES_DIR = "traces"
#: Solve-time histogram bins, ms (log-spaced 0.01 ms .. 10 s): each race stores its counts, so that the
#: distribution over a whole tournament is their sum.
SOLVE_BINS_MS = np.logspace(-2, 4, 61)


@dataclass(frozen=True)
class RaceTask:
    """One race of a tournament. ``start`` indexes the sampled start; the two races of a start (``swap``)
    share its seed, hence the same start positions with roles exchanged (paper Sec. VI-A)."""

    players: tuple[str, str]
    track: str
    speed: str
    mode: str
    start: int
    swap: bool
    seed: int
    delays_s: tuple[float, float] = (0.0, 0.0)
    compute_scale: float = 1.0
    laps: int | None = None
    planner_config: str | None = None     # absolute path of a planner settings file; None: configs/planner.yaml

    @property
    def key(self) -> str:
        fields = asdict(self)
        if fields["planner_config"] is None:    # the keys of the tournaments run before the field existed
            del fields["planner_config"]
        return json.dumps(fields, sort_keys=True, separators=(",", ":"))

    def setup(self):
        from groundstation.race import RaceSetup
        from sim_hil.execution import ExecutionMode

        mode = ExecutionMode(self.mode, tuple(self.delays_s), self.compute_scale)
        return RaceSetup(tuple(self.players), self.track, self.speed, mode, seed=self.seed, swap=self.swap,
                         laps=self.laps, planner_config=self.planner_config)


def plan_tournament(players: Iterable[str], tracks: Iterable[str], speed: str = "high", mode: str = "sync",
                    starts: int = 20, seed: int = 0, laps: int | None = None,
                    delays: Iterable[tuple[float, float]] = ((0.0, 0.0),), compute_scale: float = 1.0,
                    planner_config: str | Path | None = None) -> list[RaceTask]:
    """Round robin over all pairs of ``players`` (in the given order), every track, ``starts`` starts, both role
    assignments, and each ``delays`` pair (the delay sweep; ignored outside delay mode); every planner with the
    settings of ``planner_config`` (a file; default configs/planner.yaml)."""
    players = list(players)
    if len(players) < 2:
        raise ValueError("a tournament needs at least two players")
    if len(set(players)) != len(players):
        raise ValueError(f"players must be distinct, got {players}")
    if starts < 1:
        raise ValueError("starts must be >= 1")
    delay_list = [tuple(float(x) for x in d) for d in delays] if mode == "delay" else [(0.0, 0.0)]
    config = str(Path(planner_config).resolve()) if planner_config is not None else None
    tasks = []
    for a, b in itertools.combinations(players, 2):
        for track in tracks:
            for delay in delay_list:
                for start in range(starts):
                    for swap in (False, True):
                        tasks.append(RaceTask((a, b), track, speed, mode, start, swap, seed + start, delay,
                                              compute_scale, laps, config))
    return tasks


# ----------------------------------------------------------------------------- one race
def run_task(task: RaceTask, trace_dir: str | None = None, record_dir: str | None = None) -> dict:
    """Run one race; its ``result.json`` dictionary with the task's key and fields (events reduced to counts),
    each player's solve-time histogram on ``SOLVE_BINS_MS``; with ``trace_dir`` also its sampled trajectories
    there (``<trace>.npz``, named in the row); with ``record_dir`` its MCAP recording there (``<trace>.mcap``)."""
    import hashlib

    from groundstation.outputs import result_dict
    from groundstation.race import run_race

    name = hashlib.sha1(task.key.encode()).hexdigest()[:16]
    recorder = None
    if record_dir is not None:
        from groundstation.recording.recorder import mcap_recorder

        recorder = mcap_recorder(Path(record_dir) / f"{name}.mcap")
    try:
        outcome = run_race(task.setup(), recorder=recorder)
    finally:
        if recorder is not None:
            recorder.close()
    out = result_dict(outcome)
    out["event_counts"] = dict(Counter(e["kind"] for e in out.pop("events")))
    for player, log in zip(out["players"], outcome.players, strict=True):
        counts, _ = np.histogram(np.asarray(log.solve_times_s) * 1e3, bins=SOLVE_BINS_MS)
        player["solve_time_histogram"] = counts.tolist()
    if record_dir is not None:
        out["recording"] = f"{RECORDINGS_DIR}/{name}.mcap"
    if trace_dir is not None:
        Path(trace_dir).mkdir(parents=True, exist_ok=True)
        outcome.log.save(Path(trace_dir) / f"{name}.npz")
        out["trace"] = f"{TRACES_DIR}/{name}.npz"
    out["task"] = asdict(task)
    out["key"] = task.key
    return out


def traced(task: RaceTask, per_track: int) -> bool:
    """Whether a race keeps its trajectories: the first ``per_track`` starts of each pair and track."""
    return task.start < per_track


# ----------------------------------------------------------------------------- the results file
def load_results(folder: Path) -> dict[str, dict]:
    """Finished races of a tournament folder by key; a last line cut short by a kill is ignored."""
    path = Path(folder) / RACES_FILE
    done: dict[str, dict] = {}
    if not path.exists():
        return done
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and "key" in row:
            done[row["key"]] = row
    return done


class ResultsFile:
    """Append-only ``races.jsonl``: each race is one ``write`` of its whole line, flushed to disk."""

    def __init__(self, folder: Path):
        self.path = Path(folder) / RACES_FILE
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._repair()

    def _repair(self) -> None:
        """Drop a trailing partial line (a kill mid-write) so that the next line starts cleanly."""
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            keep = data[: data.rfind(b"\n") + 1]
            from groundstation.outputs import atomic_path

            with atomic_path(self.path) as tmp:
                tmp.write_bytes(keep)

    def append(self, row: dict) -> None:
        line = (json.dumps(row, separators=(",", ":")) + "\n").encode()
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, line)
            os.fsync(fd)
        finally:
            os.close(fd)


# ----------------------------------------------------------------------------- backends
def _worker_init(parent_pid: int) -> None:
    from groundstation.processes import die_with_parent

    die_with_parent(parent_pid)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    import planners  # noqa: F401 - limits BLAS to one thread on import


def run_local(tasks: list[RaceTask], workers: int, on_result: Callable[[dict], None],
              trace_dirs: list[str | None] | None = None, record_dir: str | None = None) -> None:
    """Run ``tasks`` in ``workers`` processes (1: in this process), calling ``on_result`` as races finish."""
    trace_dirs = trace_dirs or [None] * len(tasks)
    if workers <= 1:
        for task, trace in zip(tasks, trace_dirs, strict=True):
            on_result(run_task(task, trace, record_dir))
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                             initializer=_worker_init, initargs=(os.getpid(),)) as pool:
        futures = [pool.submit(run_task, task, trace, record_dir)
                   for task, trace in zip(tasks, trace_dirs, strict=True)]
        for future in as_completed(futures):
            on_result(future.result())


def run_dask(tasks: list[RaceTask], workers: int, on_result: Callable[[dict], None], address: str | None = None,
             local_directory: Path | None = None, trace_dirs: list[str | None] | None = None,
             record_dir: str | None = None) -> None:
    """Run ``tasks`` on Dask distributed: a local cluster of ``workers`` single-threaded processes bound to
    127.0.0.1 (scheduler and workers; no dashboard; spill files under ``local_directory``), or the running
    scheduler at ``address`` (``tcp://host:port``), whose workers need this package installed.

    Chosen over Ray by measurement on this machine (2 cores, loaded): a local cluster starts in 2.4 s against
    Ray's 7.3 s, and dispatches a task in 4.3 ms against 44 ms; it binds where it is told and writes only where
    it is told.
    """
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    if address is None:
        cluster = LocalCluster(n_workers=max(1, workers), threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None, local_directory=str(local_directory) if local_directory
                               else None, silence_logs=40)
        client = Client(cluster)
    else:
        client = Client(address)
    try:
        futures = client.map(run_task, tasks, trace_dirs or [None] * len(tasks), [record_dir] * len(tasks),
                             pure=False)
        for future in as_completed(futures):
            on_result(future.result())
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


BACKENDS = ("local", "dask")


def run_tournament(tasks: list[RaceTask], folder: Path | str, workers: int = 1, progress: bool = True,
                   backend: str = "local", address: str | None = None, traces_per_track: int = 1,
                   record: bool = False) -> list[dict]:
    """Run the races of ``tasks`` not yet in ``folder`` on ``backend``; all results of these tasks (old and
    new). The first ``traces_per_track`` starts of each pair and track keep their trajectories (for the
    overlay plots) under ``folder/traces``; with ``record``, every race its MCAP file under
    ``folder/recordings``."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    folder = Path(folder)
    results = ResultsFile(folder)
    done = load_results(folder)
    todo = [t for t in tasks if t.key not in done]
    bar = None
    if progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc="races", unit="race", smoothing=0.1,
                   bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}, {rate_fmt}]")

    def on_result(row: dict) -> None:
        results.append(row)
        done[row["key"]] = row
        if bar is not None:
            bar.update(1)
            minutes = bar.format_dict["elapsed"] / 60.0
            bar.set_postfix_str(f"{bar.n / max(minutes, 1e-9):.1f} races/min")

    trace_dirs = [str(folder / TRACES_DIR) if traced(t, traces_per_track) else None for t in todo]
    record_dir = str(folder / RECORDINGS_DIR) if record else None
    try:
        if backend == "dask":
            run_dask(todo, workers, on_result, address, folder / ".dask", trace_dirs, record_dir)
        else:
            run_local(todo, workers, on_result, trace_dirs, record_dir)
    finally:
        if bar is not None:
            bar.close()
    return [done[t.key] for t in tasks if t.key in done]


# ----------------------------------------------------------------------------- summaries
def race_loads(rows: Iterable[dict]) -> list[float]:
    """The machine load each race recorded as it ended (rows recorded before the field have none)."""
    return [r["machine_load_1min"] for r in rows if r.get("machine_load_1min") is not None]


def pair_records(rows: Iterable[dict], by: tuple[str, ...] = ()) -> dict[tuple, dict]:
    """Per (planner A, planner B, *by fields of the task): A's :class:`WinRate`, win reasons per winner,
    overtakes per race, the planners' solve-time percentiles over all their plans' p50 values and the median of
    the races' machine load (None for races recorded before it was)."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for row in rows:
        task = row["task"]
        groups[(task["players"][0], task["players"][1], *[task[f] for f in by])].append(row)
    out = {}
    for key, group in sorted(groups.items()):
        wins = sum(1 for r in group if r["winner"] == 0)
        losses = sum(1 for r in group if r["winner"] == 1)
        draws = len(group) - wins - losses
        reasons: dict[str, Counter] = {key[0]: Counter(), key[1]: Counter()}
        for r in group:
            if r["winner"] is not None:
                reasons[key[r["winner"]]][r["reason"]] += 1
        solve = {}
        for i, name in enumerate(key[:2]):
            p50 = [r["players"][i]["solve_time_ms"]["p50"] for r in group]
            p99 = [r["players"][i]["solve_time_ms"]["p99"] for r in group]
            solve[name] = {"median_of_race_p50_ms": round(float(np.median(p50)), 3),
                           "median_of_race_p99_ms": round(float(np.median(p99)), 3),
                           "failures": int(sum(r["players"][i]["failures"] for r in group))}
        loads = race_loads(group)
        out[key] = {"record": WinRate(wins, losses, draws), "reasons": {k: dict(v) for k, v in reasons.items()},
                    "overtakes_per_race": round(float(np.mean([r["overtakes"] for r in group])), 3),
                    "solve_time": solve,
                    "median_load_1min": round(float(np.median(loads)), 2) if loads else None}
    return out


def summary_table(rows: list[dict], by: tuple[str, ...] = ()) -> str:
    records = pair_records(rows, by)
    wa = max([1] + [len(k[0]) for k in records])
    wb = max([1] + [len(k[1]) for k in records])
    wby = [max([len(f)] + [len(str(k[2 + j])) for k in records]) for j, f in enumerate(by)]
    head = f"{'A':>{wa}} {'B':>{wb}} " + "".join(f"{f:>{w}} " for f, w in zip(by, wby, strict=True))
    head += (f"{'races':>5} {'A wins':>6} {'rate':>5} {'95% CI':>14} {'p (50%)':>8} {'overtakes':>9}"
             "  A / B solve p50 ms  load")
    lines = [head, "-" * len(head)]
    for key, rec in records.items():
        r: WinRate = rec["record"]
        lo, hi = r.interval
        sa, sb = rec["solve_time"][key[0]], rec["solve_time"][key[1]]
        lines.append(f"{key[0]:>{wa}} {key[1]:>{wb}} "
                     + "".join(f"{v!s:>{w}} " for v, w in zip(key[2:], wby, strict=True))
                     + f"{r.n:>5} {r.wins:>6} {r.rate:>5.2f} [{lo:4.2f}, {hi:4.2f}] {r.p_value:>9.3g} "
                     f"{rec['overtakes_per_race']:>9.2f}  {sa['median_of_race_p50_ms']:.2f} / "
                     f"{sb['median_of_race_p50_ms']:.2f}"
                     + (f"  {rec['median_load_1min']:.1f}" if rec["median_load_1min"] is not None else "  -"))
    return "\n".join(lines)


def summary_dict(rows: list[dict], by: tuple[str, ...] = ()) -> list[dict]:
    out = []
    for key, rec in pair_records(rows, by).items():
        out.append({"a": key[0], "b": key[1], **dict(zip(by, key[2:], strict=True)),
                    **rec["record"].to_dict(), "reasons": rec["reasons"],
                    "overtakes_per_race": rec["overtakes_per_race"], "solve_time": rec["solve_time"],
                    "median_load_1min": rec["median_load_1min"]})
    return out
