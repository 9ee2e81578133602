"""Where one variant's IQM learning curve is above another's, from a study report.

    python experiments/compare_curves.py experiments/results/study-flock-report.json flock/mat aux scratch \
        [--steps 300000-1000000] [--json FILE]

Reads ``cells.<CELL>.curves`` of the report (``ma2cl study``'s ``report.json``, or its committed copy): the IQM
over each variant's runs of the evaluation return at every evaluation step the cell's variants share, the lines of
its sample-efficiency figure. Prints, over the evaluations in ``--steps`` (both ends included; default all), how
many have A's IQM above B's, at which steps, and the least and largest A - B. With ``--json FILE`` also writes
that as {"evaluations", "above", "steps_above", "least", "largest"}.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ma2cl.core.cli import exit_code, step_window
from ma2cl.core.errors import UserError
from ma2cl.core.jsonio import read_json


def cell_curves(report: dict, source: Path, cell: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(steps, {variant: IQM at each step}) of ``cell``; a cell or curves the report lacks is a UserError naming
    what it has."""
    cells = report.get("cells", {})
    if cell not in cells:
        raise UserError(f"{source}: no cell {cell!r}; it has {', '.join(sorted(cells)) or 'none'}")
    curves = cells[cell].get("curves")
    if not curves:
        raise UserError(f"{source}: cell {cell!r} has no curves (its variants share no evaluation step)")
    return np.asarray(curves["steps"]), {v: np.asarray(c["iqm"]) for v, c in curves["iqm"].items()}


def compare(steps: np.ndarray, a: np.ndarray, b: np.ndarray, window: tuple[int, int] | None) -> dict:
    """A against B over the evaluations whose step lies in ``window`` (all where None)."""
    inside = np.ones(len(steps), bool) if window is None else (steps >= window[0]) & (steps <= window[1])
    if window is not None and not inside.any():
        raise UserError(f"--steps {window[0]}-{window[1]}: no evaluation step of the cell lies in it")
    diff = (a - b)[inside]
    above = steps[inside][diff > 0]
    return {
        "evaluations": int(inside.sum()),
        "above": int(len(above)),
        "steps_above": [int(s) for s in above],
        "least": float(diff.min()),
        "largest": float(diff.max()),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("report", type=Path, help="a study report JSON")
    ap.add_argument("cell", help="ENV/ALGO, e.g. flock/mat")
    ap.add_argument("a", help="a variant of the cell")
    ap.add_argument("b", help="the variant it is compared with, e.g. scratch")
    ap.add_argument("--steps", type=step_window, default=None, help="only the evaluations in A-B")
    ap.add_argument("--json", type=Path, default=None, help="also write the comparison here")
    args = ap.parse_args(argv)
    if not args.report.is_file():
        raise UserError(f"{args.report}: not found (expected a study report JSON)")
    steps, iqm = cell_curves(read_json(args.report), args.report, args.cell)
    for name in (args.a, args.b):
        if name not in iqm:
            raise UserError(f"{args.report}: cell {args.cell!r} has no variant {name!r}; it has {', '.join(iqm)}")
    result = compare(steps, iqm[args.a], iqm[args.b], args.steps)
    print(
        f"{args.cell}: the IQM of {args.a} is above {args.b}'s at {result['above']} of {result['evaluations']} "
        f"evaluations; {args.a} - {args.b} from {result['least']:.1f} to {result['largest']:.1f}"
    )
    print("above at steps: " + (", ".join(str(s) for s in result["steps_above"]) or "none"))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    sys.exit(exit_code(main, "experiments/compare_curves.py"))
