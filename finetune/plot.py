"""Learning curves of fine-tuning runs as one PNG: ``ma2cl plot RUN... --out curves.png``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import tyro

from ma2cl.core.errors import UserError
from ma2cl.core.runs import read_metrics


@dataclass
class PlotConfig:
    """Plot a metric of one or more runs against environment steps."""

    runs: tyro.conf.Positional[list[Path]]
    """Run directories written by 'ma2cl finetune'."""
    out: Path = Path("curves.png")
    """Output PNG."""
    metric: str = "eval/mean_return"
    """Metric to plot (a key of metrics.jsonl, e.g. eval/mean_return or train/episode_return)."""
    title: str = ""
    """Figure title (default: the metric)."""


def curve(run: Path, metric: str) -> tuple[list[int], list[float]]:
    """(steps, values) of ``metric`` in a run's metrics.jsonl (non-finite values, stored as null, skipped)."""
    rows = [r for r in read_metrics(run) if r.get(metric) is not None]
    return [r["step"] for r in rows], [r[metric] for r in rows]


def run_label(run: Path) -> str:
    """A run's name in legends: its directory's, or ``DIR/seed-<s>`` for a run of a ``--seeds`` batch."""
    return f"{run.parent.name}/{run.name}" if run.name.startswith("seed-") else run.name


def plot(cfg: PlotConfig) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not cfg.runs:
        raise UserError("ma2cl plot: give at least one run directory")
    if cfg.out.suffix.lower() != ".png":
        raise UserError(f"--out {cfg.out}: expected a path ending in .png")
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for run in cfg.runs:
        steps, values = curve(run, cfg.metric)
        if not steps:
            raise UserError(f"{run}/metrics.jsonl: no '{cfg.metric}' rows (try --metric train/episode_return)")
        ax.plot(steps, values, marker="o" if len(steps) < 30 else None, label=run_label(Path(run)))
    ax.set_xlabel("environment steps")
    ax.set_ylabel(cfg.metric)
    ax.set_title(cfg.title or cfg.metric)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(cfg.out, dpi=100)
    plt.close(fig)
    print(f"wrote {cfg.out}")
    return cfg.out
