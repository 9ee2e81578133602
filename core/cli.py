"""The ``ma2cl`` command line: one console script, one subcommand per job.

Each job is a config dataclass plus a function taking it, in the stage folder that owns the job;
the same function is what Python callers use (e.g. ``ma2cl.collect.collector.collect(cfg)``).
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable

from ma2cl.core.errors import UserError

# name -> (module, config class, function, one-line help)
JOBS: dict[str, tuple[str, str, str, str]] = {
    "collect": (
        "ma2cl.collect.collector",
        "CollectConfig",
        "collect",
        "Collect joint multi-agent trajectories into a dataset directory.",
    ),
    "info": ("ma2cl.datasets.jobs", "InfoConfig", "info", "Summarise a dataset directory."),
    "export": (
        "ma2cl.datasets.jobs",
        "ExportConfig",
        "export",
        "Export a dataset to LeRobot v3 or Hugging Face parquet (or import one back).",
    ),
    "pretrain": (
        "ma2cl.pretrain.train",
        "PretrainConfig",
        "pretrain",
        "Pretrain an observation encoder on a dataset with a registered objective (--objective).",
    ),
    "probe": (
        "ma2cl.pretrain.probe",
        "ProbeConfig",
        "probe",
        "Linear-probe frozen encoders against the dataset's labels.",
    ),
    "finetune": (
        "ma2cl.finetune.train",
        "FinetuneConfig",
        "finetune",
        "Train a registered RL algorithm (--algo) online, optionally from a pretrained encoder.",
    ),
    "eval": ("ma2cl.finetune.evaluate", "EvalConfig", "evaluate", "Evaluate a trained policy run."),
    "tiers": (
        "ma2cl.finetune.tiers",
        "TiersConfig",
        "tiers",
        "List a run's checkpoints with their eval returns; pick the expert and medium data tiers.",
    ),
    "plot": ("ma2cl.finetune.plot", "PlotConfig", "plot", "Plot learning curves of runs as PNG."),
    "study": (
        "ma2cl.study.runner",
        "StudyConfig",
        "run_study",
        "Run a study spec: a grid of collect, pretrain, fine-tune and probe jobs, resumable, locally or on Ray.",
    ),
    "demo": (
        "ma2cl.core.demo",
        "DemoConfig",
        "demo",
        "Run the whole pipeline on a small default: collect, pretrain, probe, fine-tune, eval.",
    ),
}

BENCHES: dict[str, tuple[str, str, str, str]] = {
    "env": ("ma2cl.bench.env", "EnvBenchConfig", "bench_env", "Environment steps/s next to a bare simulator loop."),
    "collect": (
        "ma2cl.bench.collect",
        "CollectBenchConfig",
        "bench_collect",
        "Collection (with writing) steps/s next to stepping alone; 1 vs 2 workers.",
    ),
    "sample": (
        "ma2cl.bench.sample",
        "SampleBenchConfig",
        "bench_sample",
        "Window sampling rate next to NumPy fancy indexing over the same arrays.",
    ),
    "pretrain": (
        "ma2cl.bench.pretrain",
        "PretrainBenchConfig",
        "bench_pretrain",
        "Pretraining update throughput; objective overhead over the encoder alone.",
    ),
    "finetune": (
        "ma2cl.bench.finetune",
        "FinetuneBenchConfig",
        "bench_finetune",
        "Fine-tuning steps/s next to the raw environment with the same workers.",
    ),
}


def _usage(table: dict, prog: str) -> str:
    width = max(len(k) for k in table)
    lines = [f"usage: {prog} <command> [options]   ({prog} <command> --help for its options)", "", "commands:"]
    lines += [f"  {k:<{width}}  {v[3]}" for k, v in table.items()]
    return "\n".join(lines)


def _run(table: dict, name: str, args: list[str], prog: str):
    from ma2cl.core.config import parse

    module_name, cls_name, fn_name, help_line = table[name]
    module = importlib.import_module(module_name)
    cfg = parse(getattr(module, cls_name), args, prog=prog, description=help_line)
    return getattr(module, fn_name)(cfg)


def _dispatch(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage(JOBS | {"bench": ("", "", "", "Benchmarks: " + ", ".join(BENCHES))}, "ma2cl"))
        return 0 if argv else 2
    if argv[0] in ("-V", "--version"):
        from ma2cl import __version__

        print(f"ma2cl {__version__}")
        return 0
    name, rest = argv[0], argv[1:]
    if name == "bench":
        if not rest or rest[0] in ("-h", "--help"):
            print(_usage(BENCHES, "ma2cl bench"))
            return 0 if rest else 2
        if rest[0] not in BENCHES:
            raise UserError(f"unknown benchmark '{rest[0]}': expected one of {', '.join(BENCHES)}")
        _run(BENCHES, rest[0], rest[1:], f"ma2cl bench {rest[0]}")
        return 0
    if name not in JOBS:
        raise UserError(f"unknown command '{name}': expected one of {', '.join(list(JOBS) + ['bench'])}")
    _run(JOBS, name, rest, f"ma2cl {name}")
    return 0


def step_window(text: str) -> tuple[int, int]:
    """An argparse type for a window of steps: ``"A-B"`` -> (A, B), A <= B (both ends included where used)."""
    import argparse

    try:
        low, high = (int(x) for x in text.split("-"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a window of steps A-B, e.g. 300000-1000000") from None
    if low > high:
        raise argparse.ArgumentTypeError(f"{text!r}: the window's start is after its end")
    return low, high


def exit_code(run: Callable[[], int | None], prog: str) -> int:
    """Run ``run`` as a command named ``prog``: a UserError is one line on stderr (2), Ctrl-C says so (130)."""
    try:
        return run() or 0
    except UserError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into a command that stopped reading (e.g. head)
        sys.stderr.close()
        return 0


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    sys.exit(exit_code(lambda: _dispatch(args), "ma2cl"))


if __name__ == "__main__":
    main()
