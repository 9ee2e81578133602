"""Reading native datasets: validation, episode index, splits, and (t-k..t) window sampling.

Episodes are ordered by their collection index (not by shard), so the same collection gives the
same dataset whatever the number of workers. Files are opened lazily, once per process, so a
``TrajectoryDataset`` or ``WindowDataset`` can be handed to DataLoader workers (h5py handles do
not survive ``fork``; each worker opens its own).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Literal

import h5py
import numpy as np
import torch

from ma2cl.core.env import TeamSpec
from ma2cl.core.errors import UserError
from ma2cl.datasets.format import (
    EPISODE_COLUMNS,
    FORMAT_NAME,
    MANIFEST,
    SCHEMA_VERSION,
    SHARD_GLOB,
    SHARD_LIMITS,
    SPLITS,
    STEP_FIELDS,
    split_of_seeds,
    step_layout,
)

SplitName = Literal["train", "val", "test", "all"]


def open_dataset(path) -> TrajectoryDataset:
    """Open a dataset directory; a UserError names the file and field when anything is wrong."""
    return TrajectoryDataset(path)


SWMR_READ_ATTEMPTS = 4
"""Metadata read retries when opening a shard that was not closed (killed or still being written).
HDF5's default in SWMR mode is 100 with back-off, which makes a damaged file look like a hang."""


def _hdf5_library():
    import ctypes
    import glob

    here = os.path.dirname(h5py.__file__)
    found = glob.glob(os.path.join(here, "..", "h5py.libs", "libhdf5-*.so*")) + glob.glob(
        os.path.join(here, ".dylibs", "libhdf5*.dylib")
    )
    if not found:
        return None
    try:
        lib = ctypes.CDLL(found[0])
        lib.H5Pset_metadata_read_attempts.argtypes = [ctypes.c_int64, ctypes.c_uint]
        return lib
    except (OSError, AttributeError):
        return None


def _open_swmr(path: Path) -> h5py.File:
    """Open a shard whose writer has not closed it (killed, or still collecting) in SWMR read mode."""
    lib = _hdf5_library()
    if lib is None:
        return h5py.File(path, "r", swmr=True)
    fapl = h5py.h5p.create(h5py.h5p.FILE_ACCESS)
    lib.H5Pset_metadata_read_attempts(fapl.id, SWMR_READ_ATTEMPTS)
    fid = h5py.h5f.open(os.fsencode(path), h5py.h5f.ACC_RDONLY | h5py.h5f.ACC_SWMR_READ, fapl=fapl)
    return h5py.File(fid)


def _open_shard(path: Path) -> h5py.File:
    """A shard opened read-only: normally if it was closed, in SWMR mode if its writer never closed it."""
    try:
        try:
            return h5py.File(path, "r")
        except OSError as e:
            if "already open for write" not in str(e):
                raise
        return _open_swmr(path)
    except (OSError, ValueError) as e:
        raise UserError(
            f"{path}: cannot be read as an HDF5 shard ({str(e).splitlines()[0]}); the file is corrupt "
            f"or truncated (move it out of the dataset to keep the other shards' episodes)"
        ) from None


def _check_not_truncated(path: Path, d: h5py.Dataset, rows: int, size: int) -> None:
    """UserError if the chunk holding row ``rows - 1`` of ``d`` lies beyond the end of the file."""
    if rows == 0:
        return
    info = d.id.get_chunk_info_by_coord((rows - 1 - (rows - 1) % d.chunks[0],) + (0,) * (d.ndim - 1))
    if info.byte_offset is None or info.byte_offset + info.size > size:
        raise UserError(
            f"{path}: field '{d.name.lstrip('/')}' ends beyond the end of the file "
            f"({size} bytes); the file is truncated"
        )


def _read_manifest(path: Path) -> dict:
    if not path.exists():
        raise UserError(f"{path}: dataset directory not found")
    f = path / MANIFEST
    if not path.is_dir() or not f.is_file():
        raise UserError(
            f"{path}: not a ma2cl dataset ({MANIFEST} not found; expected a directory written by "
            f"'ma2cl collect' or write_dataset)"
        )
    try:
        manifest = json.loads(f.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{f}: not valid JSON ({e}); the manifest is corrupt") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_NAME:
        got = manifest.get("format") if isinstance(manifest, dict) else None
        raise UserError(f"{f}: field 'format' is {got!r}, expected {FORMAT_NAME!r}")
    version = manifest.get("schema_version")
    if version != SCHEMA_VERSION:
        raise UserError(
            f"{f}: field 'schema_version' is {version!r}, but this ma2cl reads version {SCHEMA_VERSION} "
            f"(use the ma2cl version that wrote it, or re-collect)"
        )
    return manifest


def _shard_limits(manifest: dict, where: Path) -> dict[str, int]:
    """The manifest's optional ``shard_limits`` (shard name -> episodes of it that count); {} when absent."""
    limits = manifest.get(SHARD_LIMITS, {})
    valid = isinstance(limits, dict) and all(
        isinstance(k, str) and isinstance(v, int) and not isinstance(v, bool) and v >= 0 for k, v in limits.items()
    )
    if not valid:
        raise UserError(
            f"{where}: field '{SHARD_LIMITS}' is {limits!r}, expected shard file names mapped to episode counts >= 0"
        )
    return dict(limits)


def _spec_from(data, where: str) -> TeamSpec:
    try:
        return TeamSpec.from_json(data)
    except (TypeError, KeyError, ValueError) as e:
        raise UserError(f"{where}: field 'spec' is not a valid environment spec ({e})") from None


class TrajectoryDataset:
    """A dataset directory seen as one sequence of episodes (all shards, committed data only).

    Steps are addressed globally: episode ``e`` covers steps
    ``episode_start[e] .. episode_start[e] + episode_length[e] - 1`` of :meth:`read` (all episodes).
    """

    def __init__(self, path):
        self.path = Path(path)
        manifest = _read_manifest(self.path)
        self.manifest = manifest
        self.meta: dict = manifest.get("meta", {})
        self.spec: TeamSpec = _spec_from(manifest.get("spec"), str(self.path / MANIFEST))
        self.shard_limits: dict[str, int] = _shard_limits(manifest, self.path / MANIFEST)
        """Shard name -> how many of its first committed episodes belong to the dataset (``SHARD_LIMITS``)."""
        self.shards: list[Path] = sorted(self.path.glob(SHARD_GLOB))
        rows = []
        self.shard_steps: list[int] = []
        for s, shard in enumerate(self.shards):
            rows.append(self._index_shard(s, shard))
        cols = ("index", "seed", "length", "return", "shard", "local_start", "row")
        if rows:
            table = {c: np.concatenate([r[c] for r in rows]) for c in cols}
        else:
            table = {c: np.zeros(0, np.float64 if c == "return" else np.int64) for c in cols}
        order = np.argsort(table["index"], kind="stable")
        table = {c: v[order] for c, v in table.items()}
        dup = np.flatnonzero(np.diff(table["index"]) == 0)
        if len(dup):
            i = int(table["index"][dup[0]])
            where = sorted({self.shards[table["shard"][j]].name for j in (dup[0], dup[0] + 1)})
            raise UserError(
                f"{self.path}: episode index {i} is stored twice (in {', '.join(where)}); remove the duplicate shard"
            )
        self.episode_index: np.ndarray = table["index"]
        """[E] int64: collection index of each episode (its seed is derived from it)."""
        self.episode_seed: np.ndarray = table["seed"]
        self.episode_length: np.ndarray = table["length"]
        self.episode_return: np.ndarray = table["return"]
        self.episode_shard: np.ndarray = table["shard"]
        self.episode_local_start: np.ndarray = table["local_start"]
        self.episode_row: np.ndarray = table["row"]
        """[E] row of each episode in its shard's episodes/* datasets."""
        self.episode_start: np.ndarray = (
            np.concatenate([[0], np.cumsum(self.episode_length)[:-1]]).astype(np.int64)
            if len(self.episode_length)
            else np.zeros(0, np.int64)
        )
        self.n_episodes = int(len(self.episode_length))
        self.n_steps = int(self.episode_length.sum())
        self._handles: dict[int, h5py.File] = {}
        self._dsets: dict[tuple[int, str], h5py.Dataset] = {}
        self._pid = os.getpid()

    # ------------------------------------------------------------------ validation and index
    def _index_shard(self, s: int, shard: Path) -> dict[str, np.ndarray]:
        with _open_shard(shard) as f:
            fmt = f.attrs.get("format")
            fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
            if fmt != FORMAT_NAME:
                raise UserError(f"{shard}: attribute 'format' is {fmt!r}, expected {FORMAT_NAME!r}")
            version = f.attrs.get("schema_version")
            version = version.item() if isinstance(version, np.generic) else version
            if version != SCHEMA_VERSION:
                raise UserError(
                    f"{shard}: attribute 'schema_version' is {version!r}, but this ma2cl reads version {SCHEMA_VERSION}"
                )
            try:
                spec = _spec_from(json.loads(f.attrs["spec"]), str(shard))
            except (KeyError, json.JSONDecodeError):
                raise UserError(f"{shard}: attribute 'spec' is missing or not JSON") from None
            if spec.to_json() != self.spec.to_json():
                diff = [k for k, v in spec.to_json().items() if self.spec.to_json().get(k) != v]
                raise UserError(
                    f"{shard}: attribute 'spec' differs from {MANIFEST} in {diff}; the shard belongs to another dataset"
                )
            try:
                n_ep, n_steps = (int(v) for v in f["committed"][:2])
                cols = {c: f[f"episodes/{c}"] for c in EPISODE_COLUMNS}
                steps = {name: f[f"steps/{name}"] for name in self._step_names()}
                final = f["episodes/final_obs"]
            except KeyError as e:
                raise UserError(f"{shard}: field {e} is missing; the shard is not a complete ma2cl shard") from None
            limit = self.shard_limits.get(shard.name)
            if limit is not None and limit < n_ep:  # the later episodes were retracted
                n_ep = limit
                n_steps = min(n_steps, int(cols["length"][:n_ep].sum())) if n_ep else 0
            for name, d in [*cols.items(), ("final_obs", final)]:
                if d.shape[0] < n_ep:
                    raise UserError(
                        f"{shard}: field 'episodes/{name}' has {d.shape[0]} rows but {n_ep} episodes "
                        f"are committed; the file is corrupt"
                    )
            for name, d in steps.items():
                if d.shape[0] < n_steps:
                    raise UserError(
                        f"{shard}: field 'steps/{name}' has {d.shape[0]} steps but {n_steps} are "
                        f"committed; the file is corrupt"
                    )
            size = shard.stat().st_size
            for d in [*steps.values(), final, *cols.values()]:
                _check_not_truncated(shard, d, n_steps if d.name.startswith("/steps") else n_ep, size)
            try:
                table = {c: d[:n_ep] for c, d in cols.items()}
            except OSError as e:
                raise UserError(
                    f"{shard}: field 'episodes' cannot be read ({e}); the file is corrupt or truncated"
                ) from None
        length, start = table["length"], table["start"]
        expected_start = np.concatenate([[0], np.cumsum(length)[:-1]]) if n_ep else start
        if (length < 1).any() or int(length.sum()) != n_steps or not np.array_equal(start, expected_start):
            raise UserError(
                f"{shard}: field 'episodes/length' does not add up to the {n_steps} committed steps; "
                f"the file is corrupt"
            )
        self.shard_steps.append(n_steps)
        return {
            "index": table["index"].astype(np.int64),
            "seed": table["seed"].astype(np.int64),
            "length": length.astype(np.int64),
            "return": table["return"].astype(np.float64),
            "shard": np.full(n_ep, s, np.int64),
            "local_start": start.astype(np.int64),
            "row": np.arange(n_ep, dtype=np.int64),
        }

    def _step_names(self) -> list[str]:
        return list(STEP_FIELDS) + [f"labels/{k}" for k in self.spec.labels]

    def check_spec(self, needed: TeamSpec, what: str, fields: Sequence[str] | None = None) -> None:
        """UserError naming the manifest and the first spec field where this dataset differs from ``needed``."""
        kw = {"fields": tuple(fields)} if fields is not None else {}
        needed.check_compatible(self.spec, f"{what}: dataset {self.path / MANIFEST}", **kw)

    # ------------------------------------------------------------------ files (lazy, per process)
    def _file(self, s: int) -> h5py.File:
        if self._pid != os.getpid():
            self._handles, self._dsets, self._pid = {}, {}, os.getpid()  # inherited through fork: never reuse
        f = self._handles.get(s)
        if f is None:
            f = self._handles[s] = _open_shard(self.shards[s])
        return f

    def _dataset(self, s: int, field: str) -> h5py.Dataset:
        d = self._dsets.get((s, field)) if self._pid == os.getpid() else None
        if d is not None:
            return d
        key = "episodes/final_obs" if field == "final_obs" else f"steps/{field}"
        try:
            d = self._dsets[(s, field)] = self._file(s)[key]
        except KeyError:
            raise UserError(f"{self.shards[s]}: field '{key}' is missing") from None
        return d

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_handles"], state["_dsets"] = {}, {}
        return state

    def close(self) -> None:
        for f in self._handles.values():
            try:
                f.close()
            except Exception:
                pass
        self._handles, self._dsets = {}, {}

    # ------------------------------------------------------------------ public API
    def field_layout(self, field: str) -> tuple[tuple[int, ...], np.dtype]:
        """(shape of one step, dtype) of ``field``, as stored."""
        self._check_field(field)
        if not self.shards:
            layout = step_layout(self.spec)
            layout["final_obs"] = layout["obs"]
            return layout[field]
        d = self._dataset(0, field)
        return tuple(d.shape[1:]), d.dtype

    def _check_field(self, field: str) -> None:
        allowed = self._step_names() + ["final_obs"]
        if field not in allowed:
            raise UserError(f"{self.path}: unknown field '{field}'; expected one of {', '.join(allowed)}")

    def split(self, name: SplitName) -> np.ndarray:
        """Episode positions (0..E-1) of a split: 70/10/20 by a hash of each episode's seed ('all': every one)."""
        if name == "all":
            return np.arange(self.n_episodes, dtype=np.int64)
        if name not in SPLITS:
            raise UserError(f"split '{name}': expected one of train, val, test, all")
        return np.flatnonzero(split_of_seeds(self.episode_seed) == SPLITS[name]).astype(np.int64)

    def _episodes(self, episodes) -> np.ndarray:
        if episodes is None:
            return np.arange(self.n_episodes, dtype=np.int64)
        episodes = np.asarray(episodes, dtype=np.int64).reshape(-1)
        if len(episodes) and (episodes.min() < 0 or episodes.max() >= self.n_episodes):
            raise UserError(
                f"{self.path}: episode positions must be in [0, {self.n_episodes}), "
                f"got {episodes.min()}..{episodes.max()}"
            )
        return episodes

    def read(self, field: str, episodes: np.ndarray | None = None) -> np.ndarray:
        """Every step of ``episodes`` (all if None), concatenated in that order: [sum T, ...].

        ``field``: obs, actions, reward, terminated, truncated, global_state, labels/<name>;
        also ``final_obs`` (one row per episode: [len(episodes), N, ...]).
        """
        self._check_field(field)
        episodes = self._episodes(episodes)
        per_episode = field == "final_obs"
        lengths = np.ones(len(episodes), np.int64) if per_episode else self.episode_length[episodes]
        shape, dtype = self.field_layout(field)
        out = np.empty((int(lengths.sum()), *shape), dtype)
        pos = 0
        for e, n in zip(episodes, lengths):
            s = int(self.episode_shard[e])
            src = self._dataset(s, field)
            lo = int(self.episode_row[e]) if per_episode else int(self.episode_local_start[e])
            try:
                src.read_direct(out, np.s_[lo : lo + n], np.s_[pos : pos + n])
            except (OSError, RuntimeError) as err:
                raise UserError(
                    f"{self.shards[s]}: field '{field}' cannot be read ({str(err).splitlines()[0]}); "
                    f"the file is corrupt or truncated"
                ) from None
            pos += n
        return out

    def windows(
        self, k: int = 1, split: SplitName = "train", fields: Sequence[str] = ("obs", "actions"), cache: bool = True
    ) -> WindowDataset:
        """Windows (t-k, ..., t) inside one episode of ``split``; see :class:`WindowDataset`."""
        return WindowDataset(self, k=k, episodes=self.split(split), fields=tuple(fields), cache=cache, split_name=split)

    def missing_episodes(self) -> int:
        """Episodes the collection that wrote this dataset asked for (``meta.collector.episodes``, updated by each
        ``--resume``) and does not hold yet: > 0 while it collects or after it was interrupted; 0 otherwise and for
        datasets written by other means."""
        wanted = (self.meta.get("collector") or {}).get("episodes")
        return max(0, int(wanted) - self.n_episodes) if wanted is not None else 0

    def behaviour(self) -> dict:
        """What made the data: ``policy``, the manifest's ``meta.policy`` (None where the dataset does not record
        it), and ``mean_return``, the mean return of the stored episodes (computed from the data, so it holds for
        datasets written before the manifest recorded it and after a crash; None for an empty dataset)."""
        mean = float(self.episode_return.mean()) if self.n_episodes else None
        return {"policy": self.meta.get("policy"), "mean_return": mean}

    def __repr__(self) -> str:
        return (
            f"TrajectoryDataset({self.path}, env={self.spec.env_id}, episodes={self.n_episodes}, "
            f"steps={self.n_steps}, agents={self.spec.n_agents})"
        )


class WindowDataset(torch.utils.data.Dataset):
    """Map-style dataset of windows (t-k, ..., t), each inside one episode, all N agents.

    Item ``i`` is a dict: field -> np.ndarray [k+1, N, ...] (reward/terminated/truncated: [k+1];
    global_state: [k+1, S]), plus ``episode`` (position in the TrajectoryDataset) and ``t`` (step
    index in that episode of the last element). An episode of length L gives L - k windows.

    ``cache=True`` reads the fields of the split into RAM once (then sampling is NumPy fancy
    indexing); ``cache=False`` reads each window from disk (files opened lazily per process).
    For a DataLoader use :meth:`loader` (batched reads through ``__getitems__``).
    """

    def __init__(
        self,
        ds: TrajectoryDataset,
        k: int,
        episodes: np.ndarray,
        fields: tuple[str, ...],
        cache: bool = True,
        split_name: str = "?",
    ):
        if not (isinstance(k, (int, np.integer)) and k >= 0):
            raise UserError(f"window k={k}: expected an integer >= 0 (1..4 for the objectives)")
        for field in fields:
            ds._check_field(field)
            if field == "final_obs":
                raise UserError("windows: 'final_obs' is per episode, not per step; read it with read('final_obs')")
        self.ds, self.k, self.fields, self.cache = ds, int(k), tuple(fields), cache
        self.episodes = np.asarray(episodes, np.int64)
        lengths = ds.episode_length[self.episodes]
        counts = np.maximum(lengths - self.k, 0)
        if counts.sum() == 0:
            raise UserError(
                f"{ds.path}: split '{split_name}' has {len(self.episodes)} episode(s) and no window of "
                f"k+1={self.k + 1} steps (collect more or longer episodes, or use split='all')"
            )
        self.item_episode = np.repeat(self.episodes, counts)
        """[W] episode position of each window."""
        first = np.concatenate([[0], np.cumsum(counts)[:-1]])
        self.item_t = (np.arange(int(counts.sum()), dtype=np.int64) - np.repeat(first, counts) + self.k).astype(
            np.int64
        )
        """[W] step index (inside its episode) of each window's last element."""
        self._offsets = np.arange(-self.k, 1, dtype=np.int64)
        self._layouts: dict[str, tuple] = {}
        self._arrays: dict[str, np.ndarray] | None = None
        if cache:
            # rows of the cached arrays: the split's episodes concatenated in order
            cache_start = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
            self._item_row = np.repeat(cache_start, counts) + self.item_t
            self._arrays = {f: ds.read(f, self.episodes) for f in self.fields}
        else:
            self._item_local = ds.episode_local_start[self.item_episode] + self.item_t
            self._item_shard = ds.episode_shard[self.item_episode]

    def __len__(self) -> int:
        return int(len(self.item_t))

    def _check_indices(self, idx: np.ndarray) -> np.ndarray:
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        n = len(self)
        if len(idx) and (idx.min() < -n or idx.max() >= n):
            raise IndexError(f"window index out of range [0, {n})")
        return np.where(idx < 0, idx + n, idx)

    def get_batch(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        """Windows ``idx`` ([B] ints) as dict field -> [B, k+1, N, ...], plus ``episode`` [B] and ``t`` [B]."""
        idx = self._check_indices(idx)
        out: dict[str, np.ndarray] = {}
        if self._arrays is not None:
            rows = self._item_row[idx][:, None] + self._offsets[None, :]
            for f, a in self._arrays.items():
                out[f] = a[rows]
        else:
            for f in self.fields:
                out[f] = self._read_windows(f, idx)
        out["episode"] = self.item_episode[idx]
        out["t"] = self.item_t[idx]
        return out

    def _read_windows(self, field: str, idx: np.ndarray) -> np.ndarray:
        shape, dtype = self._layouts.get(field) or self._layouts.setdefault(field, self.ds.field_layout(field))
        out = np.empty((len(idx), self.k + 1, *shape), dtype)
        k = self.k
        # read in file order (shard, row): sequential access is kinder to the chunk cache
        order = np.lexsort((self._item_local[idx], self._item_shard[idx]))
        for j in order:
            i = idx[j]
            s, last = int(self._item_shard[i]), int(self._item_local[i])
            d = self.ds._dataset(s, field)
            try:
                out[j] = d[last - k : last + 1]
            except (OSError, RuntimeError) as err:
                raise UserError(
                    f"{self.ds.shards[s]}: field '{field}' cannot be read "
                    f"({str(err).splitlines()[0]}); the file is corrupt or truncated"
                ) from None
        return out

    def __getitem__(self, i) -> dict:
        b = self.get_batch(np.asarray([i]))
        item = {f: b[f][0] for f in self.fields}
        item["episode"] = int(b["episode"][0])
        item["t"] = int(b["t"][0])
        return item

    def __getitems__(self, indices: list[int]) -> dict[str, np.ndarray]:
        """Batched fetch used by DataLoader with a batch sampler (see :meth:`loader`)."""
        return self.get_batch(np.asarray(indices, dtype=np.int64))

    def sample(self, batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """``batch`` windows drawn uniformly (with replacement): dict field -> [B, k+1, N, ...]."""
        return self.get_batch(rng.integers(0, len(self), size=int(batch)))

    def batch_indices(self, batch: int, seed: int, steps: int) -> Iterator[np.ndarray]:
        """The window indices :meth:`batches` uses: ``steps`` arrays of ``batch``, fixed by ``seed``."""
        rng = np.random.default_rng(seed)
        for _ in range(int(steps)):
            yield rng.integers(0, len(self), size=int(batch))

    def batches(self, batch: int, seed: int, steps: int) -> Iterator[dict]:
        """A deterministic stream of ``steps`` batches (same seed -> same windows, in order)."""
        for idx in self.batch_indices(batch, seed, steps):
            yield self.get_batch(idx)

    def loader(self, batch: int, seed: int, steps: int, workers: int = 0) -> torch.utils.data.DataLoader:
        """A DataLoader over the same stream as :meth:`batches`, read by ``workers`` processes.

        Yields dict field -> torch.Tensor [B, k+1, N, ...] (plus ``episode``, ``t``), in order.
        """
        sampler = _IndexStream(self, batch, seed, steps)
        return torch.utils.data.DataLoader(
            self, batch_sampler=sampler, num_workers=workers, collate_fn=_to_torch, persistent_workers=False
        )


class _IndexStream(torch.utils.data.Sampler):
    def __init__(self, windows: WindowDataset, batch: int, seed: int, steps: int):
        self.windows, self.batch, self.seed, self.steps = windows, batch, seed, steps

    def __iter__(self):
        for idx in self.windows.batch_indices(self.batch, self.seed, self.steps):
            yield idx.tolist()

    def __len__(self) -> int:
        return int(self.steps)


def _to_torch(batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}
