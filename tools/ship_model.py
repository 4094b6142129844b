"""Ship a trained LMPG checkpoint as a named model with its model card.

Copies the networks and their configuration (not the optimiser state) to ``planners/lmpg/models/NAME.pt`` and
writes ``NAME.md``: the training command, seed, tracks, wall time, machine, gradient steps, the final
validation costs, and the evaluation win rates of a tournament folder (``groundstation tournament --out DIR``).

    python -m tools.ship_model runs/train/checkpoint.pt lmpg_lemniscate --eval runs/eval_lemniscate \\
        --command "groundstation train --tracks lemniscate ..."
"""

from __future__ import annotations

import argparse
import io
import json
from pathlib import Path

import torch

from groundstation.outputs import atomic_path
from groundstation.tournament import load_results, summary_dict
from planners.lmpg.planner import MODEL_DIR

KEEP = ("format", "networks", "network", "horizon", "epoch", "steps", "wall_time_s", "setup", "lmpg_settings",
        "planner_config", "tracks", "speed", "machine", "warm_start", "distillation")


def card(name: str, data: dict, command: str, evaluations: list[tuple[str, list[dict]]],
         planner_name: str | None = None) -> str:
    """The model card (Markdown). Rows of what the checkpoint did not do are left out: a distilled model (its
    "distillation" metadata, ``tools/lmpg_distill.py``) shows its teacher, labels and fit instead of Alg. 1's
    epochs and validation costs. ``planner_name``: the name evaluation rows show for a ``lmpg@PATH`` /
    ``lmpg_gen@PATH`` player (the checkpoint raced before it was shipped); default: as raced."""
    history = data.get("history") or []
    warm = data.get("warm_start") or {}
    last = history[-1] if history else warm
    setup = data.get("setup", {})
    distilled = data.get("distillation")
    lines = [f"# Model card: `{name}`", "",
             f"LMPG policy (paper Sec. V): two networks (attacker and defender roles both learned by each), "
             f"hidden layers {data['network']['hidden']}, observation {data['network'].get('observation')}.", "",
             "| | |", "|---|---|",
             f"| trained on | {', '.join(data.get('tracks', []))} ({data.get('speed')} speed) |",
             f"| command | `{command}` |" if command else "| command | (not given) |",
             f"| seed | {setup.get('seed')} |"]
    if distilled:
        fit = distilled.get("fit_loss") or [float("nan")] * 2
        lines += [f"| distilled from (DAgger, tools/lmpg_distill.py) | `{distilled.get('teacher')}`, labels "
                  f"{distilled.get('labels')}, {distilled.get('rounds')} rounds against {distilled.get('opponent')} "
                  f"(seeds {distilled.get('seeds')})"
                  + (f", its repairs planned {distilled['label_collision_margin_m']} m beyond R3's radius"
                     if distilled.get("label_collision_margin_m") is not None else "") + " |",
                  f"| fit | {distilled.get('states')} labelled states, {distilled.get('passes')} passes, "
                  f"\\|du/limit\\|^2 {fit[0]:.3f} -> {fit[1]:.3f} |",   # pipes escaped: a table cell
                  f"| wall time (races, labels, fits) | {distilled.get('wall_time_s', float('nan')) / 60:.1f} min |"]
    else:
        lines += ["| equilibrium warm start (MPG-labelled states, labelling / fit s) | "
                  + (f"{warm.get('states')} ({warm.get('label_s')} / {warm.get('fit_s')})" if warm else "none") + " |",
                  f"| Alg. 1 epochs / gradient steps | {data.get('epoch')} / {data.get('steps')} |",
                  f"| wall time in rollouts and updates | {data.get('wall_time_s', float('nan')) / 60:.1f} min |"]
    lines.append(f"| machine | {data.get('machine')} |")
    if "val_cost_0" in last:
        lines.append(f"| final validation J^0 / J^1 | {last['val_cost_0']:.1f} / "
                     f"{last.get('val_cost_1', float('nan')):.1f} |")
    if "eval_races" in last:
        lines.append(f"| training's evaluation of the final checkpoint (async, against mpc_cvel) | "
                     f"{last['eval_wins_vs_mpc_cvel']} of {last['eval_races']} races won |")
    lines.append("")

    def shown(player: str) -> str:
        return planner_name if planner_name and "@" in player else player

    for title, rows in evaluations:
        lines += [f"## Evaluation: {title}", "", "| A | B | races | A wins | win rate | 95 % CI | p (vs 50 %) |",
                  "|---|---|---|---|---|---|---|"]
        for r in rows:
            lines.append(f"| {shown(r['a'])} | {shown(r['b'])} | {r['n']} | {r['wins']} | {r['win_rate']:.2f} | "
                         f"[{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}] | {r['p_value_vs_50pct']:.3g} |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("name", help="model name: lmpg_<track> or lmpg_gen")
    parser.add_argument("--command", default="", help="the training command, for the card")
    parser.add_argument("--notes", default="", help="a paragraph for the card (e.g. where cached labels came from)")
    parser.add_argument("--eval", nargs="*", default=[], metavar="DIR", help="tournament folders to summarise")
    parser.add_argument("--planner-name", default=None,
                        help="show an evaluation's lmpg@PATH player by this name (e.g. the model's own)")
    args = parser.parse_args(argv)
    data = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
    shipped = {k: data[k] for k in KEEP if k in data}
    shipped["history"] = data.get("history", [])[-1:]
    MODEL_DIR.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save(shipped, buffer)
    with atomic_path(MODEL_DIR / f"{args.name}.pt") as tmp:
        tmp.write_bytes(buffer.getvalue())
    evaluations = []
    for folder in args.eval:
        rows = list(load_results(Path(folder)).values())
        if rows:
            task = rows[0]["task"]
            evaluations.append((f"{folder} ({task['mode']} mode, {task['speed']} speed, tracks "
                                f"{sorted({r['task']['track'] for r in rows})})", summary_dict(rows)))
    shipped["history"] = data.get("history", [])[-1:]
    text = card(args.name, {**shipped, "history": data.get("history", [])}, args.command, evaluations,
                args.planner_name)
    if args.notes:
        text += f"\n## Notes\n\n{args.notes}\n"
    with atomic_path(MODEL_DIR / f"{args.name}.md") as tmp:
        tmp.write_text(text)
    print(json.dumps({"model": str(MODEL_DIR / f"{args.name}.pt"), "card": str(MODEL_DIR / f"{args.name}.md")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
