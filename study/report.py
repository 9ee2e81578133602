"""A study's results: per environment x algorithm, every variant's final evaluation return over its seeds (IQM with a
stratified bootstrap 95% interval, ``core/stats.py``), the probability that it improves on ``scratch`` (and A on B
for the spec's ``compare`` pairs), IQM sample-efficiency curves and the performance profile of the final returns;
written as ``DIR/report.json``, ``DIR/report.md`` and figures ``DIR/report/*.png``.

    ma2cl study experiments/studies/pilot-flock.toml --out runs/studies/pilot-flock --report-only
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from ma2cl.core.jsonio import read_json, write_json
from ma2cl.core.runs import MACHINE, read_metrics
from ma2cl.study.spec import Job, Study

BASELINE = "scratch"
"""The variant the others are compared with."""
PROFILE_POINTS = 50
"""Thresholds of the performance profile, evenly spaced over the range of the final returns."""
PANEL = 3
"""Variants beside scratch in one panel of the curves and profile figures."""


def eval_curve(run: Path) -> tuple[np.ndarray, np.ndarray]:
    """A run's deterministic evaluations: (steps, mean returns)."""
    rows = [r for r in read_metrics(run) if "eval/mean_return" in r]
    return np.array([r["step"] for r in rows]), np.array([r["eval/mean_return"] for r in rows], dtype=np.float64)


def _cells(study: Study, out: Path) -> dict[tuple[str, str], dict[str, list[Job]]]:
    """(env, algo) -> variant -> its finished fine-tuning runs (the grid's, ``finetune/<env>/<algo>/<variant>``).
    Runs still going are left out (and counted on stdout): their last evaluation is not the final one, and a
    variant's curves are cut to the steps all its runs have."""
    from ma2cl.study.runner import job_status

    cells: dict[tuple[str, str], dict[str, list[Job]]] = {}
    unfinished = 0
    for job in study.jobs:
        parts = job.id.split("/")
        if parts[0] != "finetune" or len(parts) != 5:
            continue
        if job_status(out, job) != "done":
            unfinished += (job.out / "metrics.jsonl").is_file()
            continue
        cells.setdefault((parts[1], parts[2]), {}).setdefault(parts[3], []).append(job)
    if unfinished:
        print(f"study {study.name}: the report leaves out {unfinished} run(s) not finished yet", flush=True)
    return cells


def _variant_curves(jobs: list[Job]) -> tuple[np.ndarray, np.ndarray] | None:
    """[runs, points] evaluation returns at the evaluation steps every run has, and those steps (None: no overlap
    or fewer than 2 runs)."""
    curves = [eval_curve(j.out) for j in jobs]
    curves = [c for c in curves if len(c[0])]
    if len(curves) < 2:
        return None
    common = sorted(set.intersection(*(set(s.tolist()) for s, _ in curves)))
    if not common:
        return None
    values = np.stack([r[np.searchsorted(s, common)] for s, r in curves])
    return values, np.array(common)


def cell_report(
    variants: dict[str, list[Job]],
    seed: int = 0,
    reference: tuple[float, float] | None = None,
    compare: Sequence[tuple[str, str]] = (),
) -> dict:
    """One environment x algorithm: aggregates of the final returns, P(> scratch), the curves, the performance
    profile; with ``reference`` (the returns that score 0 and 1) also the normalised final returns, which the
    profile is then of; for each pair (A, B) of ``compare`` that both ran here, P(A > B) of the final returns and
    of the means over evaluations (``"A > B": {"final": ..., "mean_over_evals": ...}``)."""
    from ma2cl.core.stats import (
        aggregate,
        normalise,
        performance_profile,
        probability_of_improvement,
        sample_efficiency,
    )

    curves = {v: c for v, jobs in variants.items() if (c := _variant_curves(jobs)) is not None}
    finals = {v: c[0][:, -1:] for v, c in curves.items()}  # [runs, 1 task]
    # the mean over a run's evaluations (the area under its learning curve / steps): sample efficiency in one number
    overall = {v: c[0].mean(axis=1, keepdims=True) for v, c in curves.items()}
    report: dict = {
        "runs": {v: len(c[0]) for v, c in curves.items()},
        "final_step": {v: int(c[1][-1]) for v, c in curves.items()},
        "final": aggregate(finals, seed=seed) if finals else {},
        "mean_over_evals": aggregate(overall, seed=seed) if overall else {},
    }
    if BASELINE in finals:
        report["improvement_over_scratch"] = {
            v: probability_of_improvement(x, finals[BASELINE], seed=seed) for v, x in finals.items() if v != BASELINE
        }
        report["improvement_over_scratch_mean_over_evals"] = {
            v: probability_of_improvement(x, overall[BASELINE], seed=seed) for v, x in overall.items() if v != BASELINE
        }
    pairs = [(a, b) for a, b in compare if a in finals and b in finals]
    if pairs:
        report["improvement"] = {
            f"{a} > {b}": {
                "final": probability_of_improvement(finals[a], finals[b], seed=seed),
                "mean_over_evals": probability_of_improvement(overall[a], overall[b], seed=seed),
            }
            for a, b in pairs
        }
    scores = finals
    if reference is not None and finals:
        scores = {v: normalise(f, *reference) for v, f in finals.items()}
        report["normalised"] = {"low": reference[0], "high": reference[1], "final": aggregate(scores, seed=seed)}
    if scores:  # the distribution of final scores: the fraction of each variant's runs above each threshold
        pooled = np.concatenate([f.ravel() for f in scores.values()])
        taus = np.linspace(pooled.min(), pooled.max(), PROFILE_POINTS)
        report["profile"] = performance_profile(scores, taus, seed=seed)
        report["profile_of"] = "normalised final return" if reference is not None else "final return"
    steps = {v: c[1] for v, c in curves.items()}
    shared = sorted(set.intersection(*(set(s.tolist()) for s in steps.values()))) if steps else []
    if shared:
        at = {v: c[0][:, np.searchsorted(c[1], shared)][:, None, :] for v, c in curves.items()}  # [runs, 1, points]
        report["curves"] = {"steps": shared, "iqm": sample_efficiency(at, seed=seed)}
    return report


def reference_returns(study: Study, env: str, out: Path | None = None) -> tuple[float, float] | None:
    """The mean returns of the spec's ``normalise`` datasets of ``env`` (its slug), once both exist; where they
    do not, those a restored report recorded (``DIR/.study/restored.json``, :func:`ma2cl.study.runner.restore`);
    else None, said on stdout: also while a dataset holds fewer episodes than its collection asked for."""
    from ma2cl.datasets.reader import open_dataset

    if env not in study.normalise:
        return None
    missing = [p for p in study.normalise[env] if not p.is_dir()]
    if missing and out is not None and (out / ".study" / "restored.json").is_file():
        recorded = read_json(out / ".study" / "restored.json").get("references", {})
        if env in recorded:
            return float(recorded[env][0]), float(recorded[env][1])
    if missing:
        print(f"study {study.name}: {env} scores not normalised: {missing[0]} not collected yet", flush=True)
        return None
    datasets = [open_dataset(p) for p in study.normalise[env]]
    for d in datasets:  # a collection still running or interrupted would score against a part of its episodes
        if d.missing_episodes():
            print(
                f"study {study.name}: {env} scores not normalised: {d.path} holds {d.n_episodes} of its "
                f"{d.n_episodes + d.missing_episodes()} episodes (still collecting, or interrupted: rerun the study "
                f"to finish it)",
                flush=True,
            )
            return None
    low, high = (d.behaviour()["mean_return"] for d in datasets)
    if low is None or high is None or low == high:
        print(f"study {study.name}: {env} scores not normalised: reference returns {low} and {high}", flush=True)
        return None
    return float(low), float(high)


def markdown(study: Study, cells: dict[str, dict]) -> str:
    return "\n".join([f"# Study {study.name}", "", study.meta.get("description", ""), "", *cell_tables(cells)]) + "\n"


def cell_tables(cells: dict[str, dict], level: int = 2) -> list[str]:
    """One table per environment x algorithm (a heading of ``level``): each variant's runs and final step; the IQM
    of its final return and of its mean return over all evaluations, each with its 95% interval and the
    probability of beating scratch (with its interval); then the spec's ``compare`` pairs, if any."""

    def interval(agg: dict | None) -> str:
        return f"{agg['iqm']:.1f} [{agg['iqm_ci'][0]:.1f}, {agg['iqm_ci'][1]:.1f}]" if agg else "-"

    def probability(poi: dict | None) -> str:
        return f"{poi['probability']:.2f} [{poi['ci'][0]:.2f}, {poi['ci'][1]:.2f}]" if poi else "-"

    def score(agg: dict | None) -> str:
        return f"{agg['iqm']:.2f} [{agg['iqm_ci'][0]:.2f}, {agg['iqm_ci'][1]:.2f}]" if agg else "-"

    lines: list[str] = []
    for key, rep in cells.items():
        norm = rep.get("normalised")
        lines += [
            f"{'#' * level} {key}",
            "",
            "| variant | runs | final step | IQM final return [95% CI] | "
            + ("IQM normalised final [95% CI] | " if norm else "")
            + "P(final > scratch) | IQM mean over evaluations [95% CI] | P(mean over evaluations > scratch) |",
            "| --- | ---: | ---: | --- | " + ("--- | " if norm else "") + "--- | --- | --- |",
        ]
        for v in rep["final"]:
            p_final = rep.get("improvement_over_scratch", {}).get(v)
            p_overall = rep.get("improvement_over_scratch_mean_over_evals", {}).get(v)
            overall = rep.get("mean_over_evals", {}).get(v)
            lines.append(
                f"| {v} | {rep['runs'][v]} | {rep['final_step'][v]:,} | {interval(rep['final'][v])} | "
                + (f"{score(norm['final'].get(v))} | " if norm else "")
                + f"{probability(p_final)} | {interval(overall)} | {probability(p_overall)} |"
            )
        lines.append("")
        if rep.get("improvement"):
            lines += ["| comparison | P(final) | P(mean over evaluations) |", "| --- | --- | --- |"]
            for pair, p in rep["improvement"].items():
                lines.append(f"| {pair} | {probability(p['final'])} | {probability(p['mean_over_evals'])} |")
            lines.append("")
        if norm:
            lines += [
                f"Normalised final return: 0 at a return of {norm['low']:.1f}, 1 at {norm['high']:.1f} (the mean "
                "returns of the spec's `normalise` datasets).",
                "",
            ]
    return lines


MEASURES = {"final": "final", "mean_over_evals": "mean over evaluations"}
"""The two measures every comparison is made on: the final return and the mean return over all evaluations."""


def comparisons(rep: dict) -> list[tuple[str, str, str, dict]]:
    """Every comparison of one environment x algorithm: (A, B, measure, P(A > B) with its interval), against
    scratch first, then the spec's ``compare`` pairs."""
    rows = [
        (v, BASELINE, measure, p)
        for measure, key in (
            ("final", "improvement_over_scratch"),
            ("mean_over_evals", "improvement_over_scratch_mean_over_evals"),
        )
        for v, p in rep.get(key, {}).items()
    ]
    for pair, ps in rep.get("improvement", {}).items():
        a, b = pair.split(" > ")
        rows += [(a, b, measure, ps[measure]) for measure in MEASURES]
    return rows


def separated(p: dict) -> int:
    """+1 where P(A > B)'s 95% interval lies above 0.5, -1 where below, 0 where it holds 0.5."""
    return 1 if p["ci"][0] > 0.5 else -1 if p["ci"][1] < 0.5 else 0


def separated_tables(reports: dict[str, dict]) -> list[str]:
    """Across studies (name -> report): how many comparisons each environment x algorithm makes and how many of
    their 95% intervals exclude 0.5, above and below (and in all); then every comparison that does, with both IQMs
    of its measure (``report.json``'s ``final`` or ``mean_over_evals``)."""
    counts = [
        "| study | cell | final step | comparisons | interval above 0.5 | interval below 0.5 |",
        "| --- | --- | ---: | ---: | ---: | ---: |",
    ]
    rows = [
        "| study | cell | final step | A | B | runs A / B | measure | IQM of the measure, A / B | P(A > B) [95% CI] |",
        "| --- | --- | ---: | --- | --- | --- | --- | --- | --- |",
    ]
    every: list[int] = []
    for name, report in reports.items():
        for cell, rep in report["cells"].items():
            found = comparisons(rep)
            signs = [separated(p) for *_, p in found]
            every += signs
            step = max(rep["final_step"].values(), default=0)
            counts.append(f"| {name} | {cell} | {step:,} | {len(found)} | {signs.count(1)} | {signs.count(-1)} |")
            for (a, b, measure, p), sign in zip(found, signs):
                if sign:
                    iqm = f"{rep[measure][a]['iqm']:.1f} / {rep[measure][b]['iqm']:.1f}"
                    rows.append(
                        f"| {name} | {cell} | {rep['final_step'][a]:,} | {a} | {b} | {rep['runs'][a]} / "
                        f"{rep['runs'][b]} | {MEASURES[measure]} | {iqm} | {p['probability']:.2f} "
                        f"[{p['ci'][0]:.2f}, {p['ci'][1]:.2f}] |"
                    )
    counts.append(f"| all | | | {len(every)} | {every.count(1)} | {every.count(-1)} |")
    return [*counts, "", *rows, ""]


def compute(out: Path) -> dict:
    """What the study's finished jobs took: processes (a batch of seeds is one) and their summed hours, from the
    done markers (``seconds`` of the process that finished each job); ``reused_*``: those of them that wrote under
    another directory (a copy of another study's jobs, accepted as done here); ``restored_*``: those taken from a
    report's run records (``--restore``), which ran where that report was written."""
    processes: dict[tuple, float] = {}
    restored: set[tuple] = set()
    for marker in sorted((out / ".study" / "done").glob("*.json")):
        done = read_json(marker)
        key = tuple(done.get("argv", [done.get("id")]))
        processes[key] = float(done.get("seconds", 0.0))
        if "restored" in done:
            restored.add(key)
    here = Path(out).resolve()
    reused = {
        a: t
        for a, t in processes.items()
        if a not in restored and "--out" in a[:-1] and here not in Path(a[a.index("--out") + 1]).resolve().parents
    }
    hours = {
        "process_hours": sum(processes.values()),
        "reused_process_hours": sum(reused.values()),
        "restored_process_hours": sum(processes[a] for a in restored),
    }
    return {
        "processes": len(processes),
        "reused_processes": len(reused),
        "restored_processes": len(restored),
        **{k: round(v / 3600, 3) for k, v in hours.items()},
    }


def panels(names: list[str]) -> list[list[str]]:
    """The variants of a figure, in panels of scratch + up to ``PANEL`` others (one panel when all fit): many
    variants' lines and bands in one axes cannot be told apart."""
    if len(names) <= PANEL + 1:
        return [names]
    base = [BASELINE] if BASELINE in names else []
    others = [n for n in names if n != BASELINE]
    return [base + others[i : i + PANEL] for i in range(0, len(others), PANEL)]


def panel_figure(values: dict[str, Any], draw: Callable[..., Any]) -> Any:
    """A figure of :func:`panels` of the variants of ``values``, two per row (shared y axis), each drawn by
    ``draw(its variants' values, ax=ax)``."""
    from ma2cl.core.stats_plots import new_grid

    groups = panels(list(values))
    cols = min(2, len(groups))
    axes = new_grid(-(-len(groups) // cols), cols)
    fig = axes.flat[0].figure
    for ax, group in zip(axes.flat, groups):
        draw({n: values[n] for n in group}, ax=ax)
    for ax in axes.flat[len(groups) :]:
        ax.set_visible(False)
    fig.tight_layout()
    return fig


def run_records(study: Study, out: Path, finished: dict[tuple[str, str], dict[str, list[Job]]]) -> list[dict]:
    """One record per finished fine-tuning run of the grid: its job id, portable arguments, the seconds of the
    process that ran it, its evaluations (steps, mean returns) and the machine of each of its starts
    (``RUN/machine.json``): what the report is computed from, so that a report restores its runs into a study
    directory on another machine (``ma2cl study ... --restore``)."""
    from ma2cl.study.runner import done_marker, portable_args

    records = []
    for variants in finished.values():
        for jobs in variants.values():
            for job in jobs:
                steps, returns = eval_curve(job.out)
                done = read_json(done_marker(out, job))
                machines = read_json(job.out / MACHINE) if (job.out / MACHINE).is_file() else []
                records.append(
                    {
                        "id": job.id,
                        "args": portable_args(job.args, str(out)),
                        "argv": done.get("argv", [job.id]),
                        "seconds": float(done.get("seconds", 0.0)),
                        "steps": steps.tolist(),
                        "returns": returns.tolist(),
                        "machine": machines,
                    }
                )
    return records


def write_report(study: Study, out: Path) -> dict:
    """Aggregate the finished fine-tuning runs of ``study`` under ``out``; -> the report (also written), with the
    per-run records it is computed from (:func:`run_records`) and the normalisation references."""
    from ma2cl.core.stats_plots import plot_performance_profile, plot_probability_of_improvement, plot_sample_efficiency

    finished = _cells(study, out)
    references = {env: reference_returns(study, env, out) for env in sorted({env for env, _ in finished})}
    cells = {
        f"{env}/{algo}": cell_report(v, reference=references[env], compare=study.compare)
        for (env, algo), v in sorted(finished.items())
    }
    figures = out / "report"
    figures.mkdir(parents=True, exist_ok=True)
    for key, rep in cells.items():
        slug = key.replace("/", "-")
        if "curves" in rep:
            iqm, steps = rep["curves"]["iqm"], rep["curves"]["steps"]
            fig = panel_figure(iqm, partial(plot_sample_efficiency, steps=steps))
            fig.savefig(figures / f"curves-{slug}.png", dpi=120)
        if rep.get("improvement_over_scratch") or rep.get("improvement"):
            pairs = {f"{v} > scratch": p for v, p in rep.get("improvement_over_scratch", {}).items()}
            pairs |= {pair: p["final"] for pair, p in rep.get("improvement", {}).items()}
            plot_probability_of_improvement(pairs).savefig(figures / f"improvement-{slug}.png", dpi=120)
        if "profile" in rep:
            draw = partial(plot_performance_profile, xlabel=f"{rep['profile_of']} tau")
            panel_figure(rep["profile"], draw).savefig(figures / f"profile-{slug}.png", dpi=120)
    report = {
        "study": study.name,
        "cells": cells,
        "compute": compute(out),
        "references": {env: list(ref) for env, ref in references.items() if ref is not None},
        "runs": run_records(study, out, finished),
    }
    write_json(out / "report.json", report)
    (out / "report.md").write_text(markdown(study, cells))
    print(f"study {study.name}: report in {out / 'report.md'} (json, figures in {figures})", flush=True)
    return report
