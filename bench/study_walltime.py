"""Wall time of a study with the seeds of each fine-tuning configuration batched into one process
(``ma2cl finetune --seeds``, the runner's default) against one process per seed (``--no-batch-seeds``, how
studies ran before), measured one after the other in this command on the same machine.

    .venv/bin/python bench/study_walltime.py experiments/studies/cheetah6x1-small.toml --steps 40000 \
        --out runs/bench/study-walltime --json-out runs/bench/study-walltime.json

The spec is run as it is except for the fine-tuning budget (``--steps``, which its ``--eval-every`` must
divide, so evaluation keeps its share of the work). Collection and pretraining run once, in the batched
study; the one-process-per-seed study starts from copies of their outputs, so the two differ only in the
fine-tuning stage. Both use the runner's default number of slots (CPUs // the spec's cpus per run).
Printed: each stage's seconds and the ratio (one process per seed) / (batched) of the fine-tuning stage and of
the whole study.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from ma2cl.core.errors import UserError
from ma2cl.study.spec import spec_data

MA2CL = str(Path(sys.executable).with_name("ma2cl"))


def reduced_spec(spec: Path, steps: int) -> dict:
    """The spec's table (its ``extends`` resolved) with every fine-tuning run's ``--steps`` set to ``steps``."""
    data = spec_data(spec)
    args = list(data.get("finetune", {}).get("args", []))
    for flag in ("--steps", "--eval-every"):
        if flag not in args[:-1]:
            raise UserError(f"{spec}: [finetune] args have no {flag} VALUE (expected both)")
    i = args.index("--steps")
    every = int(args[args.index("--eval-every") + 1])
    if steps <= 0 or steps % every:
        raise UserError(f"--steps {steps}: expected a positive multiple of the spec's --eval-every {every}")
    args[i + 1] = str(steps)
    data["finetune"] = {**data["finetune"], "args": args}
    return data


def timed_study(spec: Path, out: Path, stages: list[str], batch: bool) -> float:
    """Seconds of one ``ma2cl study`` command (without the report); a failed study raises."""
    argv = [MA2CL, "study", str(spec), "--out", str(out), "--stages", *stages, "--no-report"]
    argv += [] if batch else ["--no-batch-seeds"]
    print("$ " + " ".join(argv[1:]), flush=True)
    t0 = time.perf_counter()
    rc = subprocess.run(argv).returncode
    if rc:
        raise UserError(f"{' '.join(argv[1:])} failed (exit {rc}); its logs are in {out / 'logs'}")
    return time.perf_counter() - t0


def copy_inputs(src: Path, dst: Path) -> None:
    """The collection and pretraining outputs of study ``src``, and their done markers, into ``dst``."""
    for stage in ("train", "collect", "pretrain"):
        if (src / stage).is_dir():
            shutil.copytree(src / stage, dst / stage, symlinks=True)
    done = dst / ".study" / "done"
    done.mkdir(parents=True, exist_ok=True)
    for marker in (src / ".study" / "done").glob("*.json"):
        if not marker.name.startswith("finetune__"):
            shutil.copy2(marker, done / marker.name)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("spec", type=Path)
    ap.add_argument("--steps", type=int, required=True, help="fine-tuning steps per run")
    ap.add_argument("--out", type=Path, required=True, help="a new directory for the two studies")
    ap.add_argument("--json-out", type=Path)
    a = ap.parse_args(argv)
    if a.out.exists():
        raise UserError(f"--out {a.out}: already exists (expected a new directory)")
    data = reduced_spec(a.spec, a.steps)
    a.out.mkdir(parents=True)
    spec = a.out / "spec.json"
    spec.write_text(json.dumps(data, indent=2))
    batched, separate = a.out / "batched", a.out / "separate"
    prep = timed_study(spec, batched, ["collect", "pretrain"], batch=True)
    after = timed_study(spec, batched, ["finetune"], batch=True)
    copy_inputs(batched, separate)
    before = timed_study(spec, separate, ["finetune"], batch=False)
    result = {
        "spec": str(a.spec),
        "finetune_steps": a.steps,
        "collect_pretrain_s": round(prep, 1),
        "finetune_batched_s": round(after, 1),
        "finetune_separate_s": round(before, 1),
        "finetune_speedup": round(before / after, 3),
        "study_batched_s": round(prep + after, 1),
        "study_separate_s": round(prep + before, 1),
        "study_speedup": round((prep + before) / (prep + after), 3),
    }
    print(json.dumps(result, indent=2))
    if a.json_out:
        a.json_out.parent.mkdir(parents=True, exist_ok=True)
        a.json_out.write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    try:
        main()
    except UserError as e:
        sys.exit(f"error: {e}")
