"""Writing native datasets: a manifest plus append-only HDF5 shards that survive SIGKILL.

Crash safety (why this design): each shard is written by one process in HDF5's SWMR mode
(single writer, multiple readers). SWMR orders every metadata write so that the file on disk is
always consistent for a reader; a killed writer therefore leaves a file that opens (read-only,
``swmr=True``) with everything flushed before the kill. An episode becomes visible only when the
``committed`` counter (episodes, steps) is overwritten and flushed *after* its data and index row;
readers ignore rows and steps beyond it. A shard file appears under its final name only after all
its datasets exist (created under a hidden temporary name, then renamed). A killed shard is never
reopened for writing (HDF5 refuses without ``h5clear``): a resumed collection writes new shards.

One writer at a time: the job writing a dataset holds ``DatasetLock`` (``fcntl.flock`` on
``DIR/.lock``, which names the holder's pid and host); the kernel releases it when the holder's
processes are gone, however they ended, so a killed job never leaves a stale lock behind.
"""

from __future__ import annotations

import datetime
import fcntl
import importlib.metadata
import json
import os
import platform
import re
import socket
from collections.abc import Iterable
from pathlib import Path

import h5py
import numpy as np

from ma2cl.core.env import TeamSpec
from ma2cl.core.errors import UserError
from ma2cl.core.jsonio import json_default, write_json
from ma2cl.datasets.format import (
    EPISODE_COLUMNS,
    FORMAT_NAME,
    MANIFEST,
    SCHEMA_VERSION,
    SHARD_LIMITS,
    Episode,
    check_episode,
    label_dtype,
    state_chunk_steps,
    step_layout,
)

LIBVER = ("v110", "v114")
"""SWMR needs the v110 file format; capping at v114 keeps shards readable by HDF5 1.14 tools."""

PACKAGES = ("ma2cl", "numpy", "h5py", "torch", "mujoco", "gymnasium-robotics", "pybullet", "lerobot", "datasets")


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "hdf5": h5py.version.hdf5_version}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


def shard_name(attempt: int, worker: int) -> str:
    """``shard-<attempt>-<worker>.h5``: attempt 0 is the first collection, each --resume adds one."""
    return f"shard-{attempt:02d}-{worker:03d}.h5"


LOCK_FILE = ".lock"
"""Lock file of a dataset being written (``DatasetLock``); not part of the format, gone after a clean end."""


class DatasetLock:
    """Exclusive right to write the dataset directory ``path`` (which must exist), for one job.

    ``acquire`` takes ``fcntl.flock`` on ``path/.lock`` without waiting and writes the holder's pid,
    host and start time into it; a second writer gets a UserError naming that holder. The lock is
    released when every file descriptor of it is closed: by ``release`` (which also removes the
    file) or by the kernel when the holding processes die. Passed to a ``multiprocessing`` worker
    process (as a ``Process`` argument), it is shared with the worker, so the directory stays
    locked until the last process of the job has exited.
    """

    def __init__(self, path: Path, job: str = "collect", flag: str = "--out"):
        self.path, self.job, self.flag = Path(path), job, flag
        self._fd: int | None = None
        self._owner = os.getpid()

    def acquire(self) -> DatasetLock:
        """Take the lock (UserError if another job holds it; OSError if the file cannot be made)."""
        lock_file = self.path / LOCK_FILE
        for _ in range(10):
            fd = os.open(lock_file, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                held_by = _lock_holder(fd)
                os.close(fd)
                raise UserError(
                    f"{self.flag} {self.path}: is being written by {held_by}; wait for it to end "
                    f"(or stop it) before writing there"
                ) from None
            try:
                same = os.fstat(fd).st_ino == os.stat(lock_file).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)  # the previous holder removed the file while we opened it: lock the new one
        else:
            raise UserError(f"{self.flag} {self.path}: cannot lock {lock_file} (it keeps being replaced)")
        holder = {
            "job": self.job,
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        }
        try:
            os.ftruncate(fd, 0)
            os.write(fd, (json.dumps(holder) + "\n").encode())
        except BaseException:
            os.close(fd)
            raise
        self._fd, self._owner = fd, os.getpid()
        return self

    def release(self) -> None:
        """Give the lock up (the holding process also removes the lock file)."""
        if self._fd is None:
            return
        if self._owner == os.getpid():
            try:
                os.unlink(self.path / LOCK_FILE)
            except FileNotFoundError:
                pass
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> DatasetLock:
        return self.acquire() if self._fd is None else self

    def __exit__(self, *exc) -> None:
        self.release()

    def __reduce__(self):
        """Pickled for a worker process: the worker gets a duplicate of the locked file descriptor."""
        from multiprocessing import reduction

        if self._fd is None:
            raise ValueError(f"{self.path}: only a held DatasetLock can be passed to a worker process")
        return _inherited_lock, (self.path, self.job, reduction.DupFd(self._fd))


def _inherited_lock(path: Path, job: str, dup_fd) -> DatasetLock:
    lock = DatasetLock(path, job)
    lock._fd, lock._owner = dup_fd.detach(), -1
    return lock


def _lock_holder(fd: int) -> str:
    """The holder named in a lock file: 'collect (pid 123 on host h, since ...)'."""
    try:
        data = json.loads(os.pread(fd, 4096, 0) or b"{}")
        return f"{data['job']} (pid {data['pid']} on host {data['host']}, since {data['started']})"
    except (OSError, ValueError, KeyError, TypeError):
        return "another process (it has not written its name yet)"


def write_manifest(
    path: Path,
    spec: TeamSpec,
    meta: dict | None = None,
    created: str | None = None,
    shard_limits: dict[str, int] | None = None,
) -> dict:
    """Write ``DIR/manifest.json`` atomically (directory created if needed); return its content.
    ``shard_limits``: the retracted tails of shards (``format.SHARD_LIMITS``), written only when not empty."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    meta = dict(meta or {})
    meta.setdefault("env_id", spec.env_id)
    meta.setdefault("env_options", spec.options)
    meta.setdefault("versions", package_versions())
    manifest = {
        "format": FORMAT_NAME,
        "schema_version": SCHEMA_VERSION,
        "created": created or datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "spec": spec.to_json(),
        "meta": meta,
    }
    if shard_limits:
        manifest[SHARD_LIMITS] = {name: int(n) for name, n in sorted(shard_limits.items())}
    write_json(path / MANIFEST, manifest)
    return manifest


def record_mean_return(path: Path) -> float | None:
    """Store the mean episode return of the dataset in ``path`` (as its episodes stand now) in its manifest:
    ``meta.mean_return`` and ``meta.mean_return_episodes`` (the episodes it is the mean of). Returns it (None
    for a dataset without episodes). Called by the job writing the dataset, which holds its lock."""
    from ma2cl.datasets.reader import open_dataset

    ds = open_dataset(path)
    try:
        mean = ds.behaviour()["mean_return"]
        meta = {**ds.meta, "mean_return": mean, "mean_return_episodes": ds.n_episodes}
        write_manifest(path, ds.spec, meta, created=ds.manifest.get("created"), shard_limits=ds.shard_limits)
    finally:
        ds.close()
    return mean


def retract_episodes(path: Path, keep_below: int) -> int:
    """Retract from the dataset in ``path`` every committed episode whose index is ``keep_below`` or more, by
    lowering the manifest's ``shard_limits`` (shards are append-only, and a killed one cannot be reopened).
    Each shard must hold its episodes in index order (as a single writer appends them), so that what is
    retracted is the tail of each shard. Updates ``meta.mean_return``; returns the number of episodes kept.
    The manifest is replaced atomically: a crash leaves either the old or the new set of episodes."""
    from ma2cl.datasets.reader import open_dataset

    ds = open_dataset(path)
    try:
        limits = dict(ds.shard_limits)
        for s, shard in enumerate(ds.shards):
            mine = ds.episode_shard == s
            keep, drop = mine & (ds.episode_index < keep_below), mine & (ds.episode_index >= keep_below)
            if not drop.any():
                continue
            if keep.any() and ds.episode_row[keep].max() > ds.episode_row[drop].min():
                raise UserError(
                    f"{shard}: episodes are not stored in index order, so those from index {keep_below} on "
                    f"cannot be retracted"
                )
            limits[shard.name] = int(keep.sum())
        returns = ds.episode_return[ds.episode_index < keep_below]
        kept = len(returns)
        if limits != ds.shard_limits:
            mean = float(returns.mean()) if kept else None
            meta = {**ds.meta, "mean_return": mean, "mean_return_episodes": kept}
            write_manifest(path, ds.spec, meta, created=ds.manifest.get("created"), shard_limits=limits)
    finally:
        ds.close()
    return kept


class ShardWriter:
    """Appends finished episodes to one shard file; each append is committed (visible) on return.

    The file is created at the first append (dtypes of labels come from that episode).
    ``index`` is the episode's collection index (its seed is derived from it); readers order
    episodes by it, so a dataset does not depend on how many workers collected it.
    """

    def __init__(self, path: Path, spec: TeamSpec, image_compression: str | None = "gzip", image_level: int = 1):
        self.path = Path(path)
        self.spec = spec
        self.image_compression, self.image_level = image_compression, image_level
        self.n_episodes = 0
        self.n_steps = 0
        self._f: h5py.File | None = None

    def _create(self, arrays: dict[str, np.ndarray], labels: dict[str, np.ndarray]) -> None:
        if self.path.exists():
            raise UserError(
                f"{self.path}: shard already exists (a dataset is never overwritten; "
                f"choose another --out or pass --resume)"
            )
        spec = self.spec
        layout = step_layout(spec, {k: label_dtype(v) for k, v in labels.items()})
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        with h5py.File(tmp, "w", libver=LIBVER) as f:
            f.attrs["format"] = FORMAT_NAME
            f.attrs["schema_version"] = SCHEMA_VERSION
            f.attrs["spec"] = json.dumps(spec.to_json(), default=json_default)
            image = spec.obs_kind == "image"
            for name, (shape, dtype) in layout.items():
                kw: dict
                if name == "obs" and image:
                    kw = dict(
                        chunks=(1, *shape),
                        compression=self.image_compression,
                        compression_opts=self.image_level if self.image_compression == "gzip" else None,
                    )
                else:
                    kw = dict(chunks=(state_chunk_steps(shape, dtype), *shape))
                f.create_dataset(f"steps/{name}", shape=(0, *shape), maxshape=(None, *shape), dtype=dtype, **kw)
            for name, column_dtype in EPISODE_COLUMNS.items():
                f.create_dataset(f"episodes/{name}", shape=(0,), maxshape=(None,), dtype=column_dtype, chunks=(1024,))
            obs_shape, obs_dtype = layout["obs"]
            if image:
                kw = dict(
                    chunks=(1, *obs_shape),
                    compression=self.image_compression,
                    compression_opts=self.image_level if self.image_compression == "gzip" else None,
                )
            else:
                kw = dict(chunks=(state_chunk_steps(obs_shape, obs_dtype), *obs_shape))
            f.create_dataset(
                "episodes/final_obs", shape=(0, *obs_shape), maxshape=(None, *obs_shape), dtype=obs_dtype, **kw
            )
            f.create_dataset("committed", data=np.zeros(2, np.int64))
        os.replace(tmp, self.path)
        self._f = h5py.File(self.path, "a", libver=LIBVER)
        self._f.swmr_mode = True
        # the datasets by name, looked up once (a lookup per append costs as much as the writes)
        self._steps = {name: self._f[f"steps/{name}"] for name in layout}
        self._episodes = {name: self._f[f"episodes/{name}"] for name in EPISODE_COLUMNS}
        self._final_obs, self._committed = self._f["episodes/final_obs"], self._f["committed"]

    def append(self, ep: Episode, index: int) -> None:
        """Write one finished episode and commit it; ``index`` = its collection index. Raises OSError
        (with the OS's errno) when the file cannot be written: disk full, permissions."""
        arrays = check_episode(ep, self.spec, where=f"{self.path.name}: episode {index}")
        try:
            self._write(ep, index, arrays)
        except (OSError, RuntimeError) as e:
            _raise_as_os_error(e, self.path)
            raise

    def _write(self, ep: Episode, index: int, arrays: dict[str, np.ndarray]) -> None:
        final_obs = arrays.pop("final_obs")
        if self._f is None:
            self._create(arrays, ep.labels)
        f = self._f
        assert f is not None
        t0, length, e = self.n_steps, ep.length, self.n_episodes
        for name, a in arrays.items():
            d = self._steps[name]
            d.resize(t0 + length, axis=0)
            d.write_direct(np.ascontiguousarray(a, dtype=d.dtype), dest_sel=np.s_[t0 : t0 + length])
        row = {"index": index, "seed": int(ep.seed), "start": t0, "length": length, "return": ep.episode_return}
        for name, v in row.items():
            d = self._episodes[name]
            d.resize(e + 1, axis=0)
            d[e] = v
        d = self._final_obs
        d.resize(e + 1, axis=0)
        d[e] = final_obs
        f.flush()  # data and index row reach the file first
        self._committed[...] = np.array([e + 1, t0 + length], np.int64)
        f.flush()  # then the commit makes them visible
        self.n_episodes, self.n_steps = e + 1, t0 + length

    def close(self) -> None:
        """Close the file (OSError as for ``append`` if what is buffered cannot be written)."""
        if self._f is not None:
            f, self._f = self._f, None
            try:
                f.close()
            except (OSError, RuntimeError) as e:
                _raise_as_os_error(e, self.path)
                raise

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        try:
            self.close()
        except (OSError, RuntimeError):
            if exc_type is None:
                raise  # (else the error that stopped the writing is the one to report)


def _raise_as_os_error(e: Exception, path: Path) -> None:
    """Raise an HDF5 error whose message names an errno as that OSError (h5py raises RuntimeError for
    a failed flush: "... errno = 28, error message = 'No space left on device' ..."); else return."""
    found = re.search(r"errno = (\d+), error message = '([^']*)'", str(e))
    if found is not None:
        raise OSError(int(found.group(1)), found.group(2), str(path)) from e


def write_dataset(path, spec: TeamSpec, episodes: Iterable[Episode], meta: dict | None = None) -> None:
    """Write a complete dataset in one go: a manifest and one shard; episodes get indices 0, 1, ...

    For tests, synthetic data and imports; ``ma2cl collect`` uses :class:`ShardWriter` per worker.
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    with DatasetLock(path, job="write_dataset", flag="output directory"):
        if (path / MANIFEST).exists() or any(path.glob("shard-*.h5")):
            raise UserError(f"{path}: already holds a dataset (choose another output directory)")
        write_manifest(path, spec, meta)
        with ShardWriter(path / shard_name(0, 0), spec) as writer:
            for i, ep in enumerate(episodes):
                writer.append(ep, i)
