"""Chunking and compression of the native format: file size and random (t-k..t) window reads from disk.

    .venv/bin/python bench/bench_datasets.py [--quick]

Writes synthetic datasets (3 agents; state 6x15 float32, images 48x64x4 uint8) with several
chunk layouts and prints bytes on disk and uncached windows/s for each (JSON lines).
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import ma2cl.datasets.format as fmt
from ma2cl.datasets.reader import open_dataset
from ma2cl.datasets.synthetic import synthetic_episodes, synthetic_spec
from ma2cl.datasets.writer import ShardWriter, shard_name, write_manifest


def _write(path: Path, spec, episodes, **kw) -> float:
    write_manifest(path, spec)
    t0 = time.perf_counter()
    with ShardWriter(path / shard_name(0, 0), spec, **kw) as w:
        for i, ep in enumerate(episodes):
            w.append(ep, i)
    return time.perf_counter() - t0


def _rate(path: Path, seconds: float) -> float:
    w = open_dataset(path).windows(k=1, split="all", fields=("obs",), cache=False)
    rng = np.random.default_rng(0)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        w.sample(64, rng)
        n += 64
    return n / (time.perf_counter() - t0)


def main() -> None:
    quick = "--quick" in sys.argv
    seconds = 1.0 if quick else 3.0
    with tempfile.TemporaryDirectory() as tmp:
        state = synthetic_spec("state", n_agents=6, obs_size=15)
        episodes = synthetic_episodes(state, [1000] * (5 if quick else 20))
        default = fmt.STATE_CHUNK_BYTES
        for chunk_bytes in (16 * 1024, 256 * 1024, 4 * 1024 * 1024):
            fmt.STATE_CHUNK_BYTES = chunk_bytes
            p = Path(tmp) / f"state-{chunk_bytes}"
            write_s = _write(p, state, episodes)
            size = sum(f.stat().st_size for f in p.glob("shard-*.h5"))
            print(
                json.dumps(
                    {
                        "kind": "state",
                        "chunk_bytes": chunk_bytes,
                        "bytes": size,
                        "write_s": round(write_s, 3),
                        "disk_windows_per_s": round(_rate(p, seconds)),
                    }
                ),
                flush=True,
            )
        fmt.STATE_CHUNK_BYTES = default
        image = synthetic_spec("image", n_agents=3)
        episodes = synthetic_episodes(image, [240] * (2 if quick else 8))
        for name, kw in (
            ("gzip-1", dict(image_compression="gzip", image_level=1)),
            ("lzf", dict(image_compression="lzf")),
            ("none", dict(image_compression=None)),
        ):
            p = Path(tmp) / f"image-{name}"
            write_s = _write(p, image, episodes, **kw)
            size = sum(f.stat().st_size for f in p.glob("shard-*.h5"))
            print(
                json.dumps(
                    {
                        "kind": "image",
                        "compression": name,
                        "chunk_steps": 1,
                        "bytes": size,
                        "write_s": round(write_s, 3),
                        "disk_windows_per_s": round(_rate(p, seconds)),
                    }
                ),
                flush=True,
            )


if __name__ == "__main__":
    main()
