"""Throughput of every stage next to its baseline, measured in the same run; writes docs/throughput.md.

    .venv/bin/python bench/run_all.py [--quick]      (or: make bench)

Each row is one ``ma2cl bench ...`` command (printed in the table), run as a subprocess so every
measurement starts from a fresh process. Absolute numbers drift on shared machines; the ratios
(this stage / its baseline, both measured by the same command) are what to compare.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MA2CL = str(Path(sys.executable).with_name("ma2cl"))


def run(args: list[str]) -> dict:
    print("$ ma2cl " + shlex.join(args), flush=True)
    out = subprocess.run([MA2CL, *args], capture_output=True, text=True, cwd=ROOT)
    if out.returncode != 0:
        raise SystemExit(f"ma2cl {shlex.join(args)} failed:\n{out.stderr[-3000:]}")
    text = out.stdout.strip()
    return json.loads(text[text.index("{") :])


def machine() -> str:
    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        import torch

        gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    except Exception:
        gpu = "no GPU"
    return f"{os.cpu_count()} cores ({cpu}), {gpu}, Python {platform.python_version()}"


Add = Callable[..., None]
"""add(stage, what, rate, baseline name, baseline rate, ratio, command): one row of the table."""


def env_rows(add: Add, q: bool) -> None:
    steps = "500" if q else "2000"
    for env in (
        ["drones/flock", "--obs", "kin", "--act", "rpm"],
        ["drones/flock", "--obs", "kin", "--act", "pid"],
        ["drones/flock", "--obs", "rgb", "--act", "pid"],
    ):
        env_steps = "200" if "rgb" in env else steps
        cmd = ["bench", "env", *env, "--agents", "4", "--steps", env_steps, "--cpu-time", "--json"]
        r = run(cmd)
        add("env", " ".join(env), r["steps_per_s"], "bare PyBullet", r["bare_steps_per_s"], r["ratio"], cmd)
    cmd = ["bench", "env", "mamujoco/HalfCheetah-6x1", "--steps", "2000" if q else "5000", "--cpu-time", "--json"]
    r = run(cmd)
    add("env", "mamujoco/HalfCheetah-6x1", r["steps_per_s"], "raw parallel_env", r["bare_steps_per_s"], r["ratio"], cmd)


def collect_rows(add: Add, q: bool) -> None:
    for env in (["drones/flock", "--policy", "scripted"], ["mamujoco/HalfCheetah-6x1", "--policy", "random"]):
        cmd = ["bench", "collect", *env, "--episodes", "2" if q else "6"]
        r = run(cmd)
        add(
            "collect",
            f"{env[0]} (1 worker, with writing)",
            r["collect_1w_steps_per_s"],
            "stepping only",
            r["step_only_steps_per_s"],
            r["ratio_collect_to_step_only"],
            cmd,
        )
        add(
            "collect",
            f"{env[0]} (2 workers)",
            r["collect_2w_steps_per_s"],
            "1 worker",
            r["collect_1w_steps_per_s"],
            r["ratio_2w_to_1w"],
            cmd,
        )


def sample_rows(add: Add, q: bool) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        for name, env in (("state", ["drones/flock", "--obs", "kin"]), ("image", ["drones/flock", "--obs", "rgb"])):
            data = Path(tmp) / name
            subprocess.run(
                [
                    MA2CL,
                    "collect",
                    *env,
                    "--policy",
                    "scripted",
                    "--episodes",
                    "4",
                    "--episode-steps",
                    "120",
                    "--workers",
                    "2",
                    "--out",
                    str(data),
                    "--no-progress",
                ],
                check=True,
                capture_output=True,
                cwd=ROOT,
            )
            cmd = ["bench", "sample", str(data), "--seconds", "1" if q else "3"]
            r = run(cmd)
            cmd[2] = f"<{name} dataset>"
            add(
                "sample",
                f"{name} windows (t-1, t), RAM cache",
                r["cache_windows_per_s"],
                "NumPy fancy indexing",
                r["numpy_windows_per_s"],
                r["ratio_cache_to_numpy"],
                cmd,
            )
            add(
                "sample",
                f"{name} windows (t-1, t), from disk",
                r["disk_windows_per_s"],
                "NumPy fancy indexing",
                r["numpy_windows_per_s"],
                r["ratio_disk_to_numpy"],
                cmd,
            )


def pretrain_rows(add: Add, q: bool) -> None:
    cmd = ["bench", "pretrain", "--case", "all"] + (["--iters", "5"] if q else ["--iters", "15"])
    r = run(cmd)
    for case in r["results"]:
        shape = "x".join(map(str, case["obs_shape"]))
        encoder_only = case["batch"] / (case["encoder_ms"] / 1000)
        add(
            "pretrain",
            f"MA2CL update, {case['case']} N={case['n_agents']} obs {shape}, batch {case['batch']}",
            case["samples_per_s"],
            "encoder work alone",
            encoder_only,
            case["samples_per_s"] / encoder_only,
            cmd,
        )


def finetune_rows(add: Add, q: bool) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        out_json = Path(tmp) / "finetune.json"
        cmd = ["bench", "finetune", "--workers", "2", "--updates", "2" if q else "3"]
        print("$ ma2cl " + shlex.join(cmd), flush=True)
        subprocess.run([MA2CL, *cmd, "--json-out", str(out_json)], check=True, capture_output=True, cwd=ROOT)
        for case in json.loads(out_json.read_text()):
            add(
                "finetune",
                f"{case['algo']} {case['env']} (batch {case['batch']}; learner share "
                f"{100 * case['learner_share']:.0f}%)",
                case["train_sps"],
                "raw env, same workers",
                case["raw_sps"],
                case["train_sps"] / case["raw_sps"],
                cmd,
            )


def write_table(rows: list[tuple[str, ...]], out: Path, q: bool) -> None:
    lines = [
        "# Throughput of every stage",
        "",
        f"Generated by `python bench/run_all.py{' --quick' if q else ''}` on {time.strftime('%Y-%m-%d')}, "
        f"machine: {machine()}.",
        "Rates are steps, windows or samples per second; the ratio divides the "
        "stage's rate by its baseline's, both measured by the same command in the same run.",
        "",
        "| stage | what | rate /s | baseline /s | ratio | command |",
        "| --- | --- | ---: | --- | ---: | --- |",
    ]
    lines += [f"| {a} | {b} | {c} | {d} | {e} | `{f}` |" for a, b, c, d, e, f in rows]
    old = out.read_text() if out.is_file() else ""
    kept = "\n## " + old.split("\n## ", 1)[1] if "\n## " in old else ""  # the file's own sections stay
    out.write_text("\n".join(lines) + "\n" + kept)
    print("\n".join(lines))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="shorter measurements (noisier)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "throughput.md", help="Markdown file to write")
    args = ap.parse_args()
    rows: list[tuple[str, ...]] = []  # stage, what, rate, baseline, ratio, command

    def add(stage, what, rate, base_name, base, ratio, cmd):
        rows.append(
            (stage, what, f"{rate:,.0f}", f"{base_name} {base:,.0f}", f"{ratio:.2f}x", "ma2cl " + shlex.join(cmd))
        )

    for stage_rows in (env_rows, collect_rows, sample_rows, pretrain_rows, finetune_rows):
        stage_rows(add, args.quick)
    write_table(rows, args.out, args.quick)


if __name__ == "__main__":
    main()
