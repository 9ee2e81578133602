"""LeRobot v3.0 export of a native dataset (written with LeRobot's own API), and its import back.

LeRobot has no notion of agents, so a team is laid out like a bimanual robot (one robot, several
arms): per-agent vectors are concatenated with names prefixed ``agent_{i}_``, and every agent gets
its own camera key. Frame t of episode e holds:

    observation.state               [N*D] float32   state obs, agent-major (names agent_{i}_obs_{j};
                                                     padding entries beyond obs_valid_size: agent_{i}_pad_{j})
    observation.images.agent_{i}    (H, W, 3) image  channels 0..2 of agent i's image obs (RGB, PNG: lossless)
    observation.images.agent_{i}_<extra>             each further channel (e.g. depth) replicated to 3
                                                     channels (LeRobot rejects 4-channel images; PNG of
                                                     a replicated channel is lossless and viewable)
    observation.environment_state   [S] float32     global state
    action                          [N*A] float32   (discrete: [N] int64, names agent_{i}_action)
    next.reward                     [1] float32     team reward after action t
    next.done / next.terminated / next.truncated    [1] bool (done = terminated or truncated)
    labels.<name>                   spec.labels[name] flattened (names agent_{i}_<name>_{k} when the label
                                                     declares an agent axis, spec.label_agent_axis; none
                                                     for team-level labels; float32, integer/bool labels
                                                     keep their dtype; LeRobot's stats break on 2-D features)

``meta/ma2cl.json`` (beside LeRobot's meta) holds the native manifest (spec, meta) and this key
layout; ``meta/ma2cl_episodes.parquet`` the per-episode collection index, seed and final
observation, so :func:`import_lerobot` rebuilds the native dataset exactly.
"""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ma2cl.core.env import TeamSpec
from ma2cl.core.errors import UserError
from ma2cl.core.jsonio import read_json, write_json
from ma2cl.core.progress import progress
from ma2cl.datasets.export_hf import (
    EXPORT_VERSION,
    check_new_output,
    decode_layout,
    encode_layout,
    label_layout,
    open_source,
    read_episode_table,
    read_ma2cl_json,
    source_manifest,
    split_episodes,
    write_episode_table,
    write_native,
)
from ma2cl.datasets.writer import package_versions

LEROBOT_FORMAT = "ma2cl-lerobot-export"
MA2CL_JSON = "meta/ma2cl.json"
EPISODES_FILE = "meta/ma2cl_episodes.parquet"
FLAGS = ("done", "terminated", "truncated")
VIDEO_BACKEND = "pyav"
"""Named explicitly: LeRobot's default probe of torchcodec prints a long traceback without FFmpeg libraries."""


def channel_groups(spec: TeamSpec) -> list[tuple[str, list[int]]]:
    """Image keys of one agent: (suffix, channels of the native image). One channel is replicated to RGB.

    C >= 3: ("", [0, 1, 2]) then one key per further channel (channel 3 named by the env's
    ``rgb_fourth`` option, e.g. ``_depth``, else ``_ch3``). C < 3: one replicated key per channel.
    """
    c = int(spec.obs_shape[-1])
    if c >= 3:
        groups = [("", [0, 1, 2])]
        for ch in range(3, c):
            name = spec.options.get("rgb_fourth") if ch == 3 else None
            groups.append((f"_{name}" if isinstance(name, str) and name.isidentifier() else f"_ch{ch}", [ch]))
        return groups
    return [("" if ch == 0 else f"_ch{ch}", [ch]) for ch in range(c)]


def fps_of(spec: TeamSpec) -> int | float:
    """LeRobot's fps: control_hz as an int when it is one (1/dt of MuJoCo is 20.000000000000004)."""
    hz = float(spec.control_hz)
    return int(round(hz)) if abs(hz - round(hz)) < 1e-6 else hz


def lerobot_features(spec: TeamSpec, labels: dict[str, tuple[tuple, np.dtype]]) -> dict[str, dict]:
    """LeRobot ``features`` of an export (see the module docstring); ``labels``: labels/<name> -> layout."""
    n = spec.n_agents
    features: dict[str, dict] = {}
    if spec.obs_kind == "image":
        h, w, _ = spec.obs_shape
        for i in range(n):
            for suffix, _chans in channel_groups(spec):
                features[f"observation.images.agent_{i}{suffix}"] = {
                    "dtype": "image",
                    "shape": (int(h), int(w), 3),
                    "names": ["height", "width", "channels"],
                }
    else:
        d = int(spec.obs_shape[0])
        names = [f"agent_{i}_{'obs' if j < spec.obs_valid_size[i] else 'pad'}_{j}" for i in range(n) for j in range(d)]
        features["observation.state"] = {"dtype": "float32", "shape": (n * d,), "names": names}
    if spec.global_state_size > 0:
        features["observation.environment_state"] = {
            "dtype": "float32",
            "shape": (int(spec.global_state_size),),
            "names": [f"state_{j}" for j in range(spec.global_state_size)],
        }
    if spec.act_kind == "continuous":
        a = int(spec.act_size)
        names = [f"agent_{i}_{'act' if j < spec.act_valid_size[i] else 'pad'}_{j}" for i in range(n) for j in range(a)]
        features["action"] = {"dtype": "float32", "shape": (n * a,), "names": names}
    else:
        features["action"] = {"dtype": "int64", "shape": (n,), "names": [f"agent_{i}_action" for i in range(n)]}
    features["next.reward"] = {"dtype": "float32", "shape": (1,), "names": None}
    for flag in FLAGS:
        features[f"next.{flag}"] = {"dtype": "bool", "shape": (1,), "names": None}
    for field, (shape, dtype) in labels.items():
        name = field[len("labels/") :]
        size = int(np.prod(shape, dtype=np.int64))
        features[f"labels.{name}"] = {
            "dtype": np.dtype(dtype).name,
            "shape": (max(size, 1),),
            "names": label_feature_names(name, tuple(shape), spec.agent_axis(name)),
        }
    return features


def label_feature_names(name: str, shape: tuple[int, ...], agent_axis: int | None) -> list[str] | None:
    """Names of a label's flattened entries (C order of ``shape``): ``agent_{i}_<name>_{k}`` with i the
    index along the declared agent axis and k the entry's flat index among the agent's own entries;
    None for a team-level label (agent axis None) or an empty one."""
    if agent_axis is None or int(np.prod(shape, dtype=np.int64)) == 0:
        return None
    coords = np.indices(shape).reshape(len(shape), -1)  # [ndim, size], C order
    rest = [d for d in range(len(shape)) if d != agent_axis]
    within = np.ravel_multi_index(tuple(coords[rest]), tuple(shape[d] for d in rest)) if rest else coords[0] * 0
    return [f"agent_{i}_{name}_{k}" for i, k in zip(coords[agent_axis].tolist(), within.tolist())]


def frames_of_episode(spec: TeamSpec, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Native per-step arrays of one episode -> LeRobot key -> [T, *feature shape] (vectorised)."""
    t = len(arrays["reward"])
    n = spec.n_agents
    out: dict[str, np.ndarray] = {}
    obs = arrays["obs"]
    if spec.obs_kind == "image":
        for i in range(n):
            for suffix, chans in channel_groups(spec):
                img = obs[:, i, :, :, chans[0] : chans[-1] + 1]
                out[f"observation.images.agent_{i}{suffix}"] = np.ascontiguousarray(
                    np.repeat(img, 3, axis=-1) if len(chans) == 1 else img
                )
    else:
        out["observation.state"] = obs.reshape(t, -1)
    if spec.global_state_size > 0:
        out["observation.environment_state"] = arrays["global_state"]
    out["action"] = arrays["actions"].reshape(t, -1)
    out["next.reward"] = arrays["reward"].reshape(t, 1)
    done = arrays["terminated"] | arrays["truncated"]
    for flag, v in zip(FLAGS, (done, arrays["terminated"], arrays["truncated"])):
        out[f"next.{flag}"] = v.reshape(t, 1)
    for field, v in arrays.items():
        if field.startswith("labels/"):
            out[f"labels.{field[len('labels/') :]}"] = v.reshape(t, -1)  # flat: LeRobot's stats break on 2-D
    return out


def export_lerobot(
    src: Path, out: Path, repo_id: str = "local/ma2cl", show_progress: bool = True, image_writer_threads: int = 2
) -> dict:
    """Write ``src`` (a native dataset) as a LeRobot v3.0 dataset (PNG images, no video) into ``out``.

    Uses ``LeRobotDataset.create`` / ``add_frame`` / ``save_episode`` / ``finalize``; then adds
    ``meta/ma2cl.json`` and ``meta/ma2cl_episodes.parquet``. ``image_writer_threads``: LeRobot's PNG
    writer threads (2 took 20 s instead of 27 s for 1000 steps x 3 agents here). Returns a summary.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.utils import SuppressProgressBars

    ds = open_source(src)
    out = check_new_output(out)
    if out.exists():
        out.rmdir()  # LeRobot creates the root itself and refuses an existing one
    spec = ds.spec
    labels = label_layout(ds)
    features = lerobot_features(spec, labels)
    fields = ["obs", "actions", "reward", "terminated", "truncated", "global_state", *labels]
    lr = LeRobotDataset.create(
        repo_id,
        fps_of(spec),
        features,
        root=out,
        robot_type=spec.env_id,
        use_videos=False,
        video_backend=VIDEO_BACKEND,
        image_writer_threads=image_writer_threads,
    )
    task = f"{spec.env_id} ({json.dumps(ds.meta.get('policy'))} policy)"
    with (
        progress(ds.n_episodes, f"export lerobot {out.name}", unit="episodes", enabled=show_progress) as bar,
        SuppressProgressBars(),
    ):  # datasets' per-episode "Map" bars
        for e in range(ds.n_episodes):
            arrays = {f: ds.read(f, np.array([e])) for f in fields}
            frames = frames_of_episode(spec, arrays)
            for t in range(int(ds.episode_length[e])):
                lr.add_frame({**{k: v[t] for k, v in frames.items()}, "task": task})
            lr.save_episode()
            bar.update(1)
    lr.finalize()
    images = out / "images"  # LeRobot's temporary PNG folder, left empty after embedding
    if images.is_dir() and not any(p.is_file() for p in images.rglob("*")):
        shutil.rmtree(images)
    write_episode_table(out / EPISODES_FILE, ds)
    doc = {
        "format": LEROBOT_FORMAT,
        "export_version": EXPORT_VERSION,
        "repo_id": repo_id,
        "exported_with": package_versions(),
        "source": source_manifest(ds),
        "labels": encode_layout(labels),
        "image_channels": {s or "rgb": c for s, c in channel_groups(spec)} if spec.obs_kind == "image" else None,
        "keys": {k: {"dtype": v["dtype"], "shape": list(v["shape"])} for k, v in features.items()},
        "episodes_file": EPISODES_FILE,
        "episodes": ds.n_episodes,
        "steps": ds.n_steps,
    }
    write_json(out / MA2CL_JSON, doc)
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return {"format": "lerobot", "out": str(out), "episodes": ds.n_episodes, "steps": ds.n_steps, "bytes": size}


# ---------------------------------------------------------------------- import
def is_lerobot_export(path: Path) -> bool:
    return (Path(path) / "meta" / "info.json").is_file()


def _decode_png(cell, where: str) -> np.ndarray:
    from PIL import Image

    data = cell.get("bytes") if isinstance(cell, dict) else None
    if not data:
        raise UserError(
            f"{where}: an image cell has no embedded PNG bytes (the export was not finalized, or "
            f"images are stored as video, which this import does not read)"
        )
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def _native_arrays(
    spec: TeamSpec, table, labels: dict[str, tuple[tuple, np.dtype]], where: str
) -> dict[str, np.ndarray]:
    """One LeRobot data file (pyarrow table) -> native field -> [R, ...] (inverse of :func:`frames_of_episode`)."""
    from ma2cl.datasets.export_hf import from_arrow

    def col(key, shape, dtype):
        if key not in table.column_names:
            raise UserError(f"{where}: column '{key}' is missing; expected a ma2cl LeRobot export")
        return from_arrow(table.column(key), shape, dtype, f"{where}: column '{key}'")

    rows = table.num_rows
    n = spec.n_agents
    out: dict[str, np.ndarray] = {}
    if spec.obs_kind == "image":
        h, w, c = spec.obs_shape
        obs = np.empty((rows, n, h, w, c), np.uint8)
        for i in range(n):
            for suffix, chans in channel_groups(spec):
                key = f"observation.images.agent_{i}{suffix}"
                if key not in table.column_names:
                    raise UserError(f"{where}: column '{key}' is missing; expected a ma2cl LeRobot export")
                for r, cell in enumerate(table.column(key).to_pylist()):
                    img = _decode_png(cell, f"{where}: column '{key}'")
                    obs[r, i, :, :, chans[0] : chans[-1] + 1] = img[..., : len(chans)]
        out["obs"] = obs
    else:
        out["obs"] = col("observation.state", (n * spec.obs_shape[0],), np.float32).reshape(rows, n, -1)
    if spec.global_state_size > 0:
        out["global_state"] = col("observation.environment_state", (spec.global_state_size,), np.float32)
    else:
        out["global_state"] = np.zeros((rows, 0), np.float32)
    if spec.act_kind == "continuous":
        out["actions"] = col("action", (n * spec.act_size,), np.float32).reshape(rows, n, spec.act_size)
    else:
        out["actions"] = col("action", (n,), np.int64)
    out["reward"] = col("next.reward", (), np.float32)
    out["terminated"] = col("next.terminated", (), np.bool_)
    out["truncated"] = col("next.truncated", (), np.bool_)
    for field, (shape, dtype) in labels.items():
        key = f"labels.{field[len('labels/') :]}"
        size = int(np.prod(shape, dtype=np.int64))
        out[field] = col(key, () if size == 1 else (size,), dtype).reshape(rows, *shape)
    return out


def import_lerobot(src: Path, out: Path, show_progress: bool = True) -> dict:
    """Rebuild the native dataset ``out`` from a LeRobot export ``src`` written by :func:`export_lerobot`.

    Reads LeRobot's data files (``meta/info.json`` ``data_path``, all chunks in order) with pyarrow,
    decodes the PNG images, and takes seeds, collection indices and final observations from
    ``meta/ma2cl_episodes.parquet``.
    """
    src = Path(src)
    info_path = src / "meta" / "info.json"
    if not info_path.is_file():
        raise UserError(f"{src}: not a LeRobot dataset (meta/info.json not found)")
    info = read_json(info_path)
    if info.get("codebase_version") != "v3.0":
        raise UserError(f"{info_path}: field 'codebase_version' is {info.get('codebase_version')!r}, expected 'v3.0'")
    doc, spec = read_ma2cl_json(src / MA2CL_JSON, LEROBOT_FORMAT)
    out = check_new_output(out)
    labels = decode_layout(doc.get("labels") or {}, str(src / MA2CL_JSON))
    episode_table = read_episode_table(src / doc.get("episodes_file", EPISODES_FILE), spec)
    files = sorted((src / "data").glob("*/*.parquet"))
    if not files:
        raise UserError(f"{src / 'data'}: no parquet data files (the export is incomplete or was not finalized)")

    def chunks():
        for f in files:
            try:
                table = pq.read_table(f)
            except (pa.ArrowInvalid, OSError) as e:
                raise UserError(f"{f}: cannot be read as parquet ({str(e).splitlines()[0]})") from None
            ep = table.column("episode_index").to_numpy().astype(np.int64)
            frame = table.column("frame_index").to_numpy().astype(np.int64)
            yield ep, {**_native_arrays(spec, table, labels, str(f)), "_frame": frame}

    def checked():
        for e, arrays in split_episodes(chunks(), str(src / "data")):
            frame = arrays.pop("_frame")
            if not np.array_equal(frame, np.arange(len(frame))):
                raise UserError(f"{src / 'data'}: episode {e} has frame_index out of order; the export is corrupt")
            yield e, arrays

    n = write_native(out, spec, doc["source"], episode_table, checked(), str(src), show_progress)
    return {"format": "native", "out": str(out), "episodes": n, "steps": int(episode_table["length"].sum())}
