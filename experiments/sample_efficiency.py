"""Sample-efficiency study: does an MA2CL encoder help online RL?

For each environment: collect a dataset, pretrain one MA2CL encoder per algorithm (``mlp`` for
MAPPO, ``mat`` for MAT), then fine-tune each algorithm from scratch, from the pretrained encoder,
and from scratch with the online MA2CL auxiliary loss, over several seeds. Writes per-run
directories, ``curves_<env>.png`` (mean and 95% t-interval of the evaluation return) and
``results.json`` / ``results.md`` (final returns, and the steps each variant needs to reach the
from-scratch final return).

    python experiments/sample_efficiency.py --out runs/sample_efficiency --steps 200000 --seeds 0 1 2

Every stage is the ``ma2cl`` job of the same name called from Python (the printed commands repeat it).
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import time
from pathlib import Path

import numpy as np

from ma2cl.core.config import parse
from ma2cl.core.runs import read_metrics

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


def t_interval(values: np.ndarray) -> float:
    """Half-width of the 95% Student-t interval of the mean (0 for one value)."""
    n = len(values)
    if n < 2:
        return 0.0
    t95 = {2: 12.706, 3: 4.303, 4: 3.182, 5: 2.776, 6: 2.571, 7: 2.447, 8: 2.365, 9: 2.306, 10: 2.262}
    return t95.get(n, 1.96) * float(np.std(values, ddof=1)) / math.sqrt(n)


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
                    "ci95": [t_interval(values[:, i]) for i in range(n)],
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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    algos = sorted({k.split("/")[0] for k in env_res})
    fig, axes = plt.subplots(1, len(algos), figsize=(5 * len(algos), 3.6), squeeze=False)
    for ax, algo in zip(axes[0], algos):
        for key, r in env_res.items():
            if not key.startswith(algo + "/"):
                continue
            s, m, c = np.array(r["steps"]), np.array(r["mean"]), np.array(r["ci95"])
            ax.plot(s, m, label=key.split("/")[1])
            ax.fill_between(s, m - c, m + c, alpha=0.2)
        ax.set_title(f"{env_id} - {algo.upper()}")
        ax.set_xlabel("environment steps")
        ax.set_ylabel("evaluation return")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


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
            "| algorithm / variant | final return (mean +- 95% CI) | "
            "mean over all evaluations (area under the curve, mean +- 95% CI) | steps to reach scratch final |",
            "| --- | --- | --- | --- |",
        ]
        for key, r in env_res.items():
            fin, auc = np.array(r["final"]), np.array(r["curve_mean"])
            reach = r.get("steps_to_scratch_final")
            lines.append(
                f"| {key} | {fin.mean():.1f} +- {t_interval(fin):.1f} | {auc.mean():.1f} +- {t_interval(auc):.1f} | "
                f"{'not reached' if reach is None else int(reach)} |"
            )
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
