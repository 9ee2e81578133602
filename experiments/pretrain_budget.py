"""Where pretraining's validation curves flatten: the studies' pretraining budget, from measurement.

    python experiments/pretrain_budget.py RUN [RUN ...] [--json F] [--plot F.png]

For each pretraining run (``ma2cl pretrain``, validated every few hundred updates), the *flat step* is the
first validation step from which

- the validation retrieval accuracy never rises by more than ``--acc-tol`` (0.01) any more, and
- the validation loss never falls by more than ``--loss-tol`` (5%) of its whole drop (first to lowest value);

the budget is the later of the two. Prints one line per run; writes the curves and flat steps as JSON and a
figure (validation loss and accuracy against updates, the flat steps marked).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ma2cl.core.runs import read_metrics


def flat_step(steps: list[int], values: list[float], tol: float, rising: bool) -> int:
    """The first step from which no later value improves on this one's by more than ``tol``."""
    for i, s in enumerate(steps):
        later = values[i:]
        gain = max(later) - values[i] if rising else values[i] - min(later)
        if gain <= tol:
            return s
    return steps[-1]


def summarise(run: Path, acc_tol: float, loss_tol: float) -> dict:
    rows = [r for r in read_metrics(run) if "val_loss" in r]
    if len(rows) < 2:
        raise SystemExit(f"{run}: fewer than 2 validations in metrics.jsonl; run with a smaller --val-every")
    steps = [int(r["step"]) for r in rows]
    loss = [float(r["val_loss"]) for r in rows]
    acc = [float(r.get("val_acc", float("nan"))) for r in rows]
    drop = max(loss[0] - min(loss), 1e-12)
    at_loss = flat_step(steps, loss, loss_tol * drop, rising=False)
    at_acc = flat_step(steps, acc, acc_tol, rising=True)
    config = json.loads((run / "config.json").read_text())
    return {
        "run": str(run),
        "name": run.name,
        "objective": config["objective"],
        "encoder": config["encoder"]["kind"],
        "batch": config["batch"],
        "steps": steps,
        "val_loss": loss,
        "val_acc": acc,
        "flat_loss_step": at_loss,
        "flat_acc_step": at_acc,
        "flat_step": max(at_loss, at_acc),
        "final_val_loss": loss[-1],
        "final_val_acc": acc[-1],
    }


def plot(results: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for r in results:
        name = r["name"]
        for ax, key in zip(axes, ("val_loss", "val_acc")):
            (line,) = ax.plot(r["steps"], r[key], label=name)
            ax.axvline(r["flat_step"], color=line.get_color(), linestyle=":", linewidth=1)
    axes[0].set_ylabel("validation loss")
    axes[1].set_ylabel("validation retrieval accuracy")
    for ax in axes:
        ax.set_xlabel("updates (batch 128)")
        ax.grid(alpha=0.3)
    axes[1].legend()
    fig.suptitle(f"Pretraining validation curves ({title}); dotted: where they flatten")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--acc-tol", type=float, default=0.01)
    ap.add_argument("--loss-tol", type=float, default=0.05)
    ap.add_argument("--title", default="", help="what the data is, for the figure's title")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--plot", type=Path)
    args = ap.parse_args()
    results = [summarise(run, args.acc_tol, args.loss_tol) for run in args.runs if (run / "metrics.jsonl").is_file()]
    for r in results:
        print(
            f"{r['name']} ({r['objective']}/{r['encoder']}): flat at {r['flat_step']} updates "
            f"(loss {r['flat_loss_step']}, "
            f"acc {r['flat_acc_step']}); final val_loss {r['final_val_loss']:.4f} val_acc {r['final_val_acc']:.3f} "
            f"at {r['steps'][-1]}"
        )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=1) + "\n")
    if args.plot:
        plot(results, args.plot, args.title)


if __name__ == "__main__":
    main()
