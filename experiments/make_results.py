"""Regenerate docs/results.md from the outputs of the committed scripts.

    python experiments/make_results.py [--demo demo_out] \
        [--studies runs/se_drones runs/se_drones_mat runs/se_cheetah runs/se_cheetah_mat]

Inputs (each produced by the command named in its section of the page):
- ``DEMO/summary.json``          from ``make demo`` (``ma2cl demo``)
- ``STUDY/results.json`` + curves from ``experiments/sample_efficiency.py``
- ``docs/throughput.md``         from ``bench/run_all.py``
- ``docs/probe.md``              the probe study (``bench/probe_study.sh``), linked
Curves are copied into ``docs/img/``.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"

STATISTICS = [
    "## Statistics",
    "",
    'Results over seeds are reported as Agarwal et al. 2021 ("Deep Reinforcement Learning at the Edge of the '
    'Statistical Precipice") recommend, with the estimators of their package rliable, computed by `core/stats.py` '
    "(the same numbers as rliable 1.2.0 on the same input and seed; `tests/test_stats.py` checks each against "
    "rliable):",
    "",
    "- **IQM**, the interquartile mean: the mean of the middle half of the runs' scores (`int(n / 4)` cut at each "
    "end, so with 3 seeds nothing is cut and the IQM is the mean). The mean is given next to it.",
    "- **95% interval**: the stratified percentile bootstrap, which resamples runs with replacement within each "
    "task (for learning curves, at each evaluation), 50,000 resamples, seed 0.",
    "- **Probability of improvement** P(X > Y): the chance that a run of X scores above a run of Y on the same "
    "task (ties count half), averaged over tasks, with a bootstrap interval that resamples the runs of X and of Y "
    "independently. The tables give P(final return > scratch's) for each variant.",
    "- **Performance profiles** (`stats.performance_profile`, 2,000 resamples): the fraction of runs scoring above "
    "each threshold, on scores normalised by reference returns (`stats.normalise`, e.g. a random policy's as 0 "
    "and an expert's as 1). They say more than the tables once a study spans several tasks; none here does yet.",
    "",
    "Why not the Student-t interval used before: it describes the mean alone and assumes normally distributed "
    "returns. The bootstrap assumes neither and gives intervals of one kind for the IQM, the median, "
    "probabilities of improvement and profiles, over one task or several. It does not make 3 seeds enough: "
    "3 runs have 10 distinct resamples and the interval cannot reach beyond the observed seeds, so it is "
    "narrower than the t-interval and covers the true value less often than 95% of the time. Read it as the "
    "spread of the seeds; more seeds narrow both.",
    "",
]


def main() -> None:
    import importlib.util

    spec = importlib.util.spec_from_file_location("sample_efficiency", ROOT / "experiments" / "sample_efficiency.py")
    se = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(se)

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demo", type=Path, default=ROOT / "demo_out", help="a `ma2cl demo` output directory")
    ap.add_argument(
        "--studies",
        type=Path,
        nargs="+",
        default=[ROOT / "runs" / s for s in ("se_drones", "se_drones_mat", "se_cheetah", "se_cheetah_mat")],
        help="output directories of experiments/sample_efficiency.py",
    )
    args = ap.parse_args()
    out = [
        "# Results",
        "",
        "Everything on this page was produced by committed scripts; each section names its command. "
        "Unless said otherwise the machine is the project's 2-core x86_64 CPU machine without a GPU, "
        "shared with other jobs while these ran (absolute rates drift; ratios are measured within one run).",
        "",
        *STATISTICS,
    ]

    out += ["## `make demo`", ""]
    summary_file = args.demo / "summary.json"
    if summary_file.is_file():
        s = json.loads(summary_file.read_text())
        out += [
            f"`make demo` (= `ma2cl demo`) ran the whole pipeline in **{s['seconds']:.0f} s** after setup:",
            "",
            "| stage | seconds | command |",
            "| --- | ---: | --- |",
        ]
        out += [f"| {name} | {sec:.1f} | `{cmd}` |" for (name, sec), cmd in zip(s["stages"].items(), s["commands"])]
        out += [
            "",
            "Probe R^2 on the demo's test episodes (own state / teammates relative / global):",
            "",
            "| encoder | own | teammates | global | mean |",
            "| --- | --- | --- | --- | --- |",
        ]
        for name, r in s["probe"].items():
            c = r["categories"]
            out.append(
                f"| {name} | {c.get('own', float('nan')):.3f} | {c.get('teammates', float('nan')):.3f} | "
                f"{c.get('global', float('nan')):.3f} | {r['mean']:.3f} |"
            )
        out += ["", f"Fine-tuned MAPPO (from the MA2CL encoder) mean evaluation return: {s['mean_return']:.1f}.", ""]
    else:
        out += [f"(no {summary_file}: run `make demo`)", ""]

    out += ["## Sample efficiency: from scratch, from an MA2CL encoder, with the online MA2CL loss", ""]
    for study in args.studies:
        f = study / "results.json"
        if not f.is_file():
            out += [f"(no {f})", ""]
            continue
        res = json.loads(f.read_text())
        cfg = res["config"]
        cmd = (
            f"python experiments/sample_efficiency.py --out {cfg['out']} --envs {' '.join(cfg['envs'])} "
            f"--algos {' '.join(cfg['algos'])} --seeds {' '.join(map(str, cfg['seeds']))} --steps {cfg['steps']} "
            f"--pretrain-steps {cfg['pretrain_steps']} --run-envs {cfg['run_envs']} --workers {cfg['workers']} "
            f"--evals {cfg['evals']}"
        )
        out += [f"Command: `{cmd}` ({res['seconds'] / 60:.0f} min).", ""]
        out += se.markdown(res).splitlines()
        for env_id in res["envs"]:
            tag = env_id.replace("/", "_")
            png = study / f"curves_{tag}.png"
            if png.is_file():
                name = f"curves_{study.name}_{tag}.png"  # studies may share an environment
                (DOCS / "img").mkdir(exist_ok=True)
                shutil.copy(png, DOCS / "img" / name)
                out += [
                    "",
                    f"![{env_id} learning curves](img/{name})",
                    f"*IQM evaluation return and stratified bootstrap 95% interval over seeds ({env_id}); `{cmd}`.*",
                ]
        out.append("")

    out += [
        "## What a larger machine or a GPU would add",
        "",
        "These budgets are 0.4-1.5% of the paper's (10M environment steps, 5 seeds). With 20 environments "
        "per run in 2 worker processes, the runs here are bound by the PPO updates (per-op overhead on tiny "
        "tensors, see docs/finetune.md) and, in the aux variants, by the MA2CL loss on every minibatch (aux "
        "runs trained at 170-410 steps/s against 280-2,000 without). A GPU would pay off for the RGB path (the "
        "CNN encoder is 78-91% of each MA2CL update here, and `ma2cl pretrain` switches to bf16 autocast and "
        "`torch.compile` on CUDA) and for the aux loss and MAT's attention at the paper's batch sizes; more "
        "cores would carry the paper's 20-40 rollout workers. "
        "The commands above scale unchanged: raise `--steps`, `--seeds`, `--run-envs` and `--workers`.",
        "",
    ]
    out += [
        "## Probes",
        "",
        "The probe study (4-drone KIN and RGB datasets; MA2CL, MAJOR and CURL encoders against a random "
        "encoder and the raw observation) is in [probe.md](probe.md) with its commands (`bench/probe_study.sh`).",
        "",
    ]
    out += ["## Throughput of every stage", ""]
    tp = DOCS / "throughput.md"
    if tp.is_file():
        body = tp.read_text().splitlines()
        out += [ln for ln in body if not ln.startswith("# ")]
    else:
        out += ["(no docs/throughput.md: run `python bench/run_all.py`)"]
    (DOCS / "results.md").write_text("\n".join(out).rstrip() + "\n")
    print(f"wrote {DOCS / 'results.md'}")


if __name__ == "__main__":
    main()
