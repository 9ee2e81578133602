"""``ma2cl collect --ray``: the workers as Ray tasks on a local Ray instance (``ray.init(num_cpus=2)``)
give the local workers' dataset; a task killed midway or a Ctrl-C leaves a readable dataset that
``--resume`` (on Ray or locally) completes with every index once; errors are the local one-liners."""

from __future__ import annotations

import errno
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from ma2cl.collect import collector
from ma2cl.collect.collector import CollectConfig, _ShardWriteFailed, collect
from ma2cl.collect.registry import MamujocoOptions
from ma2cl.core.errors import UserError
from ma2cl.core.seeds import collection_episode_seed
from ma2cl.datasets.reader import open_dataset

pytestmark = pytest.mark.xdist_group("ray")  # one pytest worker starts the Ray instance (make test: --dist loadgroup)
ENV = MamujocoOptions(env="mamujoco/HalfCheetah-6x1", episode_steps=30)
PROC = Path("/proc")
FIELDS = ("obs", "actions", "reward", "global_state", "terminated", "truncated", "labels/root_pos")


def _cfg(out: Path, **kw) -> CollectConfig:
    return CollectConfig(env=ENV, out=out, progress=False, **{"episodes": 6, "workers": 2, "seed": 5, **kw})


@pytest.fixture(scope="module")
def local_ray():
    """A Ray instance on this machine with 2 CPUs, for the whole module; collect(--ray auto) uses it."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def _assert_every_index_once(out: Path, episodes: int) -> None:
    ds = open_dataset(out)
    np.testing.assert_array_equal(ds.episode_index, np.arange(episodes))
    np.testing.assert_array_equal(ds.episode_seed, [collection_episode_seed(5, e) for e in range(episodes)])
    assert ds.n_steps == 30 * episodes


def _committed(out: Path) -> int:
    """How many episodes ``out`` holds now (0 while it cannot be read yet)."""
    try:
        return open_dataset(out).n_episodes
    except UserError:
        return 0


def test_ray_tasks_collect_the_local_workers_dataset(local_ray, tmp_path):
    local = collect(_cfg(tmp_path / "local"))
    on_ray = collect(_cfg(tmp_path / "ray", ray="auto"))
    assert on_ray["episodes"] == local["episodes"] == 6 and on_ray["steps"] == 180
    assert sorted(w["shard"] for w in on_ray["workers"]) == ["shard-00-000.h5", "shard-00-001.h5"]
    a, b = open_dataset(tmp_path / "local"), open_dataset(tmp_path / "ray")
    assert [s.name for s in a.shards] == [s.name for s in b.shards]
    np.testing.assert_array_equal(a.episode_index, b.episode_index)
    np.testing.assert_array_equal(a.episode_seed, b.episode_seed)
    np.testing.assert_array_equal(a.episode_shard, b.episode_shard)  # the same indices in the same shards
    for field in FIELDS:
        np.testing.assert_array_equal(a.read(field), b.read(field), err_msg=field)
    assert [x["backend"] for x in b.meta["attempts"]] == ["ray"] and a.meta["attempts"][0]["backend"] == "local"
    assert not (tmp_path / "ray" / ".lock").exists()


@pytest.mark.skipif(not (PROC / "self" / "fd").exists(), reason="finds the task's process through /proc")
def test_a_killed_task_is_one_line_and_a_ray_resume_fills_exactly_the_missing_indices(
    local_ray, tmp_path, writer_pid, capsys
):
    out = tmp_path / "d"
    shard = out / "shard-00-001.h5"

    def kill_the_second_task() -> None:
        deadline = time.time() + 60
        while time.time() < deadline and _committed(out) < 20:
            time.sleep(0.05)
        pid = writer_pid(shard)
        if pid is not None:
            os.kill(pid, signal.SIGKILL)

    killer = threading.Thread(target=kill_the_second_task, daemon=True)
    killer.start()
    with pytest.raises(UserError) as e:
        collect(_cfg(out, episodes=4000, ray="auto"))
    killer.join()
    ds = open_dataset(out)
    kept, top = ds.n_episodes, int(ds.episode_index.max())
    assert 20 <= kept < 4000 and not (out / ".lock").exists()
    assert str(e.value).startswith(f"collect: the Ray task writing {shard} died (WorkerCrashedError: ")
    assert str(e.value).endswith(
        f"); the {kept} episodes committed so far are kept: run the same command with --resume to collect the rest"
    )
    time.sleep(1.0)  # the other task was cancelled: nothing more is written
    assert open_dataset(out).n_episodes == kept
    from ma2cl.core.cli import main

    args = ["collect", ENV.env, "--episode-steps", "30", "--seed", "5", "--workers", "2", "--no-progress"]
    with pytest.raises(SystemExit) as ended:
        main([*args, "--episodes", str(top + 4), "--out", str(out), "--ray", "auto", "--resume"])
    assert ended.value.code == 0
    assert capsys.readouterr().out.splitlines()[-1] == (
        f"collect: {out}: {top + 4} episodes, {30 * (top + 4)} steps ({top + 4 - kept} episodes collected now)"
    )
    _assert_every_index_once(out, top + 4)
    assert [x["backend"] for x in open_dataset(out).meta["attempts"]] == ["ray", "ray"]


def test_ctrl_c_cancels_the_tasks_and_a_local_resume_completes_the_dataset(local_ray, tmp_path, monkeypatch):
    out = tmp_path / "d"

    def interrupt(tally, length, episode_return) -> None:
        raise KeyboardInterrupt  # as Ctrl-C would, at the first progress report

    monkeypatch.setattr(collector._Tally, "episode", interrupt)
    with pytest.raises(KeyboardInterrupt):
        collect(_cfg(out, episodes=4000, ray="auto"))
    monkeypatch.undo()
    kept = open_dataset(out).n_episodes
    assert 0 < kept < 4000 and not (out / ".lock").exists()
    time.sleep(1.0)  # the tasks were cancelled: nothing more is written
    ds = open_dataset(out)
    assert ds.n_episodes == kept
    final = int(ds.episode_index.max()) + 3
    resumed = collect(_cfg(out, episodes=final, resume=True))
    assert resumed["episodes"] == final - kept
    _assert_every_index_once(out, final)


def test_a_task_whose_write_is_refused_raises_what_a_local_worker_raises(local_ray, tmp_path):
    from ma2cl.collect.ray_workers import collect_in_ray

    tally = collector._Tally(collector.progress(total=1, desc="collect", enabled=False))
    missing = tmp_path / "missing" / "shard-00-000.h5"  # its directory does not exist
    with pytest.raises(_ShardWriteFailed) as e:
        collect_in_ray(_cfg(tmp_path), [missing], [0], tally)
    assert e.value.shard == missing.name and e.value.code == errno.ENOENT


def test_ray_flag_errors_are_one_line(tmp_path, monkeypatch):
    with pytest.raises(UserError, match=r"^--ray auto --workers 0: --workers is the number of Ray tasks"):
        collect(_cfg(tmp_path / "a", ray="auto", workers=0))
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    with pytest.raises(UserError) as e:
        collect(_cfg(tmp_path / "b", ray="local"))
    assert str(e.value) == "--ray: Ray is not installed; install the optional dependency: pip install 'ma2cl[ray]'"
    assert not (tmp_path / "b").exists()  # refused before anything was written
