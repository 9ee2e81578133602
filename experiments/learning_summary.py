"""Summarise learning runs: steps to reach a target evaluation return, final and best returns.

    python experiments/learning_summary.py --target 1500 runs/exp/cheetah2x3-mappo-s* runs/exp/cheetah2x3-mat-s*
    python experiments/learning_summary.py --baseline -78.4 runs/exp/lf-kin-pid-*

Prints a markdown table (one row per run, then one per group of seeds: the run name without its
``-s<seed>`` or ``/seed-<seed>`` suffix) of the deterministic evaluations in each run's ``metrics.jsonl``
(``ma2cl finetune --eval-every``); a seed batch's runs ``DIR/seed-<s>`` are grouped as ``DIR``. With
``--plot PNG`` also draws all runs' curves (``ma2cl plot``); with ``--json FILE`` writes each run's resolved
config and evaluation curve ([step, mean return] pairs).
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np

from ma2cl.finetune.plot import PlotConfig, curve, plot, run_label


def first_reach(steps: list[int], values: list[float], target: float) -> int | None:
    return next((s for s, v in zip(steps, values) if v >= target), None)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", type=Path, nargs="+", help="run directories of ma2cl finetune")
    ap.add_argument("--target", type=float, default=None, help="report the first evaluation step at or above this")
    ap.add_argument("--baseline", type=float, default=None, help="report final return minus this (e.g. zero action)")
    ap.add_argument("--plot", type=Path, default=None, help="also write the curves to this PNG")
    ap.add_argument("--json", type=Path, default=None, help="also write each run's config and evaluation curve here")
    args = ap.parse_args()
    exported = {}

    head = ["run", "steps run", "final eval", "best eval"]
    if args.target is not None:
        head.append(f"first eval >= {args.target:g}")
    if args.baseline is not None:
        head.append(f"final - baseline ({args.baseline:g})")
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    groups: dict[str, list[tuple[list[int], list[float]]]] = {}

    def row(name: str, run_steps: int, final: float, best: float, reach: str, final_sd: str = "") -> str:
        cells = [name, f"{run_steps:,}", f"{final:.1f}{final_sd}", f"{best:.1f}"]
        if args.target is not None:
            cells.append(reach)
        if args.baseline is not None:
            cells.append(f"{final - args.baseline:+.1f}")
        return "| " + " | ".join(cells) + " |"

    for run in args.runs:
        steps, values = curve(run, "eval/mean_return")
        if not steps:
            continue
        name = run_label(run)
        exported[name] = {
            "config": json.loads((run / "config.json").read_text()),
            "eval": [[int(a), float(b)] for a, b in zip(steps, values)],
        }
        groups.setdefault(re.sub(r"(-s|/seed-)\d+$", "", name), []).append((steps, values))
        reach = first_reach(steps, values, args.target) if args.target is not None else None
        lines.append(row(name, steps[-1], values[-1], max(values), "not reached" if reach is None else f"{reach:,}"))
    for name, curves in groups.items():
        finals = np.array([v[-1] for _, v in curves])
        reaches = [first_reach(s, v, args.target) for s, v in curves] if args.target is not None else []
        reach = (
            f"{sum(r is not None for r in reaches)} of {len(curves)}, "
            f"latest {max(r for r in reaches if r is not None):,}"
            if any(r is not None for r in reaches)
            else "not reached"
        )
        lines.append(
            row(
                f"**{name}** (mean of {len(curves)})",
                min(s[-1] for s, _ in curves),
                float(finals.mean()),
                float(np.mean([max(v) for _, v in curves])),
                reach,
                f" (sd {finals.std(ddof=1):.1f})" if len(finals) > 1 else "",
            )
        )
    print("\n".join(lines))
    if args.json is not None:
        args.json.write_text(json.dumps(exported, indent=1) + "\n")
    if args.plot is not None:
        plot(PlotConfig(runs=list(args.runs), out=args.plot, title="deterministic evaluation return"))


if __name__ == "__main__":
    main()
