"""Dataset jobs: ``ma2cl info DIR`` (summary) and ``ma2cl export`` (LeRobot v3 / HF parquet, and back)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

from ma2cl.core.errors import UserError
from ma2cl.datasets.format import SPLITS, split_of_seeds


@dataclass
class InfoConfig:
    """Summarise a dataset directory: episodes, steps, agents, spec, sizes, return statistics."""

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
        "path": str(ds.path), "env_id": ds.spec.env_id, "episodes": ds.n_episodes, "steps": ds.n_steps,
        "n_agents": ds.spec.n_agents, "obs_kind": ds.spec.obs_kind, "obs_shape": list(ds.spec.obs_shape),
        "act_kind": ds.spec.act_kind, "act_size": ds.spec.act_size, "labels": sorted(ds.spec.labels),
        "episode_index_max": int(ds.episode_index.max()) if ds.n_episodes else None,
        "splits": {name: int((split == i).sum()) for name, i in SPLITS.items()},
        "return": stats(ret), "length": stats(length.astype(np.float64)),
        "shards": [{"file": p.name, "bytes": p.stat().st_size, "steps": n} for p, n in zip(ds.shards, ds.shard_steps)],
        "bytes": int(sum(p.stat().st_size for p in ds.shards)),
        "policy": ds.meta.get("policy"), "created": ds.manifest.get("created"),
        "spec": ds.spec.to_json(),
    }


def info(cfg: InfoConfig) -> dict:
    s = summarise(cfg.path)
    if cfg.json:
        print(json.dumps(s, indent=2))
        return s
    r = s["return"]
    print(f"{s['path']}: {s['env_id']}, {s['episodes']} episodes, {s['steps']} steps, {s['n_agents']} agents")
    print(f"  obs {s['obs_kind']} {tuple(s['obs_shape'])}, actions {s['act_kind']} {s['act_size']}, "
          f"labels {', '.join(s['labels']) or '-'}")
    print(f"  splits train/val/test: {s['splits']['train']}/{s['splits']['val']}/{s['splits']['test']}")
    if r:
        print(f"  return mean {r['mean']:.4g} std {r['std']:.4g} min {r['min']:.4g} max {r['max']:.4g}; "
              f"length mean {s['length']['mean']:.1f}")
    print(f"  {len(s['shards'])} shard(s), {s['bytes'] / 1e6:.2f} MB; policy {s['policy']}")
    return s


@dataclass
class ExportConfig:
    """Export a native dataset to LeRobot v3 or Hugging Face parquet, or import one back (--to native)."""

    path: tyro.conf.Positional[Path]
    """Source directory (a native dataset, or a LeRobot / HF export with --to native)."""
    to: Literal["lerobot", "hf", "native"] = "lerobot"
    """Target format."""
    out: Path = Path("data/export")
    """Output directory."""
    repo_id: str = "local/ma2cl"
    """Dataset id recorded in the export (LeRobot repo_id; nothing is uploaded)."""


def export(cfg: ExportConfig) -> None:
    """Not implemented yet: LeRobot v3 / HF parquet exports and their import back."""
    from ma2cl.core.errors import NotAvailableError

    raise NotAvailableError(f"ma2cl export --to {cfg.to}: not available in this version of ma2cl yet")
