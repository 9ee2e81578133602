"""Sample-efficiency study: does an MA2CL encoder help online RL?

For each environment: collect a dataset, pretrain one MA2CL encoder per algorithm (``mlp`` for
MAPPO, ``mat`` for MAT), then fine-tune each algorithm from scratch, from the pretrained encoder,
and from scratch with the online MA2CL auxiliary loss, over several seeds. Writes per-run
directories, ``curves_<env>.png`` (IQM and stratified bootstrap 95% interval of the evaluation
return over seeds) and ``results.json`` / ``results.md`` (final returns and areas under the curve as
IQM [95% interval] and mean over seeds, the probability that a variant's run beats a from-scratch
run, and the steps each variant's mean curve needs to reach the from-scratch final mean). The
statistics are those of ``ma2cl.core.stats`` (rliable's estimators); with one seed no interval is given.

    python experiments/sample_efficiency.py --out runs/sample_efficiency --steps 200000 --seeds 0 1 2

Every stage is the ``ma2cl`` job of the same name called from Python (the printed commands repeat it).
"""

from __future__ import annotations

import argparse
import json
import shlex
import time
from pathlib import Path

import numpy as np

from ma2cl.core import stats
from ma2cl.core.config import parse
from ma2cl.core.runs import read_metrics
from ma2cl.core.stats_plots import plot_sample_efficiency

ENVS = {
    # env id -> (collection args, fine-tune args). The paper's presets apply except where named: a
    # batch of 1000 (--envs x --rollout) instead of 4000, so the small budgets a CPU affords still
    # see many updates; MA-MuJoCo runs use 4 minibatches and actor lr 5e-4.
    "drones/flock": (
        ["--obs", "kin", "--act", "pid", "--agents", "4", "--policy", "scripted", "--episodes", "40"],
        ["--obs", "kin", "--act", "pid", "--agents", "4"],
    ),
    "mamujoco/HalfCheetah-6x1": (["--policy", "random", "--episodes", "20"], ["--minibatches", "4", "--lr", "5e-4"]),
}
ALGO_ARGS = {
    # MAT with MAPPO's PPO clip and epochs: the presets' clip 0.05 is the paper's value for 10M-step
    # runs and barely moves the policy within these budgets (docs/finetune.md).
    "mappo": [],
    "mat": ["--clip", "0.2", "--value-clip", "0.2", "--epochs", "5"],
}
BATCH = 1000
VARIANTS = {"scratch": [], "pretrained": ["--encoder", "{enc}"], "aux": ["--aux", "ma2cl"]}
ENCODER = {"mappo": "mlp", "mat": "mat"}


def job(name: str, module: str, cls: str, fn: str, args: list[str]):
    import importlib

    m = importlib.import_module(module)
    print(f"=== ma2cl {name} {shlex.join(args)}", flush=True)
    return getattr(m, fn)(parse(getattr(m, cls), args, prog=f"ma2cl {name}"))


def eval_curve(run: Path) -> tuple[np.ndarray, np.ndarray]:
    rows = [r for r in read_metrics(run) if "eval/mean_return" in r]
    return np.array([r["step"] for r in rows]), np.array([r["eval/mean_return"] for r in rows])


STATS_SEED = 0
"""Seed of every bootstrap interval of the study (reproducible tables and figures)."""


def curve_summary(values: np.ndarray) -> dict:
    """IQM over seeds at each evaluation of ``values: [seeds, evals]``, with its bootstrap 95% band
    (``None`` for one seed)."""
    if len(values) < 2:
        return {"iqm": values[0].tolist(), "iqm_ci": None}
    curve = stats.sample_efficiency({"curve": values[:, None, :]}, seed=STATS_SEED)["curve"]
    return {"iqm": curve["iqm"], "iqm_ci": curve["iqm_ci"]}


def seed_summary(values: list[float]) -> str:
    """``IQM [low, high] (mean m)`` of one number per seed; ``value`` alone for one seed."""
    if len(values) < 2:
        return f"{values[0]:.1f}"
    agg = stats.aggregate({"seeds": np.array(values)[:, None]}, seed=STATS_SEED)["seeds"]
    low, high = agg["iqm_ci"]
    return f"{agg['iqm']:.1f} [{low:.1f}, {high:.1f}] (mean {agg['mean']:.1f})"


def improvement_summary(values: list[float], scratch: list[float]) -> str:
    """``P [low, high]``: probability that a seed of this variant ends above a from-scratch seed."""
    if len(values) < 2 or len(scratch) < 2:
        return "-"
    poi = stats.probability_of_improvement(np.array(values)[:, None], np.array(scratch)[:, None], seed=STATS_SEED)
    low, high = poi["ci"]
    return f"{poi['probability']:.2f} [{low:.2f}, {high:.2f}]"


def steps_to_reach(steps: np.ndarray, mean: np.ndarray, target: float) -> float | None:
    hit = np.nonzero(mean >= target)[0]
    return float(steps[hit[0]]) if len(hit) else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("runs/sample_efficiency"), help="output directory")
    ap.add_argument("--envs", nargs="+", default=list(ENVS), help="environment ids")
    ap.add_argument("--algos", nargs="+", default=["mappo", "mat"], help="algorithms")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), help="scratch, pretrained, aux")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="fine-tuning seeds")
    ap.add_argument("--steps", type=int, default=24_000, help="environment steps per fine-tuning run")
    ap.add_argument("--pretrain-steps", type=int, default=1000, help="MA2CL pretraining steps")
    ap.add_argument("--run-envs", type=int, default=20, help="environments per fine-tuning run (rollout = 1000 / this)")
    ap.add_argument("--workers", type=int, default=2, help="worker processes the environments of a run are split among")
    ap.add_argument("--evals", type=int, default=10, help="evaluations per run")
    args = ap.parse_args()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {"config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}, "envs": {}}
    t_start = time.perf_counter()
    for env_id in args.envs:
        collect_args, env_args = ENVS[env_id]
        tag = env_id.replace("/", "_")
        data = out / tag / "data"
        if not data.exists():
            job(
                "collect",
                "ma2cl.collect.collector",
                "CollectConfig",
                "collect",
                [env_id, *collect_args, "--workers", "2", "--seed", "1000", "--out", str(data), "--no-progress"],
            )
        encoders = {}
        for algo in args.algos:
            enc = out / tag / f"pretrain_{ENCODER[algo]}"
            if not (enc / "checkpoints" / "last").exists():
                job(
                    "pretrain",
                    "ma2cl.pretrain.train",
                    "PretrainConfig",
                    "pretrain",
                    [
                        str(data),
                        "--objective",
                        "ma2cl",
                        "--encoder",
                        ENCODER[algo],
                        "--steps",
                        str(args.pretrain_steps),
                        "--batch",
                        "128",
                        "--seed",
                        "1000",
                        "--out",
                        str(enc),
                        "--no-progress",
                    ],
                )
            encoders[algo] = enc
        env_res: dict = {}
        for algo in args.algos:
            for variant in args.variants:
                curves = []
                for seed in args.seeds:
                    run = out / tag / f"{algo}_{variant}_s{seed}"
                    if not (run / "checkpoints" / "last").exists():
                        extra = [a.replace("{enc}", str(encoders[algo])) for a in VARIANTS[variant]]
                        job(
                            "finetune",
                            "ma2cl.finetune.train",
                            "FinetuneConfig",
                            "finetune",
                            [
                                env_id,
                                *env_args,
                                *ALGO_ARGS[algo],
                                "--algo",
                                algo,
                                "--steps",
                                str(args.steps),
                                "--envs",
                                str(args.run_envs),
                                "--rollout",
                                str(max(BATCH // args.run_envs, 1)),
                                "--workers",
                                str(args.workers),
                                "--eval-every",
                                str(args.steps // args.evals),
                                "--eval-episodes",
                                "3",
                                "--seed",
                                str(seed),
                                "--out",
                                str(run),
                                "--no-progress",
                                *extra,
                            ],
                        )
                    curves.append(eval_curve(run))
                n = min(len(c[0]) for c in curves)
                steps = curves[0][0][:n]
                values = np.stack([c[1][:n] for c in curves])  # [seeds, evals]
                env_res[f"{algo}/{variant}"] = {
                    "steps": steps.tolist(),
                    "mean": values.mean(0).tolist(),
                    **curve_summary(values),
                    "final": values[:, -1].tolist(),
                    "curve_mean": values.mean(1).tolist(),
                }  # per seed: mean over evaluations
        for algo in args.algos:
            scratch = env_res.get(f"{algo}/scratch")
            if scratch is None:
                continue
            target = scratch["mean"][-1]
            for variant in args.variants:
                r = env_res[f"{algo}/{variant}"]
                r["steps_to_scratch_final"] = steps_to_reach(np.array(r["steps"]), np.array(r["mean"]), target)
        results["envs"][env_id] = env_res
        plot(env_id, env_res, out / f"curves_{tag}.png")
    previous = out / "results.json"  # a re-run (more seeds, new tables) adds to the earlier time
    earlier = json.loads(previous.read_text()).get("seconds", 0.0) if previous.is_file() else 0.0
    results["seconds"] = earlier + time.perf_counter() - t_start
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    (out / "results.md").write_text(markdown(results))
    print(markdown(results))


def plot(env_id: str, env_res: dict, path: Path) -> None:
    """One panel per algorithm: each variant's IQM curve over seeds with its bootstrap 95% band."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    algos = sorted({k.split("/")[0] for k in env_res})
    fig = Figure(figsize=(5 * len(algos), 3.6))
    FigureCanvasAgg(fig)
    for ax, algo in zip(fig.subplots(1, len(algos), squeeze=False)[0], algos):
        runs = {k.split("/")[1]: r for k, r in env_res.items() if k.startswith(algo + "/")}
        curves = {
            name: stats.Curve(iqm=r["iqm"], iqm_ci=r["iqm_ci"] or [r["iqm"], r["iqm"]]) for name, r in runs.items()
        }
        plot_sample_efficiency(curves, next(iter(runs.values()))["steps"], ax=ax)
        ax.set_title(f"{env_id} - {algo.upper()}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def markdown(results: dict) -> str:
    cfg = results["config"]
    lines = [
        f"Budget: {cfg['steps']} environment steps per run, seeds {cfg['seeds']}, "
        f"{cfg['run_envs']} environments in {cfg['workers']} worker processes, "
        f"MA2CL pretraining {cfg['pretrain_steps']} steps.",
        "",
    ]
    for env_id, env_res in results["envs"].items():
        lines += [
            f"**{env_id}**",
            "",
            "| algorithm / variant | final return: IQM [95% CI] (mean) | "
            "mean over all evaluations (area under the curve): IQM [95% CI] (mean) | "
            "P(final return > scratch's) [95% CI] | steps to reach scratch final |",
            "| --- | --- | --- | --- | --- |",
        ]
        for key, r in env_res.items():
            algo, variant = key.split("/")
            scratch = env_res.get(f"{algo}/scratch")
            poi = "-" if scratch is None or variant == "scratch" else improvement_summary(r["final"], scratch["final"])
            reach = r.get("steps_to_scratch_final")
            lines.append(
                f"| {key} | {seed_summary(r['final'])} | {seed_summary(r['curve_mean'])} | {poi} | "
                f"{'not reached' if reach is None else int(reach)} |"
            )
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
