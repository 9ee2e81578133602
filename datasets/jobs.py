"""Dataset jobs: ``ma2cl info DIR`` (summary) and ``ma2cl export`` (LeRobot v3 / HF parquet, and back)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from ma2cl.core.errors import UserError
from ma2cl.datasets.format import SPLITS, split_of_seeds


@dataclass
class InfoConfig:
    """Summarise a dataset directory: episodes, steps, agents, spec, sizes, return statistics, and the behaviour
    policy that made it with its mean return (``behaviour``)."""

    path: tyro.conf.Positional[Path]
    """Dataset directory."""
    json: bool = False
    """Print the summary as JSON instead of text."""


def summarise(path: Path) -> dict:
    """The summary ``ma2cl info`` prints (JSON-able)."""
    from ma2cl.datasets.reader import open_dataset

    ds = open_dataset(path)
    ret, length = ds.episode_return, ds.episode_length

    def stats(a):
        if len(a) == 0:
            return None
        return {"mean": float(a.mean()), "std": float(a.std()), "min": float(a.min()), "max": float(a.max())}

    split = split_of_seeds(ds.episode_seed)
    return {
        "path": str(ds.path),
        "env_id": ds.spec.env_id,
        "episodes": ds.n_episodes,
        "steps": ds.n_steps,
        "n_agents": ds.spec.n_agents,
        "obs_kind": ds.spec.obs_kind,
        "obs_shape": list(ds.spec.obs_shape),
        "act_kind": ds.spec.act_kind,
        "act_size": ds.spec.act_size,
        "labels": sorted(ds.spec.labels),
        "episode_index_max": int(ds.episode_index.max()) if ds.n_episodes else None,
        "splits": {name: int((split == i).sum()) for name, i in SPLITS.items()},
        "return": stats(ret),
        "length": stats(length.astype(np.float64)),
        "shards": [{"file": p.name, "bytes": p.stat().st_size, "steps": n} for p, n in zip(ds.shards, ds.shard_steps)],
        "bytes": int(sum(p.stat().st_size for p in ds.shards)),
        "policy": ds.meta.get("policy"),
        "behaviour": ds.behaviour(),
        "created": ds.manifest.get("created"),
        "spec": ds.spec.to_json(),
    }


def info(cfg: InfoConfig) -> dict:
    s = summarise(cfg.path)
    if cfg.json:
        print(json.dumps(s, indent=2))
        return s
    r = s["return"]
    print(f"{s['path']}: {s['env_id']}, {s['episodes']} episodes, {s['steps']} steps, {s['n_agents']} agents")
    print(
        f"  obs {s['obs_kind']} {tuple(s['obs_shape'])}, actions {s['act_kind']} {s['act_size']}, "
        f"labels {', '.join(s['labels']) or '-'}"
    )
    print(f"  splits train/val/test: {s['splits']['train']}/{s['splits']['val']}/{s['splits']['test']}")
    if r:
        print(
            f"  return mean {r['mean']:.4g} std {r['std']:.4g} min {r['min']:.4g} max {r['max']:.4g}; "
            f"length mean {s['length']['mean']:.1f}"
        )
    print(f"  {len(s['shards'])} shard(s), {s['bytes'] / 1e6:.2f} MB")
    print(f"  behaviour: {describe_behaviour(s['behaviour'])}")
    return s


def describe_behaviour(behaviour: dict) -> str:
    """One line for ``ma2cl info``: 'run /runs/hc (checkpoint step 30000), mean return 812.3'."""
    policy, mean = behaviour["policy"], behaviour["mean_return"]
    if policy is None:
        what = "policy unknown (not recorded)"
    elif isinstance(policy, dict):
        what = str(policy.get("name", "?"))
        source = policy.get("run_dir") or policy.get("run")
        details = [str(source)] if source else []
        if policy.get("step") is not None:
            details.append(f"checkpoint step {policy['step']}")
        details += [f"{k} {v}" for k, v in policy.items() if k not in ("name", "run_dir", "run", "step", "checkpoint")]
        what += f" ({', '.join(details)})" if details else ""
    else:
        what = str(policy)
    return what + (f", mean return {mean:.4g}" if mean is not None else ", no episodes")


@dataclass
class ExportConfig:
    """Export a native dataset to LeRobot v3 or Hugging Face parquet, or import one back (--to native).

    Nothing here touches the network: push an export later (see docs/dataset-format.md, Exports).
    """

    path: tyro.conf.Positional[Path]
    """Source directory: a native dataset (--to lerobot/hf), or an export of one (--to native)."""
    to: Literal["lerobot", "hf", "native"] = "lerobot"
    """Target format: lerobot (LeRobot v3.0, PNG images), hf (parquet + dataset card) or native (HDF5)."""
    out: Path = Path("data/export")
    """Output directory; must not exist or be empty (an export never overwrites)."""
    source: Annotated[Literal["auto", "lerobot", "hf"], tyro.conf.arg(name="from")] = "auto"
    """With --to native, the source kind: auto detects hf (ma2cl.json with format ma2cl-hf-export) or
    lerobot (meta/info.json)."""
    repo_id: str = "local/ma2cl"
    """Dataset id recorded in the export (LeRobot repo_id, dataset card title); nothing is uploaded."""
    progress: bool = True
    """Show a progress bar (a log line every 10 s off a terminal)."""


def source_kind(path: Path) -> str:
    """'hf' or 'lerobot' for an export directory (UserError naming what was looked for otherwise)."""
    from ma2cl.datasets.export_hf import is_hf_export
    from ma2cl.datasets.export_lerobot import is_lerobot_export

    if is_hf_export(path):
        return "hf"
    if is_lerobot_export(path):
        return "lerobot"
    raise UserError(
        f"{path}: not an export (expected ma2cl.json of an HF export, or meta/info.json of a LeRobot "
        f"dataset); pass --from lerobot or --from hf to say which"
    )


def export(cfg: ExportConfig) -> dict:
    """Run one export or import; returns a summary (format, out, episodes, steps, bytes)."""
    if cfg.to == "native":
        kind = source_kind(cfg.path) if cfg.source == "auto" else cfg.source
        if kind == "hf":
            from ma2cl.datasets.export_hf import import_hf

            summary = import_hf(cfg.path, cfg.out, show_progress=cfg.progress)
        else:
            from ma2cl.datasets.export_lerobot import import_lerobot

            summary = import_lerobot(cfg.path, cfg.out, show_progress=cfg.progress)
    else:
        if cfg.source != "auto":
            raise UserError(
                f"--from {cfg.source}: only used with --to native (the source of --to {cfg.to} is a native dataset)"
            )
        if cfg.to == "hf":
            from ma2cl.datasets.export_hf import export_hf

            summary = export_hf(cfg.path, cfg.out, repo_id=cfg.repo_id, show_progress=cfg.progress)
        else:
            from ma2cl.datasets.export_lerobot import export_lerobot

            summary = export_lerobot(cfg.path, cfg.out, repo_id=cfg.repo_id, show_progress=cfg.progress)
    size = summary.get("bytes")
    print(
        f"{cfg.path} -> {summary['out']} ({cfg.to}): {summary['episodes']} episodes, {summary['steps']} steps"
        + (f", {size / 1e6:.2f} MB" if size is not None else "")
    )
    return summary
