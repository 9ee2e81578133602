"""Per-run means of training metrics over windows of steps: what a learning curve does not show.

    python experiments/train_metrics.py runs/studies/flock/finetune/flock/mat/scratch/seed-* \
        runs/studies/flock/finetune/flock/mat/aux/seed-* --keys train/value_loss train/actor_grad_norm \
        --windows 20000-280000 300000-1000000

Prints a markdown table: one row per run directory of ``ma2cl finetune`` (its ``metrics.jsonl``), the mean of
each ``--keys`` metric over the updates whose step lies in each window (both ends included; ``-`` where the run
logged none there; a key no run logged is refused). With ``--json FILE`` also writes the table as
{run: {window: {key: mean}}}.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ma2cl.core.cli import exit_code, step_window
from ma2cl.core.errors import UserError
from ma2cl.core.runs import read_metrics


def window_means(rows: list[dict], keys: list[str], windows: list[tuple[int, int]]) -> dict[str, dict[str, float]]:
    """{"A-B": {key: mean over the rows with A <= step <= B that hold key (NaN where none does)}}."""
    out: dict[str, dict[str, float]] = {}
    for low, high in windows:
        inside = [r for r in rows if low <= r["step"] <= high]
        out[f"{low}-{high}"] = {
            k: float(np.mean(vals)) if (vals := [r[k] for r in inside if k in r]) else float("nan") for k in keys
        }
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", type=Path, nargs="+", help="run directories of ma2cl finetune")
    ap.add_argument("--keys", nargs="+", required=True, help="metrics of metrics.jsonl, e.g. train/value_loss")
    ap.add_argument("--windows", type=step_window, nargs="+", required=True, help="windows of steps, A-B")
    ap.add_argument("--json", type=Path, default=None, help="also write the means here")
    args = ap.parse_args(argv)
    logs = {str(run): read_metrics(run) for run in args.runs}
    missing = [k for k in args.keys if not any(k in r for rows in logs.values() for r in rows)]
    if missing:  # a metric no run logged: a misspelt key, most likely
        raise UserError(f"--keys {' '.join(missing)}: logged by none of the runs' metrics.jsonl")
    table = {run: window_means(rows, args.keys, args.windows) for run, rows in logs.items()}
    cols = [(f"{low}-{high}", k) for low, high in args.windows for k in args.keys]
    print("| run | " + " | ".join(f"{k} ({w})" for w, k in cols) + " |")
    print("| --- |" + " ---: |" * len(cols))
    for run, means in table.items():
        cells = ["-" if np.isnan(means[w][k]) else f"{means[w][k]:.4g}" for w, k in cols]
        print(f"| {run} | " + " | ".join(cells) + " |")
    if args.json is not None:
        args.json.write_text(json.dumps(table, indent=1) + "\n")


if __name__ == "__main__":
    sys.exit(exit_code(main, "experiments/train_metrics.py"))
