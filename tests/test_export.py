"""Exports: native -> LeRobot v3 / HF parquet -> native round trips, loading with LeRobot and datasets, errors."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from ma2cl.core.errors import UserError
from ma2cl.datasets.export_hf import export_hf, import_hf, read_table, split_episodes, write_table
from ma2cl.datasets.export_lerobot import export_lerobot, import_lerobot
from ma2cl.datasets.jobs import ExportConfig, export
from ma2cl.datasets.reader import open_dataset
from ma2cl.datasets.synthetic import synthetic_episode, synthetic_spec
from ma2cl.datasets.writer import ShardWriter, shard_name, write_manifest

torch.set_num_threads(1)

FIELDS = ("obs", "actions", "reward", "terminated", "truncated", "global_state", "final_obs")
COLLECTION_INDICES = (4, 0, 9)
"""Not 0..E-1 (as after a resumed collection with gaps): an import must keep them."""


def _native(
    path: Path,
    kind: str = "state",
    act_kind: str = "continuous",
    lengths=(5, 1, 6),
    shards: int = 1,
    options: dict | None = None,
) -> Path:
    """A native dataset whose episodes have collection indices COLLECTION_INDICES, split over ``shards``."""
    spec = synthetic_spec(
        kind, n_agents=2 if kind == "image" else 3, act_kind=act_kind, act_size=4 if act_kind == "discrete" else 2
    )
    if options:
        spec = dataclasses.replace(spec, options=options)
    write_manifest(path, spec, {"policy": {"name": "random"}})
    writers = [ShardWriter(path / shard_name(0, w), spec) for w in range(shards)]
    for j, (index, length) in enumerate(zip(COLLECTION_INDICES, lengths)):
        ep = synthetic_episode(spec, length, seed=1000 + 7 * index, terminated=j == 0)
        writers[j % shards].append(ep, index)
    for w in writers:
        w.close()
    return path


def _assert_same_dataset(a_path: Path, b_path: Path) -> None:
    a, b = open_dataset(a_path), open_dataset(b_path)
    assert a.manifest == b.manifest  # spec, meta, created: the import rebuilds them exactly
    for name in ("episode_index", "episode_seed", "episode_length", "episode_return"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    for field in [*FIELDS, *(f"labels/{k}" for k in a.spec.labels)]:
        x, y = a.read(field), b.read(field)
        assert x.dtype == y.dtype and x.shape == y.shape, field
        np.testing.assert_array_equal(x, y, err_msg=field)


@pytest.mark.parametrize("kind,act_kind", [("state", "continuous"), ("image", "continuous"), ("state", "discrete")])
def test_hf_round_trip_is_exact(tmp_path, kind, act_kind):
    src = _native(tmp_path / "native", kind, act_kind, shards=2)
    summary = export_hf(src, tmp_path / "hf", show_progress=False, rows_bytes=1)  # one file per episode
    assert summary["episodes"] == 3 and summary["steps"] == 12
    assert len(list((tmp_path / "hf" / "data").glob("*.parquet"))) == 3
    export(ExportConfig(tmp_path / "hf", to="native", out=tmp_path / "back", progress=False))  # auto-detected
    _assert_same_dataset(src, tmp_path / "back")


@pytest.mark.parametrize("kind,act_kind", [("state", "continuous"), ("image", "continuous"), ("state", "discrete")])
def test_lerobot_round_trip_is_exact(tmp_path, kind, act_kind):
    src = _native(tmp_path / "native", kind, act_kind, options={"rgb_fourth": "depth"} if kind == "image" else None)
    export(ExportConfig(src, to="lerobot", out=tmp_path / "lr", progress=False))
    info = json.loads((tmp_path / "lr" / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 48 and info["total_episodes"] == 3
    assert info["robot_type"] == "synthetic/" + kind
    features = info["features"]
    if kind == "image":
        for i in range(2):
            assert features[f"observation.images.agent_{i}"]["shape"] == [48, 64, 3]
            assert features[f"observation.images.agent_{i}_depth"]["shape"] == [48, 64, 3]
        assert "observation.state" not in features
    else:
        assert features["observation.state"]["names"][:2] == ["agent_0_obs_0", "agent_0_obs_1"]
        assert features["observation.state"]["names"][8] == "agent_1_obs_0"
    assert features["observation.environment_state"]["shape"] == [5]
    assert features["labels.position"]["names"][3] == "agent_1_position_0"
    assert {"next.reward", "next.done", "next.terminated", "next.truncated", "action"} <= set(features)
    export(ExportConfig(tmp_path / "lr", to="native", out=tmp_path / "back", progress=False, source="lerobot"))
    _assert_same_dataset(src, tmp_path / "back")


def test_lerobot_windows_match_the_native_sampler(tmp_path):
    """LeRobotDataset with delta_timestamps gives our (t-1, t) windows; padding marks the episode starts."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    src = _native(tmp_path / "native", "image", lengths=(3, 1, 4))
    export_lerobot(src, tmp_path / "lr", repo_id="test/windows", show_progress=False)
    ds = open_dataset(src)
    fps = ds.spec.control_hz
    keys = ["observation.images.agent_1", "observation.images.agent_1_ch3", "action", "next.reward"]
    lr = LeRobotDataset(
        "test/windows", root=tmp_path / "lr", video_backend="pyav", delta_timestamps={k: [-1 / fps, 0.0] for k in keys}
    )
    assert len(lr) == ds.n_steps == 8
    windows = ds.windows(k=1, split="all", fields=("obs", "actions", "reward"), cache=True)
    assert len(windows) == 8 - 3  # one fewer window per episode
    for w in range(len(windows)):
        item = windows[w]
        row = int(ds.episode_start[item["episode"]] + item["t"])
        got = lr[row]
        assert int(got["episode_index"]) == item["episode"] and int(got["frame_index"]) == item["t"]
        for k in keys:
            assert not got[f"{k}_is_pad"].any()
        rgb = torch.round(got["observation.images.agent_1"] * 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
        np.testing.assert_array_equal(rgb, item["obs"][:, 1, :, :, :3])
        fourth = torch.round(got["observation.images.agent_1_ch3"] * 255).to(torch.uint8).numpy()
        for c in range(3):  # the 4th channel, replicated into 3
            np.testing.assert_array_equal(fourth[:, c], item["obs"][:, 1, :, :, 3])
        np.testing.assert_array_equal(got["action"].numpy(), item["actions"].reshape(2, -1))
        np.testing.assert_array_equal(got["next.reward"].numpy(), item["reward"])
    for e in range(ds.n_episodes):  # t = 0: t-1 is clamped to t and flagged as padding
        got = lr[int(ds.episode_start[e])]
        assert got["action_is_pad"].tolist() == [True, False]
        np.testing.assert_array_equal(got["action"][0].numpy(), got["action"][1].numpy())


def test_hf_export_loads_with_datasets_offline(tmp_path):
    import datasets

    src = _native(tmp_path / "native", "image")
    export_hf(src, tmp_path / "hf", show_progress=False)
    ds = open_dataset(src)
    steps = datasets.load_dataset(
        "parquet",
        data_files=str(tmp_path / "hf" / "data" / "*.parquet"),
        split="train",
        cache_dir=str(tmp_path / "cache"),
    )
    assert isinstance(steps.features["obs"], datasets.Array4D) and steps.features["obs"].shape == (2, 48, 64, 4)
    assert len(steps) == ds.n_steps
    arr = steps.with_format("numpy")
    obs = np.stack([r["obs"] for r in arr]).astype(np.uint8)
    np.testing.assert_array_equal(obs, ds.read("obs"))
    np.testing.assert_array_equal(arr["actions"], ds.read("actions"))
    np.testing.assert_array_equal(arr["reward"], ds.read("reward"))
    np.testing.assert_array_equal(arr["labels.position"], ds.read("labels/position"))
    np.testing.assert_array_equal(arr["episode_index"], np.repeat(np.arange(3), ds.episode_length))
    np.testing.assert_array_equal(arr["step_index"], np.concatenate([np.arange(n) for n in ds.episode_length]))
    episodes = datasets.load_dataset(
        "parquet",
        data_files=str(tmp_path / "hf" / "episodes" / "*.parquet"),
        split="train",
        cache_dir=str(tmp_path / "cache"),
    ).with_format("numpy")
    np.testing.assert_array_equal(episodes["index"], ds.episode_index)
    assert ds.episode_index.tolist() == sorted(COLLECTION_INDICES)
    np.testing.assert_array_equal(episodes["seed"], ds.episode_seed)
    # every column of every file is zstd-compressed (Dataset.to_parquet would leave nested lists plain)
    for f in (tmp_path / "hf").rglob("*.parquet"):
        meta = pq.ParquetFile(f).metadata
        codecs = {
            meta.row_group(g).column(c).compression for g in range(meta.num_row_groups) for c in range(meta.num_columns)
        }
        assert codecs == {"ZSTD"}, f
    card = (tmp_path / "hf" / "README.md").read_text()
    assert card.startswith("---\n") and "config_name: steps" in card and "array4_d" in card
    assert 'load_dataset("parquet"' in card and "upload_folder" in card and '"env_id": "synthetic/image"' in card


@pytest.mark.parametrize(
    "env,options,fps,image_keys",
    [
        ("mamujoco/HalfCheetah-2x3", {}, 20, []),
        ("drones/flock", {"obs": "rgb", "agents": 2}, 48, ["agent_0", "agent_0_depth", "agent_1", "agent_1_depth"]),
    ],
)
def test_real_collected_dataset_round_trips(tmp_path, env, options, fps, image_keys):
    from ma2cl.collect.collector import CollectConfig, collect
    from ma2cl.collect.registry import EnvConfig

    src = tmp_path / "collected"
    collect(
        CollectConfig(
            env=EnvConfig(env=env, episode_steps=8, **options), policy="random", episodes=2, out=src, progress=False
        )
    )
    export_lerobot(src, tmp_path / "lr", show_progress=False)
    import_lerobot(tmp_path / "lr", tmp_path / "from_lr", show_progress=False)
    _assert_same_dataset(src, tmp_path / "from_lr")
    export_hf(src, tmp_path / "hf", show_progress=False)
    import_hf(tmp_path / "hf", tmp_path / "from_hf", show_progress=False)
    _assert_same_dataset(src, tmp_path / "from_hf")
    info = json.loads((tmp_path / "lr" / "meta" / "info.json").read_text())
    assert info["fps"] == fps
    assert (
        sorted(k[len("observation.images.") :] for k in info["features"] if k.startswith("observation.images."))
        == image_keys
    )


def test_command_line_export_and_errors(tmp_path, capsys):
    from ma2cl.core.cli import main

    src = _native(tmp_path / "native")
    with pytest.raises(SystemExit) as e:
        main(["export", str(src), "--to", "hf", "--out", str(tmp_path / "hf"), "--no-progress"])
    assert e.value.code == 0 and "3 episodes, 12 steps" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        main(["export", str(tmp_path / "hf"), "--to", "native", "--from", "lerobot", "--out", str(tmp_path / "n")])
    assert e.value.code == 2
    assert "not a LeRobot dataset (meta/info.json not found)" in capsys.readouterr().err


def test_export_errors_name_the_problem(tmp_path):
    src = _native(tmp_path / "native")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    with pytest.raises(UserError, match="--out .*full: already exists and is not empty"):
        export(ExportConfig(src, to="hf", out=tmp_path / "full", progress=False))
    with pytest.raises(UserError, match="--from hf: only used with --to native"):
        export(ExportConfig(src, to="hf", out=tmp_path / "o", progress=False, source="hf"))
    with pytest.raises(UserError, match="not an export"):
        export(ExportConfig(src, to="native", out=tmp_path / "o", progress=False))
    with pytest.raises(UserError, match="manifest.json not found"):
        export(ExportConfig(tmp_path / "full", to="lerobot", out=tmp_path / "o", progress=False))
    export_hf(src, tmp_path / "hf", show_progress=False)
    doc = json.loads((tmp_path / "hf" / "ma2cl.json").read_text())
    (tmp_path / "hf" / "ma2cl.json").write_text(json.dumps({**doc, "export_version": 99}))
    with pytest.raises(UserError, match="field 'export_version' is 99"):
        import_hf(tmp_path / "hf", tmp_path / "o", show_progress=False)
    (tmp_path / "hf" / "ma2cl.json").write_text(json.dumps(doc))
    (tmp_path / "hf" / doc["files"][0]).unlink()
    with pytest.raises(UserError, match="steps-00000.parquet: file not found"):
        import_hf(tmp_path / "hf", tmp_path / "o2", show_progress=False)


def test_parquet_row_groups_and_episode_regrouping(tmp_path):
    """Small row groups read back whole; rows regroup into episodes across chunk boundaries."""
    rows = np.arange(7 * 2 * 3, dtype=np.float32).reshape(7, 2, 3)
    layout = {"x": ((2, 3), np.dtype(np.float32)), "flag": ((), np.dtype(bool))}
    write_table(
        tmp_path / "t.parquet", {"x": rows, "flag": rows[:, 0, 0] > 10}, layout, group_bytes=2 * 25
    )  # rows of 24 + 1 bytes
    assert pq.ParquetFile(tmp_path / "t.parquet").metadata.num_row_groups == 4
    back = read_table(tmp_path / "t.parquet", layout)
    np.testing.assert_array_equal(back["x"], rows)
    np.testing.assert_array_equal(back["flag"], rows[:, 0, 0] > 10)
    chunks = [(np.array([0, 0, 1]), {"v": np.array([1, 2, 3])}), (np.array([1, 1, 2]), {"v": np.array([4, 5, 6])})]
    got = [(e, a["v"].tolist()) for e, a in split_episodes(chunks, "t")]
    assert got == [(0, [1, 2]), (1, [3, 4, 5]), (2, [6])]
    with pytest.raises(UserError, match="episode_index jumps to 2 after 0"):
        list(split_episodes([(np.array([0, 2]), {"v": np.array([1, 2])})], "t"))
    with pytest.raises(UserError, match="not ordered by episode_index"):
        list(split_episodes([(np.array([1, 0]), {"v": np.array([1, 2])})], "t"))


@pytest.mark.parametrize("damage", ["garbled", "truncated"])
def test_a_failed_import_leaves_nothing_that_looks_like_a_dataset(tmp_path, damage):
    src = _native(tmp_path / "native", lengths=(5, 1, 6))
    export_lerobot(src, tmp_path / "lr", show_progress=False)
    (data,) = sorted((tmp_path / "lr" / "data").glob("*/*.parquet"))
    raw = data.read_bytes()
    data.write_bytes(raw[: len(raw) // 2] if damage == "truncated" else raw[:4] + b"\0" * (len(raw) - 8) + raw[-4:])
    with pytest.raises(UserError, match=rf"{data.name}: cannot be read as parquet"):
        import_lerobot(tmp_path / "lr", tmp_path / "back", show_progress=False)
    assert not (tmp_path / "back").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lr", "native"]  # no half-written folder either
    with pytest.raises(UserError, match="dataset directory not found"):
        open_dataset(tmp_path / "back")
