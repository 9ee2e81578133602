"""``ma2cl bench sample DIR``: window sampling rate next to NumPy fancy indexing over the same arrays."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

from ma2cl.core.jsonio import write_json
from ma2cl.datasets.reader import open_dataset


@dataclass
class SampleBenchConfig:
    """Windows/s of WindowDataset.sample (RAM cache and from disk) next to plain NumPy fancy indexing."""

    path: tyro.conf.Positional[Path]
    """Dataset directory."""
    k: int = 1
    """Window length minus one (t-k..t)."""
    batch: int = 256
    """Windows per batch."""
    seconds: float = 3.0
    """Time per measurement."""
    fields: tuple[str, ...] = ("obs", "actions")
    """Fields sampled."""
    seed: int = 0
    """Sampling seed."""
    out: Path | None = None
    """Write the JSON result here too."""


def _rate(fn, batch: int, seconds: float) -> float:
    fn()  # warm-up
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += batch
    return n / (time.perf_counter() - t0)


def bench_sample(cfg: SampleBenchConfig) -> dict:
    ds = open_dataset(cfg.path)
    rng = np.random.default_rng(cfg.seed)
    cached = ds.windows(k=cfg.k, split="all", fields=cfg.fields, cache=True)
    disk = ds.windows(k=cfg.k, split="all", fields=cfg.fields, cache=False)
    # baseline: the same arrays in RAM, windows by fancy indexing with precomputed valid end rows
    arrays = {f: ds.read(f) for f in cfg.fields}
    ends = np.concatenate([np.arange(s + cfg.k, s + n) for s, n in zip(ds.episode_start, ds.episode_length)])
    offsets = np.arange(-cfg.k, 1)

    def numpy_baseline():
        rows = ends[rng.integers(0, len(ends), cfg.batch)][:, None] + offsets
        return {f: a[rows] for f, a in arrays.items()}

    result: dict = {
        "path": str(cfg.path),
        "env_id": ds.spec.env_id,
        "obs_kind": ds.spec.obs_kind,
        "k": cfg.k,
        "batch": cfg.batch,
        "windows": len(cached),
        "numpy_windows_per_s": _rate(numpy_baseline, cfg.batch, cfg.seconds),
        "cache_windows_per_s": _rate(lambda: cached.sample(cfg.batch, rng), cfg.batch, cfg.seconds),
        "disk_windows_per_s": _rate(lambda: disk.sample(cfg.batch, rng), cfg.batch, cfg.seconds),
    }
    result["ratio_cache_to_numpy"] = result["cache_windows_per_s"] / result["numpy_windows_per_s"]
    result["ratio_disk_to_numpy"] = result["disk_windows_per_s"] / result["numpy_windows_per_s"]
    print(json.dumps(result, indent=2))
    if cfg.out is not None:
        write_json(cfg.out, result)
    return result
