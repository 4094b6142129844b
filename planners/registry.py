"""Planner registry: names -> factories, so that new planners plug in without touching the race.

A factory takes a :class:`PlannerContext` and returns an object with the ``Planner`` interface
(``planners.plan``). Built-in planners are imported lazily, on first use, so that e.g. torch is only
imported when a learned planner is asked for.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass

from planners.plan import Planner
from planners.planner_config import PlannerConfig
from planners.rules import Rules
from planners.track import Track


@dataclass(frozen=True)
class PlannerContext:
    """What every planner is built from.

    ``timed=False`` switches planners' wall-clock budgets off (iteration limits still bound them): in the
    ``sync`` and ``delay`` execution modes the clock stops while planners compute (paper Sec. VI), and a budget
    that a loaded machine hits at a different iteration would make the same seed give a different race.
    """

    track: Track
    rules: Rules
    config: PlannerConfig
    timed: bool = True


Factory = Callable[[PlannerContext], Planner]

#: Built-in planners: name -> "module:function" of its factory.
_BUILTIN = {
    "mpc_cvel": "planners.mpc:make_mpc_cvel",
    "mpc_sopt": "planners.mpc:make_mpc_sopt",
    "mpc_cacc": "planners.mpc:make_mpc_cacc",
    "mpg": "planners.mpg:make_mpg",
    "lmpg": "planners.lmpg.planner:make_lmpg",
    "lmpg_gen": "planners.lmpg.planner:make_lmpg_gen",
}
_REGISTERED: dict[str, Factory] = {}


def register(name: str, factory: Factory) -> None:
    """Add a planner under ``name`` (an existing name is replaced)."""
    _REGISTERED[name] = factory


def planner_names() -> list[str]:
    return sorted(set(_BUILTIN) | set(_REGISTERED))


def is_planner_name(name: str) -> bool:
    """A known planner, or ``lmpg@PATH`` / ``lmpg_gen@PATH`` (checked when built)."""
    base, sep, _ = name.partition("@")
    return name in planner_names() or (bool(sep) and base in ("lmpg", "lmpg_gen"))


def make_planner(name: str, ctx: PlannerContext) -> Planner:
    """Build the planner ``name``; ``KeyError`` with the list of known names if there is none.

    ``lmpg@PATH`` is LMPG with the checkpoint at PATH instead of the shipped model (any training checkpoint).
    """
    base, sep, path = name.partition("@")
    if sep and base in ("lmpg", "lmpg_gen"):
        from pathlib import Path

        from planners.lmpg.planner import LMPGPlanner

        if not Path(path).is_file():
            raise KeyError(f"planner {name!r}: no checkpoint at {path}")
        return LMPGPlanner(ctx.track, ctx.rules, ctx.config, Path(path), name, timed=ctx.timed)
    if name in _REGISTERED:
        return _REGISTERED[name](ctx)
    if name in _BUILTIN:
        module, func = _BUILTIN[name].split(":")
        return getattr(importlib.import_module(module), func)(ctx)
    raise KeyError(f"unknown planner {name!r}; known planners: {', '.join(planner_names())}")


def checkpoint_path(name: str, track_name: str):
    """The model checkpoint (a ``Path``) that planner ``name`` loads on the track named ``track_name``, or None
    for a planner without one. Mirrors the factories above: ``lmpg`` loads ``lmpg_<track>``, ``lmpg_gen`` the
    generalist, ``lmpg@PATH`` / ``lmpg_gen@PATH`` the file at PATH."""
    from pathlib import Path

    base, sep, path = name.partition("@")
    if sep and base in ("lmpg", "lmpg_gen"):
        return Path(path)
    if name in ("lmpg", "lmpg_gen"):
        from planners.lmpg.planner import model_path

        return model_path("lmpg_gen" if name == "lmpg_gen" else f"lmpg_{track_name}")
    return None
