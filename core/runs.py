"""Run directories, shared by every job.

Layout::

    RUN/config.json                 fully resolved job config (loadable with --config)
    RUN/metrics.jsonl               one JSON object per logged step
    RUN/machine.json                the machine of each start of the job (a resume appends one): CPU, the CPU
                                    instruction set torch dispatches to, torch and Python versions
    RUN/tb/                         TensorBoard event files (same scalars)
    RUN/checkpoints/<step>/         one checkpoint, written atomically
        <module>.safetensors        weights of each named module (e.g. encoder, objective, policy)
        <module>.json               the module's own description (architecture, observation spec)
        training_state/optimizer_<name>.safetensors + .json, scheduler_<name>.json,
                       rng.safetensors + rng.json, state.json (step and job-specific state)
    RUN/checkpoints/last            symlink to the newest complete checkpoint

Nothing is ever unpickled: tensors are safetensors, everything else JSON.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from ma2cl.core.config import from_dict, save_json, to_dict
from ma2cl.core.errors import UserError
from ma2cl.core.jsonio import read_json, write_json
from ma2cl.core.seeding import rng_state, set_rng_state

CHECKPOINTS = "checkpoints"
DATASET_MANIFEST = "manifest.json"
"""What marks a dataset directory (``ma2cl.datasets.format.MANIFEST``): a run never writes into one."""
MACHINE = "machine.json"
"""A run's record of the machine of each of its starts (:func:`machine`)."""
LAST = "last"


# ----------------------------------------------------------------------------- optimiser state


def optimizer_state_to_files(state: dict) -> tuple[dict[str, torch.Tensor], dict]:
    """Split ``optimizer.state_dict()`` into tensors (safetensors) and JSON metadata."""
    tensors: dict[str, torch.Tensor] = {}
    meta_state: dict[str, dict] = {}
    for pid, entries in state["state"].items():
        meta_entries = {}
        for name, value in entries.items():
            if torch.is_tensor(value):
                tensors[f"{pid}.{name}"] = value.detach().clone().contiguous().cpu()
                meta_entries[name] = {"tensor": f"{pid}.{name}"}
            else:
                meta_entries[name] = {"value": value}
        meta_state[str(pid)] = meta_entries
    return tensors, {"param_groups": state["param_groups"], "state": meta_state}


def optimizer_state_from_files(tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    state = {}
    for pid, entries in meta["state"].items():
        state[int(pid)] = {name: tensors[e["tensor"]] if "tensor" in e else e["value"] for name, e in entries.items()}
    return {"state": state, "param_groups": meta["param_groups"]}


# ----------------------------------------------------------------------------- checkpoints


@dataclass
class Checkpoint:
    """What a job saves: named modules, optimisers, schedulers and job state (JSON)."""

    step: int
    modules: dict[str, torch.nn.Module]
    optimizers: dict[str, torch.optim.Optimizer]
    schedulers: dict[str, Any]
    state: dict
    module_meta: dict[str, dict] | None = None


def save_checkpoint(
    run: Path, ckpt: Checkpoint, np_rng: np.random.Generator | None = None, keep: int | None = None
) -> Path:
    """Write ``RUN/checkpoints/<step>`` atomically and point ``last`` at it."""
    root = Path(run) / CHECKPOINTS
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"{ckpt.step:09d}"
    tmp = root / f".tmp-{ckpt.step:09d}"
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / "training_state").mkdir(parents=True)
    for name, module in ckpt.modules.items():
        sd = {k: v.detach().contiguous().cpu() for k, v in module.state_dict().items()}
        save_file(sd, str(tmp / f"{name}.safetensors"))
        if ckpt.module_meta and name in ckpt.module_meta:
            write_json(tmp / f"{name}.json", ckpt.module_meta[name])
    ts = tmp / "training_state"
    for name, opt in ckpt.optimizers.items():
        tensors, meta = optimizer_state_to_files(opt.state_dict())
        save_file(tensors, str(ts / f"optimizer_{name}.safetensors"))
        write_json(ts / f"optimizer_{name}.json", meta)
    for name, sched in ckpt.schedulers.items():
        write_json(ts / f"scheduler_{name}.json", sched.state_dict())
    rng_meta, rng_tensors = rng_state(np_rng)
    save_file(rng_tensors, str(ts / "rng.safetensors"))
    write_json(ts / "rng.json", rng_meta)
    write_json(ts / "state.json", {"step": ckpt.step, **ckpt.state})
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    link_tmp = root / f".{LAST}.tmp"
    if link_tmp.is_symlink() or link_tmp.exists():
        link_tmp.unlink()
    link_tmp.symlink_to(final.name)
    os.replace(link_tmp, root / LAST)
    if keep is not None:
        done = sorted(p for p in root.iterdir() if p.is_dir() and p.name.isdigit())
        for old in done[:-keep]:
            shutil.rmtree(old)
    return final


def nonfinite_keys(module: torch.nn.Module) -> list[str]:
    """The state-dict keys of ``module``'s floating-point tensors that hold a NaN or infinite entry (checked before
    a checkpoint is written: NaN weights never replace a good ``last``)."""
    return [k for k, v in module.state_dict().items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]


def last_checkpoint(run: Path) -> Path | None:
    link = Path(run) / CHECKPOINTS / LAST
    if not link.exists():
        return None
    return link.resolve()


BEST = "best"
"""``RUN/checkpoints/best``: the checkpoint with the best evaluation return logged at its step."""


def checkpoint_returns(run: Path) -> list[dict]:
    """Every checkpoint of ``run``, by step: {step, checkpoint (directory), eval_return (the run's
    ``eval/mean_return`` logged at that step; None if it has none)}."""
    run = Path(run)
    root = run / CHECKPOINTS
    if not root.is_dir():
        raise UserError(f"{run}: no {CHECKPOINTS}/ (expected a run directory written by 'ma2cl finetune')")
    evals = {}
    for row in read_metrics(run):
        value = row.get("eval/mean_return")
        if isinstance(value, (int, float)) and math.isfinite(value):
            evals[int(row["step"])] = float(value)  # the last row of a step wins (as after a resume)
    dirs = sorted((int(p.name), p) for p in root.iterdir() if p.is_dir() and p.name.isdigit())
    return [{"step": s, "checkpoint": str(p), "eval_return": evals.get(s)} for s, p in dirs]


def best_checkpoint(checkpoints: list[dict]) -> dict:
    """The entry of :func:`checkpoint_returns` with the best eval return (the later one on a tie); a UserError
    when none has an evaluation at its step."""
    rated = [c for c in checkpoints if c["eval_return"] is not None]
    if not rated:
        raise UserError(
            f"no checkpoint has an evaluation at its step (eval/mean_return in metrics.jsonl at steps "
            f"{[c['step'] for c in checkpoints]}); train with --eval-every dividing --checkpoint-every"
        )
    return max(rated, key=lambda c: (c["eval_return"], c["step"]))


def checkpoint_dir(path: Path) -> Path:
    """``RUN/checkpoints/STEP`` with STEP as a plain number (``checkpoints/28000``) -> the checkpoint's directory,
    whose name is the step in 9 digits (``checkpoints/000028000``); ``RUN/checkpoints/best`` -> the checkpoint
    with the best ``eval/mean_return`` at its step (:func:`best_checkpoint`); any other path as it is."""
    path = Path(path)
    if path.exists() or path.parent.name != CHECKPOINTS:
        return path
    if path.name.isdigit():
        padded = path.parent / f"{int(path.name):09d}"
        if padded.is_dir():
            return padded
    if path.name == BEST and path.parent.is_dir():
        try:
            return Path(best_checkpoint(checkpoint_returns(path.parent.parent))["checkpoint"])
        except UserError as e:
            raise UserError(f"{path}: {e}") from None
    return path


def resolve_checkpoint(path: Path) -> Path:
    """Accept a run directory, its checkpoints folder, or one checkpoint directory (``checkpoints/STEP`` with the
    step as a plain number too)."""
    path = checkpoint_dir(path)
    if (path / CHECKPOINTS / LAST).exists():
        return (path / CHECKPOINTS / LAST).resolve()
    if (path / LAST).exists():
        return (path / LAST).resolve()
    if (path / "training_state").is_dir():
        return path
    raise UserError(f"{path}: no checkpoint found (expected a run directory with {CHECKPOINTS}/{LAST})")


def read_tensors(path: Path) -> dict[str, torch.Tensor]:
    """The tensors of a safetensors file; a UserError names the file when it is missing or not valid."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: file not found")
    try:
        return load_file(str(path))
    except Exception as e:  # safetensors raises its own error type (and OSError) for garbled or truncated files
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise UserError(
            f"{path}: not a valid safetensors file ({reason}); the checkpoint is damaged or was not written by ma2cl"
        ) from None


def load_module(ckpt_dir: Path, name: str, module: torch.nn.Module, strict: bool = True) -> None:
    f = Path(ckpt_dir) / f"{name}.safetensors"
    if not f.is_file():
        raise UserError(f"{f}: weights file not found (checkpoint has no module '{name}')")
    sd = read_tensors(f)
    try:
        module.load_state_dict(sd, strict=strict)
    except RuntimeError as e:
        raise UserError(
            f"{f}: weights do not fit the model: {str(e).splitlines()[0]} (expected the same architecture and sizes)"
        ) from None


def load_checkpoint(ckpt_dir: Path, ckpt: Checkpoint, np_rng: np.random.Generator | None = None) -> dict:
    """Load into the modules/optimisers/schedulers of ``ckpt``; restore RNGs; return job state."""
    ckpt_dir = Path(ckpt_dir)
    for name, module in ckpt.modules.items():
        load_module(ckpt_dir, name, module)
    ts = ckpt_dir / "training_state"
    for name, opt in ckpt.optimizers.items():
        tensors = read_tensors(ts / f"optimizer_{name}.safetensors")
        opt.load_state_dict(optimizer_state_from_files(tensors, read_json(ts / f"optimizer_{name}.json")))
    for name, sched in ckpt.schedulers.items():
        sched.load_state_dict(read_json(ts / f"scheduler_{name}.json"))
    set_rng_state(read_json(ts / "rng.json"), read_tensors(ts / "rng.safetensors"), np_rng)
    return read_json(ts / "state.json")


# ----------------------------------------------------------------------------- run directory


class RunDir:
    """A job's output directory: config, metrics (JSONL + TensorBoard), checkpoints."""

    def __init__(
        self,
        path: Path,
        config: Any,
        resume: bool = False,
        tensorboard: bool = True,
        ignore_on_resume: tuple[str, ...] = ("resume", "steps", "out"),
    ):
        self.path = Path(path)
        self.resume = resume
        cfg_file = self.path / "config.json"
        if (self.path / DATASET_MANIFEST).exists():
            raise UserError(
                f"--out {self.path}: is a dataset directory (it has {DATASET_MANIFEST}); "
                f"write the run into another directory"
            )
        if resume:
            if not cfg_file.is_file():
                raise UserError(f"--resume: {cfg_file} not found (nothing to resume; drop --resume to start)")
            saved = read_json(cfg_file)
            if dataclasses.is_dataclass(config):  # may be saved in an older layout: compare in the current one
                saved = to_dict(from_dict(type(config), saved, str(cfg_file)))
            now = to_dict(config)
            diff = [k for k in now if k not in ignore_on_resume and saved.get(k) != now[k]]
            if diff:
                raise UserError(
                    f"--resume: {cfg_file} differs from this command in {diff}; "
                    f"resume with the same options (or --config {cfg_file})"
                )
        elif self.path.exists() and any(self.path.iterdir()):
            if (self.path / CHECKPOINTS).exists() or cfg_file.exists():
                raise UserError(
                    f"--out {self.path}: already holds a run; pass --resume to continue it or choose another directory"
                )
        self.path.mkdir(parents=True, exist_ok=True)
        save_json(config, cfg_file)
        starts = read_json(self.path / MACHINE) if resume and (self.path / MACHINE).is_file() else []
        write_json(self.path / MACHINE, [*starts, machine()])
        self._metrics = open(self.path / "metrics.jsonl", "a")
        self._tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(self.path / "tb"))

    def log(self, step: int, **metrics: float | str) -> None:
        """One row of ``metrics.jsonl`` (and TensorBoard); a NaN or infinite value is written as ``null``,
        since bare ``NaN`` is not JSON."""
        row: dict[str, float | str | None] = {"step": int(step)}
        for k, v in metrics.items():
            value = v if isinstance(v, str) else float(v)
            finite = isinstance(value, str) or math.isfinite(value)
            row[k] = value if finite else None
            if self._tb is not None and isinstance(value, float) and finite:
                self._tb.add_scalar(k, value, step)
        self._metrics.write(json.dumps(row, allow_nan=False) + "\n")
        self._metrics.flush()

    def last_checkpoint(self) -> Path | None:
        return last_checkpoint(self.path)

    def truncate_metrics(self, step: int) -> None:
        """On resume: drop metric rows logged after the checkpoint being resumed (``step``; -1 for a run with no
        checkpoint, which starts over), in ``metrics.jsonl`` and in TensorBoard (a new event file whose
        ``purge_step`` makes TensorBoard discard the later events)."""
        self._metrics.close()
        f = self.path / "metrics.jsonl"
        rows = [ln for ln in f.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= step]
        f.write_text("".join(r + "\n" for r in rows))
        self._metrics = open(f, "a")
        if self._tb is not None:
            from torch.utils.tensorboard import SummaryWriter

            self._tb.close()
            self._tb = SummaryWriter(str(self.path / "tb"), purge_step=step + 1)

    def close(self) -> None:
        self._metrics.close()
        if self._tb is not None:
            self._tb.close()


def machine() -> dict[str, str]:
    """What makes a run's numbers bit-for-bit repeatable: the CPU, the instruction set torch's kernels dispatch
    to (runs on AVX2 and on AVX-512 CPUs round differently: MAT's runs on HalfCheetah diverge before their first
    evaluation), torch's and Python's versions."""
    import platform

    cpu = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        names = [ln.split(":", 1)[1].strip() for ln in cpuinfo.read_text().splitlines() if ln.startswith("model name")]
        cpu = names[0] if names else cpu
    capability = torch.backends.cpu.get_cpu_capability()
    return {"cpu": cpu, "cpu_capability": capability, "torch": torch.__version__, "python": platform.python_version()}


def read_metrics(run: Path) -> list[dict]:
    f = Path(run) / "metrics.jsonl"
    if not f.is_file():
        raise UserError(f"{f}: not found (expected a run directory)")
    return [json.loads(ln) for ln in f.read_text().splitlines() if ln.strip()]


def trained_seconds(run: Path) -> float:
    """The seconds a run has trained, summed over its starts: the last ``perf/wall_s`` of its metrics (written by
    fine-tuning); 0 for a run without one."""
    rows = read_metrics(run) if (Path(run) / "metrics.jsonl").is_file() else []
    return max((float(r["perf/wall_s"]) for r in rows if "perf/wall_s" in r), default=0.0)
