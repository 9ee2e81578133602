"""Native dataset format: round trips, splits, windows, validation, crash safety of the writer."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ma2cl.core.errors import UserError
from ma2cl.datasets.format import MANIFEST, Episode, split_of_seeds
from ma2cl.datasets.reader import open_dataset
from ma2cl.datasets.synthetic import expected_step_value, synthetic_episode, synthetic_episodes, synthetic_spec
from ma2cl.datasets.writer import ShardWriter, shard_name, write_dataset, write_manifest

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]


def _concat(episodes, field):
    if field.startswith("labels/"):
        return np.concatenate([e.labels[field[7:]] for e in episodes])
    return np.concatenate([getattr(e, field) for e in episodes])


@pytest.mark.parametrize("kind,act_kind", [("state", "continuous"), ("image", "continuous"), ("state", "discrete")])
def test_round_trip_every_field(tmp_path, kind, act_kind):
    spec = synthetic_spec(kind, act_kind=act_kind, act_size=5 if act_kind == "discrete" else 2)
    episodes = synthetic_episodes(spec, [7, 1, 12, 4], seed=3)
    write_dataset(tmp_path / "d", spec, episodes, meta={"policy": "random"})
    ds = open_dataset(tmp_path / "d")
    assert ds.spec == spec and ds.meta["policy"] == "random" and ds.meta["env_id"] == spec.env_id
    assert ds.n_episodes == 4 and ds.n_steps == 24
    np.testing.assert_array_equal(ds.episode_length, [7, 1, 12, 4])
    np.testing.assert_array_equal(ds.episode_start, [0, 7, 8, 20])
    np.testing.assert_array_equal(ds.episode_seed, [e.seed for e in episodes])
    np.testing.assert_allclose(ds.episode_return, [e.reward.astype(np.float64).sum() for e in episodes])
    for field in ("obs", "actions", "reward", "terminated", "truncated", "global_state", "labels/position"):
        got = ds.read(field)
        want = _concat(episodes, field)
        assert got.dtype == want.dtype, field
        np.testing.assert_array_equal(got, want, err_msg=field)
    np.testing.assert_array_equal(ds.read("final_obs"), np.stack([e.final_obs for e in episodes]))
    # a subset, in the order asked for
    np.testing.assert_array_equal(ds.read("obs", np.array([2, 0])), np.concatenate([episodes[2].obs, episodes[0].obs]))
    assert ds.read("actions").dtype == (np.int64 if act_kind == "discrete" else np.float32)


def test_splits_are_70_10_20_by_seed_and_stable():
    seeds = np.arange(20000) * 7919 + 11
    split = split_of_seeds(seeds)
    frac = np.bincount(split, minlength=3) / len(seeds)
    np.testing.assert_allclose(frac, [0.7, 0.1, 0.2], atol=0.015)
    # depends on the seed only: a different order or subset gives the same assignment per seed
    perm = np.random.default_rng(0).permutation(len(seeds))[:5000]
    np.testing.assert_array_equal(split_of_seeds(seeds[perm]), split[perm])


def test_dataset_splits_partition_the_episodes(tmp_path):
    spec = synthetic_spec("state")
    write_dataset(tmp_path / "d", spec, synthetic_episodes(spec, [3] * 60))
    ds = open_dataset(tmp_path / "d")
    parts = [ds.split(s) for s in ("train", "val", "test")]
    assert sorted(np.concatenate(parts).tolist()) == list(range(60))
    assert all(len(p) > 0 for p in parts)
    np.testing.assert_array_equal(ds.split("all"), np.arange(60))
    with pytest.raises(UserError, match="split"):
        ds.split("validation")


def _check_windows(ds, batch, k):
    """Every window holds consecutive steps t-k..t of one episode (obs encodes seed and step)."""
    seeds = ds.episode_seed[batch["episode"]]
    t = batch["t"][:, None] + np.arange(-k, 1)[None, :]
    assert (t >= 0).all()
    assert (batch["t"] < ds.episode_length[batch["episode"]]).all()
    want = expected_step_value(seeds[:, None], t)
    np.testing.assert_allclose(batch["obs"][:, :, 0, 0], want.astype(np.float32))
    np.testing.assert_allclose(batch["global_state"][:, :, 0], want.astype(np.float32))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lengths=st.lists(st.integers(1, 9), min_size=1, max_size=12), k=st.integers(0, 4), seed=st.integers(0, 99))
def test_windows_never_cross_an_episode_boundary(tmp_path_factory, lengths, k, seed):
    spec = synthetic_spec("state", n_agents=2, obs_size=3)
    path = tmp_path_factory.mktemp("w") / "d"
    write_dataset(path, spec, synthetic_episodes(spec, lengths, seed=seed))
    ds = open_dataset(path)
    n_windows = sum(max(L - k, 0) for L in lengths)
    if n_windows == 0:
        with pytest.raises(UserError, match="no window"):
            ds.windows(k=k, split="all")
        return
    fields = ("obs", "global_state", "actions")
    cached = ds.windows(k=k, split="all", fields=fields, cache=True)
    disk = ds.windows(k=k, split="all", fields=fields, cache=False)
    assert len(cached) == len(disk) == n_windows
    everything = cached.get_batch(np.arange(n_windows))
    _check_windows(ds, everything, k)
    # every (episode, t) with t >= k appears exactly once
    pairs = set(zip(everything["episode"].tolist(), everything["t"].tolist()))
    assert pairs == {(e, t) for e, L in enumerate(lengths) for t in range(k, L)}
    from_disk = disk.get_batch(np.arange(n_windows))
    for f in fields + ("episode", "t"):
        np.testing.assert_array_equal(everything[f], from_disk[f])
    assert everything["obs"].shape == (n_windows, k + 1, 2, 3)


def test_item_and_sample_shapes_and_determinism(tmp_path):
    spec = synthetic_spec("image", n_agents=3, hw=(12, 16))
    write_dataset(tmp_path / "d", spec, synthetic_episodes(spec, [20, 15, 30, 8] * 3))
    ds = open_dataset(tmp_path / "d")
    w = ds.windows(k=2, split="train", fields=("obs", "actions", "reward"), cache=False)
    item = w[5]
    assert item["obs"].shape == (3, 3, 12, 16, 4) and item["obs"].dtype == np.uint8
    assert item["actions"].shape == (3, 3, 2) and item["reward"].shape == (3,)
    assert isinstance(item["episode"], int) and isinstance(item["t"], int) and item["t"] >= 2
    # image marker pixel: channel 0 is the step index, channel 2 the seed
    seed = ds.episode_seed[item["episode"]]
    np.testing.assert_array_equal(item["obs"][:, 0, 0, 0, 0], np.arange(item["t"] - 2, item["t"] + 1) % 256)
    assert (item["obs"][:, :, 0, 0, 2] == seed % 256).all()
    a = list(w.batches(batch=16, seed=7, steps=3))
    b = list(w.batches(batch=16, seed=7, steps=3))
    c = list(w.batches(batch=16, seed=8, steps=3))
    assert all(np.array_equal(x["obs"], y["obs"]) for x, y in zip(a, b))
    assert not all(np.array_equal(x["t"], y["t"]) and np.array_equal(x["episode"], y["episode"]) for x, y in zip(a, c))
    assert a[0]["obs"].shape == (16, 3, 3, 12, 16, 4)
    assert set(a[0]["episode"].tolist()) <= set(ds.split("train").tolist())
    cached = ds.windows(k=2, split="train", fields=("obs", "actions", "reward"), cache=True)
    s1 = cached.sample(32, np.random.default_rng(1))
    s2 = w.sample(32, np.random.default_rng(1))
    for f in ("obs", "actions", "reward", "episode", "t"):
        np.testing.assert_array_equal(s1[f], s2[f])


def test_dataloader_workers_give_the_same_stream(tmp_path):
    spec = synthetic_spec("state")
    write_dataset(tmp_path / "d", spec, synthetic_episodes(spec, [25, 40, 13, 30] * 4))
    ds = open_dataset(tmp_path / "d")
    ds.read("obs")  # open files in the parent first: workers must not reuse these handles
    w = ds.windows(k=1, split="all", fields=("obs", "global_state"), cache=False)
    want = list(w.batches(batch=8, seed=3, steps=6))
    got = list(w.loader(batch=8, seed=3, steps=6, workers=2))
    assert len(got) == 6
    for x, y in zip(want, got):
        assert isinstance(y["obs"], torch.Tensor) and tuple(y["obs"].shape) == (8, 2, 3, 8)
        for f in ("obs", "global_state", "episode", "t"):
            np.testing.assert_array_equal(x[f], y[f].numpy())


# ----------------------------------------------------------------------------- validation


def test_bad_episodes_are_rejected(tmp_path):
    spec = synthetic_spec("state")
    ep = synthetic_episode(spec, 5, 0)
    bad = Episode(**{**ep.__dict__, "actions": ep.actions[:, :2, :]})
    with pytest.raises(UserError, match="field 'actions' has shape"):
        write_dataset(tmp_path / "a", spec, [bad])
    bad = Episode(**{**ep.__dict__, "labels": {}})
    with pytest.raises(UserError, match="labels"):
        write_dataset(tmp_path / "b", spec, [bad])
    write_dataset(tmp_path / "c", spec, [ep])
    with pytest.raises(UserError, match="already holds a dataset"):
        write_dataset(tmp_path / "c", spec, [ep])


@pytest.mark.parametrize("field", ["obs", "reward", "global_state", "labels", "final_obs"])
def test_non_finite_values_are_refused_naming_episode_step_and_field(tmp_path, field):
    spec = synthetic_spec("state")
    good, ep = synthetic_episodes(spec, [6, 5])
    arrays = {
        "obs": ep.obs,
        "reward": ep.reward,
        "global_state": ep.global_state,
        "labels": ep.labels["position"],
        "final_obs": ep.final_obs,
    }
    where = {"obs": (3, 1, 2), "reward": (2,), "global_state": (4, 0), "labels": (1, 2, 0), "final_obs": (0, 0)}
    bad = np.array(arrays[field], dtype=np.float32)
    bad[where[field]] = np.nan if field != "reward" else np.inf
    if field == "labels":
        ep.labels = {**ep.labels, "position": bad}
    else:
        setattr(ep, field, bad)
    name = {"labels": "labels/position"}.get(field, field)
    step = {"obs": "step 3", "reward": "step 2", "global_state": "step 4", "labels": "step 1", "final_obs": "entry"}
    with pytest.raises(UserError, match=rf"episode 1: field '{name}' is .* at {step[field]}"):
        write_dataset(tmp_path / "d", spec, [good, ep])
    ds = open_dataset(tmp_path / "d")  # what was committed before the bad episode is kept
    assert ds.n_episodes == 1 and np.isfinite(ds.read("obs")).all()


@pytest.fixture()
def small_dataset(tmp_path):
    spec = synthetic_spec("state")
    write_dataset(tmp_path / "d", spec, synthetic_episodes(spec, [30, 20, 25]))
    return tmp_path / "d"


def test_missing_and_non_datasets(tmp_path):
    with pytest.raises(UserError, match="not found"):
        open_dataset(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="manifest.json not found"):
        open_dataset(tmp_path / "empty")


def test_corrupt_manifest_and_wrong_version(small_dataset):
    m = small_dataset / MANIFEST
    good = m.read_text()
    m.write_text(good[: len(good) // 2])
    with pytest.raises(UserError, match=r"manifest\.json: not valid JSON"):
        open_dataset(small_dataset)
    data = json.loads(good)
    m.write_text(json.dumps({**data, "schema_version": 99}))
    with pytest.raises(UserError, match=r"manifest\.json: field 'schema_version' is 99"):
        open_dataset(small_dataset)
    m.write_text(json.dumps({**data, "format": "robomimic"}))
    with pytest.raises(UserError, match="field 'format'"):
        open_dataset(small_dataset)
    spec = dict(data["spec"])
    del spec["n_agents"]
    m.write_text(json.dumps({**data, "spec": spec}))
    with pytest.raises(UserError, match="field 'spec'"):
        open_dataset(small_dataset)


def test_corrupt_and_truncated_shards(small_dataset, tmp_path):
    shard = small_dataset / shard_name(0, 0)
    raw = shard.read_bytes()
    for name, content in [
        ("garbage", b"not an hdf5 file at all" * 100),
        ("truncated", raw[: len(raw) // 2]),
        ("empty", b""),
    ]:
        d = tmp_path / name
        shutil.copytree(small_dataset, d)
        (d / shard.name).write_bytes(content)
        with pytest.raises(UserError, match=rf"{shard.name}: cannot be read as an HDF5 shard.*(corrupt|truncated)"):
            open_dataset(d)


def test_shard_of_a_wrong_version_or_other_dataset(small_dataset, tmp_path):
    import h5py

    d = tmp_path / "v"
    shutil.copytree(small_dataset, d)
    with h5py.File(d / shard_name(0, 0), "a") as f:
        f.attrs["schema_version"] = 7
    with pytest.raises(UserError, match="attribute 'schema_version' is 7"):
        open_dataset(d)
    other = tmp_path / "other"
    write_dataset(
        other, synthetic_spec("state", n_agents=5), synthetic_episodes(synthetic_spec("state", n_agents=5), [4])
    )
    d2 = tmp_path / "mixed"
    shutil.copytree(small_dataset, d2)
    shutil.copy(other / shard_name(0, 0), d2 / shard_name(1, 0))
    with pytest.raises(UserError, match=r"shard-01-000\.h5: attribute 'spec' differs .* \['n_agents'"):
        open_dataset(d2)


def test_spec_mismatch_names_the_field(small_dataset):
    ds = open_dataset(small_dataset)
    needed = synthetic_spec("state", obs_size=12)
    with pytest.raises(UserError, match=r"probe: dataset .*manifest\.json: field 'obs_shape' is \(8,\) but \(12,\)"):
        ds.check_spec(needed, "probe")
    ds.check_spec(synthetic_spec("state"), "probe")  # the same spec passes
    with pytest.raises(UserError, match="unknown field 'labels/velocity'"):
        ds.read("labels/velocity")


# ----------------------------------------------------------------------------- crash safety

WRITER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from ma2cl.datasets.synthetic import synthetic_spec, synthetic_episode
    from ma2cl.datasets.writer import ShardWriter, write_manifest, shard_name
    out = Path(sys.argv[1]); spec = synthetic_spec(sys.argv[2], n_agents=3)
    write_manifest(out, spec)
    w = ShardWriter(out / shard_name(0, 0), spec)
    for e in range(100000):
        w.append(synthetic_episode(spec, 20 + (e * 7) % 30, 1000 + e), e)
        print(e, flush=True)
""")


@pytest.mark.parametrize("kind", ["state", "image"])
def test_sigkill_during_writing_keeps_every_committed_episode(tmp_path, kind):
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    for trial, delay in enumerate((0.0, 0.15, 0.4)):
        out = tmp_path / f"d{trial}"
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT.parent)}
        p = subprocess.Popen([sys.executable, str(script), str(out), kind], stdout=subprocess.PIPE, env=env, text=True)
        committed = -1
        while committed < 3:  # wait for a few committed episodes, then kill at a random moment
            line = p.stdout.readline()
            assert line, "writer exited early"
            committed = int(line)
        time.sleep(delay)
        p.send_signal(signal.SIGKILL)
        p.wait()
        ds = open_dataset(out)
        assert ds.n_episodes >= committed + 1
        np.testing.assert_array_equal(ds.episode_index, np.arange(ds.n_episodes))
        for e in range(ds.n_episodes):
            want = synthetic_episode(ds.spec, 20 + (e * 7) % 30, 1000 + e)
            got = ds.read("obs", np.array([e]))
            np.testing.assert_array_equal(got, want.obs)
            np.testing.assert_array_equal(ds.read("reward", np.array([e])), want.reward)
        w = ds.windows(k=1, split="all", fields=("obs",), cache=False)
        assert len(w) == ds.n_steps - ds.n_episodes
        # a killed shard cannot be appended to; a new shard next to it is fine and is read with it
        with ShardWriter(out / shard_name(1, 0), ds.spec) as writer:
            writer.append(synthetic_episode(ds.spec, 5, 99), ds.n_episodes + 10)
        assert open_dataset(out).n_episodes == ds.n_episodes + 1


def test_manifest_alone_is_an_empty_dataset(tmp_path):
    spec = synthetic_spec("state")
    write_manifest(tmp_path / "d", spec)
    ds = open_dataset(tmp_path / "d")
    assert ds.n_episodes == 0 and ds.n_steps == 0 and ds.read("obs").shape == (0, 3, 8)
    with pytest.raises(UserError, match="no window"):
        ds.windows(k=1, split="all")
