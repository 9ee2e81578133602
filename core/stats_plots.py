"""Figures of the statistics in :mod:`ma2cl.core.stats`: IQM sample-efficiency curves with shaded
95% bands, probability of improvement as horizontal intervals, performance profiles.

Each helper draws into ``ax`` when given one (a panel of a larger figure) or else into a new figure,
and returns the figure. Figures are built on matplotlib's Agg canvas without pyplot: no display, no
global figure state, safe in worker processes and CI. Save one with ``fig.savefig(path)``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import ArrayLike

from ma2cl.core.stats import Curve, Improvement, Profile


def new_axes(width: float = 5.0, height: float = 3.6) -> Any:
    """One Axes on a new Agg figure of ``width`` x ``height`` inches."""
    return new_grid(1, 1, width, height)[0, 0]


def new_grid(rows: int, cols: int, width: float = 5.0, height: float = 3.6) -> Any:
    """A ``[rows, cols]`` array of Axes (shared y axis) on a new Agg figure, ``width`` x ``height`` inches each."""
    fig = Figure(figsize=(width * cols, height * rows))
    FigureCanvasAgg(fig)
    return fig.subplots(rows, cols, squeeze=False, sharey=True)


def _finished(ax: Any, own: bool) -> Figure:
    """The figure of ``ax``, laid out when this module made it (a caller lays out its own figure)."""
    if own:
        ax.figure.tight_layout()
    return ax.figure


def plot_sample_efficiency(
    curves: Mapping[str, Curve],
    steps: ArrayLike,
    ax: Any = None,
    xlabel: str = "environment steps",
    ylabel: str = "IQM evaluation return",
) -> Figure:
    """One line per variant: the IQM at each of ``steps`` (``[points]``), its 95% band shaded."""
    own = ax is None
    ax = new_axes() if own else ax
    x = np.asarray(steps, dtype=np.float64)
    for name, curve in curves.items():
        line = ax.plot(x, curve["iqm"], label=name)[0]
        low, high = curve["iqm_ci"]
        ax.fill_between(x, low, high, color=line.get_color(), alpha=0.2, linewidth=0)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.legend()
    return _finished(ax, own)


def plot_probability_of_improvement(pairs: Mapping[str, Improvement], ax: Any = None) -> Figure:
    """One row per comparison (``"X > Y"`` labels, say): its 95% interval as a horizontal bar and the
    point estimate as a tick, on a 0-1 axis with the no-difference line at 0.5."""
    own = ax is None
    longest = max((len(label) for label in pairs), default=0)
    ax = new_axes(3.5 + 0.08 * longest, 0.9 + 0.5 * len(pairs)) if own else ax  # room for the labels
    for row, pair in enumerate(pairs.values()):
        low, high = pair["ci"]
        color = f"C{row % 10}"
        ax.barh(row, high - low, left=low, height=0.6, color=color, alpha=0.6)
        ax.vlines(pair["probability"], row - 0.3, row + 0.3, color="black", linewidth=1.5)
    ax.axvline(0.5, color="grey", linestyle="--", linewidth=1)
    ax.set_yticks(range(len(pairs)), list(pairs))
    ax.set_ylim(-0.6, len(pairs) - 0.4)
    ax.invert_yaxis()  # first comparison on top
    ax.set_xlim(0.0, 1.0)
    ax.set_xlabel("probability of improvement P(X > Y)")
    return _finished(ax, own)


def plot_performance_profile(
    profiles: Mapping[str, Profile], ax: Any = None, xlabel: str = "normalised score tau"
) -> Figure:
    """One line per variant: the fraction of runs scoring above each tau, its 95% band shaded."""
    own = ax is None
    ax = new_axes() if own else ax
    for name, profile in profiles.items():
        line = ax.plot(profile["taus"], profile["fraction"], label=name)[0]
        low, high = profile["ci"]
        ax.fill_between(profile["taus"], low, high, color=line.get_color(), alpha=0.2, linewidth=0)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("fraction of runs with score > tau")
    ax.legend()
    return _finished(ax, own)
