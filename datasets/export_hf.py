"""Hugging Face datasets export (parquet + dataset card) of a native dataset, and its import back.

Layout of an export directory ``OUT`` (documented in ``docs/dataset-format.md``, section Exports)::

    OUT/README.md                        dataset card: YAML header (configs, features), spec, how to load/push
    OUT/ma2cl.json                       the source manifest (spec, meta) and the column layout
    OUT/data/steps-00000.parquet ...     one row per step, episodes back to back, zstd
    OUT/episodes/episodes.parquet        one row per episode: index, seed, length, return, final_obs, split

The parquet files are written with ``pyarrow.parquet.write_table(..., compression="zstd")``, not
``Dataset.to_parquet``: datasets 4.6..5.0 writes nested list columns uncompressed (datasets issue
8671; an image column was 250x larger). Each file's schema carries the ``huggingface`` metadata
(the ``datasets.Features``), so ``datasets.load_dataset("parquet", data_files=...)`` restores the
Array2D..Array5D shapes. The helpers for array columns and the per-episode table are shared with
the LeRobot export (:mod:`ma2cl.datasets.export_lerobot`).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ma2cl.core.env import TeamSpec
from ma2cl.core.errors import UserError
from ma2cl.core.jsonio import read_json, write_json
from ma2cl.core.progress import progress
from ma2cl.datasets.format import Episode, split_of_seeds
from ma2cl.datasets.reader import TrajectoryDataset, open_dataset
from ma2cl.datasets.writer import ShardWriter, package_versions, shard_name, write_manifest

HF_FORMAT = "ma2cl-hf-export"
EXPORT_VERSION = 1
"""Version of the export layouts (HF and LeRobot); an import refuses any other."""
MA2CL_JSON = "ma2cl.json"
STEPS_DIR = "data"
EPISODES_FILE = "episodes/episodes.parquet"
ROWS_BYTES = 64 * 1024 * 1024
"""Raw bytes of step data per parquet file (whole episodes) and per row group."""
COMPRESSION = "zstd"

STEP_COLUMNS = ("obs", "actions", "reward", "terminated", "truncated", "global_state")
"""Native per-step fields, stored under the same column names; labels become ``labels.<name>``."""


# ---------------------------------------------------------------------- array columns <-> numpy
def hf_feature(shape: tuple[int, ...], dtype: np.dtype):
    """The ``datasets`` feature of one row of shape ``shape``: Value, List(length) or Array2D..5D."""
    import datasets

    name = np.dtype(dtype).name
    if len(shape) == 0:
        return datasets.Value(name)
    if len(shape) == 1:
        return datasets.List(datasets.Value(name), length=int(shape[0]))
    arrays = {2: datasets.Array2D, 3: datasets.Array3D, 4: datasets.Array4D, 5: datasets.Array5D}
    if len(shape) not in arrays:
        raise UserError(
            f"a field of per-step shape {shape} has {len(shape)} dimensions; Hugging Face datasets "
            f"arrays have at most 5"
        )
    return arrays[len(shape)](shape=tuple(int(s) for s in shape), dtype=name)


def to_arrow(a: np.ndarray) -> pa.Array:
    """Rows of ``a`` ([R, *shape]) as the Arrow storage ``hf_feature(shape)`` uses, without Python loops.

    1-D rows become a fixed-size list; 2-D..5-D rows nested lists (the storage of ``datasets.ArrayND``).
    """
    a = np.ascontiguousarray(a)
    shape = a.shape[1:]
    arr = pa.array(a.reshape(-1))
    if len(shape) == 1:
        return pa.FixedSizeListArray.from_arrays(arr, int(shape[0]))
    for size in reversed(shape):
        n_lists = len(arr) // int(size)
        offsets = pa.array(np.arange(n_lists + 1, dtype=np.int64) * int(size), type=pa.int32())
        arr = pa.ListArray.from_arrays(offsets, arr)
    return arr


def from_arrow(col, shape: tuple[int, ...], dtype: np.dtype, where: str) -> np.ndarray:
    """Inverse of :func:`to_arrow`: an Arrow column of R rows -> np.ndarray [R, *shape] of ``dtype``."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if isinstance(arr, pa.ExtensionArray):
        arr = arr.storage
    rows = len(arr)
    if arr.null_count:
        raise UserError(f"{where}: has {arr.null_count} missing value(s); expected a value in every row")
    for _ in shape:
        if (
            not pa.types.is_list(arr.type)
            and not pa.types.is_fixed_size_list(arr.type)
            and not pa.types.is_large_list(arr.type)
        ):
            raise UserError(f"{where}: Arrow type {col.type} has fewer dimensions than the expected {shape}")
        arr = arr.flatten()
    values = arr.to_numpy(zero_copy_only=False)
    if values.size != rows * int(np.prod(shape, dtype=np.int64)):
        raise UserError(
            f"{where}: holds {values.size} values for {rows} rows of shape {shape}; expected "
            f"{rows * int(np.prod(shape, dtype=np.int64))}"
        )
    return values.astype(dtype, copy=False).reshape(rows, *shape)


def hf_table(columns: dict[str, pa.Array], features) -> pa.Table:
    """A table ``datasets`` reads back with ``features``: the schema carries the ``huggingface`` metadata
    and ArrayND columns their extension type (``datasets`` restores features only where the types match)."""
    schema = features.arrow_schema
    arrays = []
    for name, arr in columns.items():
        typ = schema.field(name).type
        arrays.append(pa.ExtensionArray.from_storage(typ, arr) if isinstance(typ, pa.ExtensionType) else arr)
    return pa.Table.from_arrays(arrays, schema=schema)


def write_table(
    path: Path, columns: dict[str, np.ndarray], layout: dict[str, tuple[tuple, np.dtype]], group_bytes: int = ROWS_BYTES
) -> int:
    """Write columns ([R, *shape] arrays) as one zstd parquet file with ``datasets`` metadata; return its bytes.

    Row groups hold about ``group_bytes`` of raw data each (and so stay far below Arrow's 2^31
    list offsets, whatever the episode length).
    """
    import datasets

    features = datasets.Features({name: hf_feature(*layout[name]) for name in columns})
    rows = len(next(iter(columns.values())))
    row_bytes = max(1, sum(a[:1].nbytes for a in columns.values()))
    step = max(1, group_bytes // row_bytes)
    path.parent.mkdir(parents=True, exist_ok=True)
    with pq.ParquetWriter(path, features.arrow_schema, compression=COMPRESSION) as writer:
        for lo in range(0, rows, step):
            writer.write_table(hf_table({name: to_arrow(a[lo : lo + step]) for name, a in columns.items()}, features))
    return path.stat().st_size


def read_table(path: Path, layout: dict[str, tuple[tuple, np.dtype]]) -> dict[str, np.ndarray]:
    """Columns of a parquet file named in ``layout`` as arrays [R, *shape] (UserError naming file and column)."""
    try:
        table = pq.read_table(path, columns=list(layout))
    except FileNotFoundError:
        raise UserError(f"{path}: file not found (the export is incomplete)") from None
    except (pa.ArrowInvalid, OSError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise UserError(f"{path}: cannot be read as parquet with columns {list(layout)} ({msg})") from None
    return {
        name: from_arrow(table.column(name), shape, dtype, f"{path}: column '{name}'")
        for name, (shape, dtype) in layout.items()
    }


# ---------------------------------------------------------------------- per-episode table (both exports)
def episode_layout(spec: TeamSpec) -> dict[str, tuple[tuple, np.dtype]]:
    """Columns of the per-episode table: what a native dataset keeps per episode besides its steps."""
    return {
        "episode_index": ((), np.dtype(np.int64)),
        "index": ((), np.dtype(np.int64)),
        "seed": ((), np.dtype(np.int64)),
        "length": ((), np.dtype(np.int64)),
        "return": ((), np.dtype(np.float64)),
        "final_obs": ((spec.n_agents, *spec.obs_shape), np.dtype(spec.obs_dtype)),
    }


def write_episode_table(path: Path, ds: TrajectoryDataset) -> int:
    """One row per episode (position order): episode_index, index, seed, length, return, final_obs, split."""
    columns = {
        "episode_index": np.arange(ds.n_episodes, dtype=np.int64),
        "index": ds.episode_index,
        "seed": ds.episode_seed,
        "length": ds.episode_length,
        "return": ds.episode_return,
        "final_obs": ds.read("final_obs"),
    }
    import datasets

    layout = episode_layout(ds.spec)
    features = datasets.Features({**{n: hf_feature(*layout[n]) for n in columns}, "split": datasets.Value("string")})
    names = np.array(["train", "val", "test"])
    table = hf_table(
        {
            **{n: to_arrow(a) for n, a in columns.items()},
            "split": pa.array(names[split_of_seeds(ds.episode_seed)].tolist(), type=pa.string()),
        },
        features,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, compression=COMPRESSION)
    return path.stat().st_size


def read_episode_table(path: Path, spec: TeamSpec) -> dict[str, np.ndarray]:
    """The per-episode table, checked: episode_index 0..E-1 and distinct collection indices."""
    table = read_table(path, episode_layout(spec))
    n = len(table["episode_index"])
    if not np.array_equal(table["episode_index"], np.arange(n)):
        raise UserError(f"{path}: column 'episode_index' is not 0..{n - 1} in order; the export is corrupt")
    if len(np.unique(table["index"])) != n:
        raise UserError(f"{path}: column 'index' repeats a collection index; the export is corrupt")
    return table


# ---------------------------------------------------------------------- shared export/import plumbing
def check_new_output(out: Path, flag: str = "--out") -> Path:
    """``out`` must not exist or be an empty directory (an export never overwrites anything)."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError(f"{flag} {out}: already exists and is not empty (choose a new output directory)")
    return out


def open_source(path: Path) -> TrajectoryDataset:
    ds = open_dataset(path)
    if ds.n_episodes == 0:
        raise UserError(f"{path}: the dataset has no committed episode; nothing to export")
    return ds


def source_manifest(ds: TrajectoryDataset) -> dict:
    """The parts of the native manifest an import needs to rebuild the dataset exactly."""
    return {k: ds.manifest[k] for k in ("format", "schema_version", "created", "spec", "meta")}


def label_layout(ds: TrajectoryDataset) -> dict[str, tuple[tuple, np.dtype]]:
    """``labels/<name>`` -> (shape, stored dtype) of the source dataset."""
    return {f"labels/{k}": ds.field_layout(f"labels/{k}") for k in ds.spec.labels}


def read_ma2cl_json(path: Path, expected_format: str) -> tuple[dict, TeamSpec]:
    """An export's ``ma2cl.json``: checked format/version; returns it and the source spec."""
    if not path.is_file():
        raise UserError(f"{path}: not found; the directory is not a ma2cl export (or was written by another tool)")
    doc = read_json(path)
    if not isinstance(doc, dict) or doc.get("format") != expected_format:
        got = doc.get("format") if isinstance(doc, dict) else None
        raise UserError(f"{path}: field 'format' is {got!r}, expected {expected_format!r}")
    if doc.get("export_version") != EXPORT_VERSION:
        raise UserError(
            f"{path}: field 'export_version' is {doc.get('export_version')!r}, but this ma2cl reads "
            f"version {EXPORT_VERSION}"
        )
    manifest = doc.get("source")
    if not isinstance(manifest, dict):
        raise UserError(f"{path}: field 'source' is missing or not an object (expected the source dataset's manifest)")
    try:
        spec = TeamSpec.from_json(manifest["spec"])
    except (TypeError, KeyError, ValueError) as e:
        raise UserError(f"{path}: field 'source.spec' is not a valid environment spec ({e})") from None
    return doc, spec


def decode_layout(doc: dict, where: str) -> dict[str, tuple[tuple, np.dtype]]:
    """``{"field": {"shape": [...], "dtype": "..."}}`` from ma2cl.json -> field -> (shape, dtype)."""
    try:
        return {k: (tuple(int(s) for s in v["shape"]), np.dtype(v["dtype"])) for k, v in doc.items()}
    except (TypeError, KeyError, ValueError, AttributeError) as e:
        raise UserError(f"{where}: a field layout is malformed ({e}); expected shape and dtype per field") from None


def encode_layout(layout: dict[str, tuple[tuple, np.dtype]]) -> dict:
    return {k: {"shape": list(shape), "dtype": np.dtype(dtype).name} for k, (shape, dtype) in layout.items()}


def split_episodes(
    chunks: Iterable[tuple[np.ndarray, dict[str, np.ndarray]]], where: str
) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
    """Regroup row chunks into whole episodes.

    ``chunks`` yields (episode_index [R], columns field -> [R, ...]) in row order (files in order);
    yields (episode position, field -> [T, ...]) for episodes 0, 1, ... An episode may span chunks.
    """
    pending: dict[str, list[np.ndarray]] = {}
    current = 0
    for ep_index, cols in chunks:
        if len(ep_index) == 0:
            continue
        if (np.diff(ep_index) < 0).any() or ep_index[0] < current:
            raise UserError(f"{where}: rows are not ordered by episode_index; the export is corrupt")
        bounds = np.flatnonzero(np.diff(ep_index)) + 1
        starts = np.concatenate([[0], bounds])
        ends = np.concatenate([bounds, [len(ep_index)]])
        for lo, hi in zip(starts, ends):
            e = int(ep_index[lo])
            if e != current:
                if pending:
                    yield current, {k: np.concatenate(v) for k, v in pending.items()}
                    current += 1
                    pending = {}
                if e != current:
                    raise UserError(f"{where}: episode_index jumps to {e} after {current - 1}; an episode is missing")
            for k, v in cols.items():
                pending.setdefault(k, []).append(v[lo:hi])
    if pending:
        yield current, {k: np.concatenate(v) for k, v in pending.items()}


def write_native(
    out: Path,
    spec: TeamSpec,
    manifest: dict,
    episode_table: dict[str, np.ndarray],
    steps: Iterator[tuple[int, dict[str, np.ndarray]]],
    where: str,
    show_progress: bool = True,
) -> int:
    """Write a native dataset from imported arrays (original collection indices, seeds and manifest).

    ``steps`` yields (episode position, field -> [T, ...]) with the native field names
    (obs, actions, reward, terminated, truncated, global_state, labels/<name>). Returns episodes written.
    The dataset is written into a hidden sibling folder and renamed to ``out`` once complete, so a failed
    import (a corrupt file in the export, Ctrl-C) leaves nothing behind that could pass for a dataset.
    """
    tmp = out.with_name(f".{out.name}.importing")
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        written = _write_native_into(tmp, spec, manifest, episode_table, steps, where, show_progress, out.name)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        out.rmdir()  # check_new_output allowed only an empty directory
    tmp.rename(out)
    return written


def _write_native_into(
    out: Path,
    spec: TeamSpec,
    manifest: dict,
    episode_table: dict[str, np.ndarray],
    steps: Iterator[tuple[int, dict[str, np.ndarray]]],
    where: str,
    show_progress: bool,
    name: str,
) -> int:
    lengths = episode_table["length"]
    n = len(lengths)
    write_manifest(out, spec, manifest.get("meta"), created=manifest.get("created"))
    written = 0
    with (
        ShardWriter(out / shard_name(0, 0), spec) as writer,
        progress(n, f"import {name}", unit="episodes", enabled=show_progress) as bar,
    ):
        for e, arrays in steps:
            if e >= n:
                raise UserError(f"{where}: has steps of episode {e} but the episode table lists {n} episodes")
            if len(arrays["reward"]) != lengths[e]:
                raise UserError(
                    f"{where}: episode {e} has {len(arrays['reward'])} steps but the episode table says {lengths[e]}"
                )
            labels = {k[len("labels/") :]: v for k, v in arrays.items() if k.startswith("labels/")}
            ep = Episode(
                obs=arrays["obs"],
                actions=arrays["actions"],
                reward=arrays["reward"],
                terminated=arrays["terminated"],
                truncated=arrays["truncated"],
                global_state=arrays["global_state"],
                labels=labels,
                final_obs=episode_table["final_obs"][e],
                seed=int(episode_table["seed"][e]),
            )
            writer.append(ep, int(episode_table["index"][e]))
            written += 1
            bar.update(1)
    if written != n:
        raise UserError(f"{where}: holds steps of {written} episodes but the episode table lists {n}")
    return written


# ---------------------------------------------------------------------- HF export
def step_layout_hf(ds: TrajectoryDataset) -> dict[str, tuple[tuple, np.dtype]]:
    """Parquet column -> (shape of one row, dtype) of the step files."""
    layout: dict[str, tuple[tuple, np.dtype]] = {
        "episode_index": ((), np.dtype(np.int64)),
        "step_index": ((), np.dtype(np.int64)),
        "index": ((), np.dtype(np.int64)),
    }
    for field in STEP_COLUMNS:
        layout[field] = ds.field_layout(field)
    for field, lay in label_layout(ds).items():
        layout[hf_column(field)] = lay
    return layout


def hf_column(field: str) -> str:
    """Native field -> parquet column: ``labels/<name>`` becomes ``labels.<name>``, others keep their name."""
    return "labels." + field[len("labels/") :] if field.startswith("labels/") else field


def _episode_batches(ds: TrajectoryDataset, budget: int) -> list[np.ndarray]:
    """Consecutive episode positions grouped so each group's raw step bytes stay near ``budget``."""
    step_bytes = sum(int(np.prod(s, dtype=np.int64)) * np.dtype(d).itemsize for s, d in step_layout_hf(ds).values())
    groups, current, size = [], [], 0
    for e in range(ds.n_episodes):
        current.append(e)
        size += int(ds.episode_length[e]) * step_bytes
        if size >= budget:
            groups.append(np.array(current, np.int64))
            current, size = [], 0
    if current:
        groups.append(np.array(current, np.int64))
    return groups


def export_hf(
    src: Path, out: Path, repo_id: str = "local/ma2cl", show_progress: bool = True, rows_bytes: int = ROWS_BYTES
) -> dict:
    """Write ``src`` (a native dataset) as HF parquet + dataset card into the new directory ``out``.

    Returns a summary: episodes, steps, files, bytes.
    """
    ds = open_source(src)
    out = check_new_output(out)
    layout = step_layout_hf(ds)
    fields = list(STEP_COLUMNS) + list(label_layout(ds))
    groups = _episode_batches(ds, rows_bytes)
    files, total = [], 0
    with progress(ds.n_episodes, f"export hf {out.name}", unit="episodes", enabled=show_progress) as bar:
        for k, episodes in enumerate(groups):
            lengths = ds.episode_length[episodes]
            cols = {
                "episode_index": np.repeat(episodes, lengths),
                "step_index": np.concatenate([np.arange(n, dtype=np.int64) for n in lengths]),
                "index": np.concatenate(
                    [ds.episode_start[e] + np.arange(n, dtype=np.int64) for e, n in zip(episodes, lengths)]
                ),
            }
            for field in fields:
                cols[hf_column(field)] = ds.read(field, episodes)
            name = f"{STEPS_DIR}/steps-{k:05d}.parquet"
            total += write_table(out / name, cols, layout)
            files.append(name)
            bar.update(len(episodes))
    total += write_episode_table(out / EPISODES_FILE, ds)
    doc = {
        "format": HF_FORMAT,
        "export_version": EXPORT_VERSION,
        "repo_id": repo_id,
        "exported_with": package_versions(),
        "source": source_manifest(ds),
        "steps_layout": encode_layout(layout),
        "columns": {f: hf_column(f) for f in fields},
        "files": files,
        "episodes_file": EPISODES_FILE,
        "episodes": ds.n_episodes,
        "steps": ds.n_steps,
    }
    write_json(out / MA2CL_JSON, doc)
    (out / "README.md").write_text(dataset_card(ds, repo_id, layout))
    return {
        "format": "hf",
        "out": str(out),
        "episodes": ds.n_episodes,
        "steps": ds.n_steps,
        "files": len(files) + 1,
        "bytes": total,
    }


def _card_header(ds: TrajectoryDataset, layout: dict[str, tuple[tuple, np.dtype]]) -> dict:
    """The YAML header of the dataset card: configs, data files and features of both tables."""
    import datasets

    spec = ds.spec
    steps_features = datasets.Features({n: hf_feature(*lay) for n, lay in layout.items()})
    ep_layout = episode_layout(spec)
    ep_features = datasets.Features(
        {**{n: hf_feature(*lay) for n, lay in ep_layout.items()}, "split": datasets.Value("string")}
    )
    header = {
        "tags": ["ma2cl", "multi-agent", "reinforcement-learning", "trajectories"],
        "configs": [
            {
                "config_name": "steps",
                "default": True,
                "data_files": [{"split": "train", "path": f"{STEPS_DIR}/*.parquet"}],
            },
            {"config_name": "episodes", "data_files": [{"split": "train", "path": EPISODES_FILE}]},
        ],
        "dataset_info": [
            {
                "config_name": "steps",
                "features": steps_features._to_yaml_list(),
                "splits": [{"name": "train", "num_examples": int(ds.n_steps)}],
            },
            {
                "config_name": "episodes",
                "features": ep_features._to_yaml_list(),
                "splits": [{"name": "train", "num_examples": int(ds.n_episodes)}],
            },
        ],
    }
    return header


def dataset_card(ds: TrajectoryDataset, repo_id: str, layout: dict[str, tuple[tuple, np.dtype]]) -> str:
    """README.md of an HF export: YAML header (configs, data_files, features), description, loading, pushing."""
    import yaml

    spec = ds.spec
    header = _card_header(ds, layout)
    obs = (
        f"images [N, H, W, C] = {[spec.n_agents, *spec.obs_shape]} uint8"
        if spec.obs_kind == "image"
        else f"state vectors [N, D] = {[spec.n_agents, *spec.obs_shape]} float32 (agent i uses the first "
        f"obs_valid_size[i] = {list(spec.obs_valid_size)} entries)"
    )
    act = (
        f"[N, A] = {[spec.n_agents, spec.act_size]} float32 in [-1, 1]"
        if spec.act_kind == "continuous"
        else f"[N] int64 choices in [0, {spec.act_size})"
    )
    labels = ", ".join(f"`labels.{k}` {list(v)}" for k, v in spec.labels.items()) or "none"
    return f"""---
{yaml.safe_dump(header, sort_keys=False).rstrip()}
---

# {repo_id}: multi-agent trajectories of `{spec.env_id}`

Joint trajectories of a team of {spec.n_agents} agents in `{spec.env_id}`, collected with ma2cl
(behaviour policy: `{json.dumps(ds.meta.get("policy"))}`): {ds.n_episodes} episodes, {ds.n_steps} steps
at {spec.control_hz:g} Hz. Exported from the native ma2cl format (HDF5) with `ma2cl export --to hf`.

## Layout
- config `steps` (`{STEPS_DIR}/*.parquet`): one row per step, episodes back to back. `episode_index` (0..E-1),
  `step_index` (t inside the episode), `index` (row over the whole dataset);
  `obs` {obs}; `actions` {act};
  `reward` float32 team reward after action t; `terminated`, `truncated` bool after action t;
  `global_state` [S] = [{spec.global_state_size}] float32; labels: {labels}.
  `obs[t]` is the observation before action t.
- config `episodes` (`{EPISODES_FILE}`): one row per episode: `episode_index`, `index` (collection index),
  `seed` (environment reset seed), `length`, `return`, `final_obs` (observation after the last action),
  `split` (train/val/test from a hash of the seed, as in ma2cl).
- `ma2cl.json`: the native manifest (environment spec with all options, collection metadata) and the
  column layout; `ma2cl export DIR --to native --out NATIVE` rebuilds the native dataset from it.

## Environment spec
```json
{json.dumps(spec.to_json(), indent=2)}
```

## Loading
```python
import datasets
steps = datasets.load_dataset("parquet", data_files="{STEPS_DIR}/*.parquet", split="train")
steps = steps.with_format("numpy")             # obs as arrays; add dtype=np.uint8 for images
episodes = datasets.load_dataset("parquet", data_files="{EPISODES_FILE}", split="train")
```
Run it in this directory (or give full paths); it works offline (`HF_HUB_OFFLINE=1`).

## Pushing to the Hub (a separate step; nothing here touches the network)
```python
from huggingface_hub import HfApi
HfApi().create_repo("{repo_id}", repo_type="dataset", exist_ok=True)
HfApi().upload_folder(repo_id="{repo_id}", repo_type="dataset", folder_path=".")
```
Upload the folder as written: `Dataset.push_to_hub` would rewrite the parquet files without compression
of the nested array columns (datasets issue 8671).
"""


# ---------------------------------------------------------------------- HF import
def is_hf_export(path: Path) -> bool:
    f = Path(path) / MA2CL_JSON
    if not f.is_file():
        return False
    try:
        return json.loads(f.read_text()).get("format") == HF_FORMAT
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        return False


def import_hf(src: Path, out: Path, show_progress: bool = True) -> dict:
    """Rebuild the native dataset ``out`` from the HF export ``src`` (same arrays, indices, seeds, manifest)."""
    src = Path(src)
    doc, spec = read_ma2cl_json(src / MA2CL_JSON, HF_FORMAT)
    out = check_new_output(out)
    layout = decode_layout(doc.get("steps_layout", {}), str(src / MA2CL_JSON))
    columns: dict = doc.get("columns") or {}
    needed = list(STEP_COLUMNS) + [f"labels/{k}" for k in spec.labels]
    missing = [f for f in needed if f not in columns or columns[f] not in layout]
    if missing or "episode_index" not in layout:
        raise UserError(
            f"{src / MA2CL_JSON}: field 'columns' lacks {missing or ['episode_index']}; the export is incomplete"
        )
    episode_table = read_episode_table(src / doc.get("episodes_file", EPISODES_FILE), spec)
    files = [src / f for f in doc.get("files", [])]
    read_cols = {"episode_index": layout["episode_index"], **{columns[f]: layout[columns[f]] for f in needed}}

    def chunks():
        for f in files:
            t = read_table(f, read_cols)
            yield t["episode_index"], {f: t[columns[f]] for f in needed}

    n = write_native(
        out, spec, doc["source"], episode_table, split_episodes(chunks(), str(src)), str(src), show_progress
    )
    return {"format": "native", "out": str(out), "episodes": n, "steps": int(episode_table["length"].sum())}
