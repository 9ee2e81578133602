"""The collector on a real environment (MaMuJoCo HalfCheetah-6x1, short episodes): seeds, shards,
determinism across worker counts, SIGKILL + info + resume, clear errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from procs import running_in_group

from ma2cl.collect.collector import CollectConfig, collect
from ma2cl.collect.registry import MamujocoOptions
from ma2cl.core.errors import UserError
from ma2cl.core.seeds import collection_episode_seed as episode_seed
from ma2cl.datasets.reader import open_dataset

ROOT = Path(__file__).resolve().parents[1]
ENV = MamujocoOptions(env="mamujoco/HalfCheetah-6x1", episode_steps=30)


def _cfg(out, **kw):
    return CollectConfig(env=ENV, out=out, progress=False, **{"episodes": 4, "workers": 1, **kw})


def test_collect_matches_the_env_and_is_independent_of_workers(tmp_path):
    one = collect(_cfg(tmp_path / "one", episodes=4, workers=1, seed=5))
    assert one["episodes"] == 4 and one["steps"] == 120
    (worker,) = one["workers"]
    assert worker["steps"] == 120 and worker["seconds"] > 0
    collect(_cfg(tmp_path / "two", episodes=4, workers=2, seed=5))
    here = collect(_cfg(tmp_path / "here", episodes=4, workers=0, seed=5))  # in this process
    assert here["steps"] == 120 and [w["shard"] for w in here["workers"]] == ["shard-00-000.h5"]
    a, b, c = open_dataset(tmp_path / "one"), open_dataset(tmp_path / "two"), open_dataset(tmp_path / "here")
    assert len(b.shards) == 2 and len(a.shards) == 1 and len(c.shards) == 1
    np.testing.assert_array_equal(a.episode_seed, [episode_seed(5, e) for e in range(4)])
    for field in ("obs", "actions", "reward", "global_state", "truncated", "labels/root_pos"):
        np.testing.assert_array_equal(a.read(field), b.read(field), err_msg=field)
        np.testing.assert_array_equal(a.read(field), c.read(field), err_msg=field)
    assert a.read("truncated").sum() == 4 and a.read("truncated")[29]
    assert a.meta["policy"] == {"name": "random"} and a.meta["collector"]["seed"] == 5
    assert a.meta["env_options"]["episode_steps"] == 30 and "h5py" in a.meta["versions"]
    # obs[t+1] of the stored episode is what the env returned after actions[t]
    from ma2cl.collect.registry import make_env

    env = make_env(ENV)
    step = env.reset(int(a.episode_seed[1]))
    obs, actions = a.read("obs", np.array([1])), a.read("actions", np.array([1]))
    np.testing.assert_array_equal(step.obs, obs[0])
    for t in range(3):
        step = env.step(actions[t])
        np.testing.assert_array_equal(step.obs, obs[t + 1])
    env.close()


def test_collect_errors(tmp_path):
    collect(_cfg(tmp_path / "d", episodes=1))
    with pytest.raises(UserError, match="already holds a dataset; pass --resume"):
        collect(_cfg(tmp_path / "d", episodes=2))
    with pytest.raises(UserError, match="nothing to resume"):
        collect(_cfg(tmp_path / "new", resume=True))
    with pytest.raises(UserError, match="no scripted policy for 'mamujoco/HalfCheetah-6x1'"):
        collect(_cfg(tmp_path / "s", policy="scripted"))
    with pytest.raises(UserError, match="--policy nowhere: expected random, zero, scripted"):
        collect(_cfg(tmp_path / "s", policy="nowhere"))
    with pytest.raises(UserError, match=r"different option\(s\) \['seed'\]"):
        collect(_cfg(tmp_path / "d", episodes=3, seed=9, resume=True))


def _ma2cl(capsys, *args) -> tuple[int, str, str]:
    """``ma2cl ARGS`` in this process: (exit code, stdout, stderr)."""
    from ma2cl.core.cli import main

    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(list(args))
    captured = capsys.readouterr()
    return e.value.code, captured.out, captured.err


def _wait_until_none_runs_in_group(pgid: int, timeout: float = 60) -> None:
    """After SIGKILL to a process group: wait until none of its processes runs (zombies aside: they have closed
    their files). The parent is reaped first; its workers may take a moment longer to die under load."""
    deadline = time.time() + timeout
    while (left := running_in_group(pgid)) and time.time() < deadline:
        time.sleep(0.05)
    assert not left, f"processes {left} of group {pgid} still run {timeout} s after SIGKILL"


def test_sigkill_then_info_then_resume(tmp_path, capsys):
    out = tmp_path / "d"
    args = [
        "collect",
        "mamujoco/HalfCheetah-6x1",
        "--episode-steps",
        "40",
        "--episodes",
        "400",
        "--workers",
        "2",
        "--seed",
        "3",
        "--out",
        str(out),
        "--no-progress",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    p = subprocess.Popen(
        [sys.executable, "-m", "ma2cl.core.cli", *args],
        env=env,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 120
    while time.time() < deadline:  # wait until both workers have committed something
        shards = list(out.glob("shard-*.h5"))
        if len(shards) == 2 and sum(p.stat().st_size for p in shards) > 0:
            try:
                if open_dataset(out).n_episodes >= 4:
                    break
            except UserError:
                pass
        time.sleep(0.3)
    os.killpg(p.pid, signal.SIGKILL)  # the parent and both workers, mid-episode
    p.wait()
    _wait_until_none_runs_in_group(p.pid)  # the workers hold the dataset's lock until they are gone
    code, stdout, stderr = _ma2cl(capsys, "info", str(out), "--json")
    assert code == 0, stderr
    summary = json.loads(stdout)
    killed_at = summary["episodes"]
    assert 4 <= killed_at < 400 and summary["n_agents"] == 6 and summary["steps"] == 40 * killed_at
    # workers take every W-th index, so a killed run has gaps below its largest index
    top = summary["episode_index_max"]
    code, _, stderr = _ma2cl(capsys, *[a if a != "400" else str(top) for a in args], "--resume")
    assert code == 2 and "already holds episode index" in stderr and stderr.count("\n") == 1
    final = top + 4
    code, stdout, stderr = _ma2cl(capsys, *[a if a != "400" else str(final) for a in args], "--resume")
    assert code == 0, stderr
    assert (
        stdout.splitlines()[-1] == f"collect: {out}: {final} episodes, {40 * final} steps "
        f"({final - killed_at} episodes collected now)"
    )
    ds = open_dataset(out)
    np.testing.assert_array_equal(ds.episode_index, np.arange(final))
    np.testing.assert_array_equal(ds.episode_seed, [episode_seed(3, e) for e in range(final)])
    assert any(s.name.startswith("shard-01-") for s in ds.shards)
    assert ds.n_steps == 40 * final


def test_vec_env_results_do_not_depend_on_the_number_of_workers():
    from dataclasses import fields

    from ma2cl.collect.vec import TeamBatch, VecTeamEnv

    cfg = MamujocoOptions(env="mamujoco/Hopper-3x1", episode_steps=4)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(9, 5, 3, 1)).astype(np.float32)
    runs = {}
    for workers in (0, 1, 2, 3):
        with VecTeamEnv(cfg, n_envs=5, seed=7, workers=workers) as vec:
            assert [len(ks) for ks in vec.slices] == ([5] if workers <= 1 else [2, 3] if workers == 2 else [2, 1, 2])
            batches = [vec.reset()] + [vec.step(a) for a in actions]  # 9 steps of 4-step episodes: 2 resets
        runs[workers] = batches
    assert runs[0][4].truncated.all() and (runs[0][4].episode_length == 4).all()
    for workers in (1, 2, 3):
        for a, b in zip(runs[0], runs[workers]):
            for f in fields(TeamBatch):
                x, y = getattr(a, f.name), getattr(b, f.name)
                if f.name == "labels":
                    assert x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x)
                else:
                    assert x.shape[0] == 5 and np.array_equal(x, y, equal_nan=True), (workers, f.name)
    with VecTeamEnv(cfg, n_envs=2, seed=7, workers=2) as vec:
        vec.reset()
        with pytest.raises(ValueError, match="expected 2 rows"):
            vec.step(actions[0])


@pytest.mark.parametrize("kill", ["SIGKILL", "SIGTERM"])
def test_a_killed_vec_env_worker_is_one_error_naming_it_and_how_it_ended(kill):
    from ma2cl.collect.vec import VecTeamEnv, WorkerDied

    cfg = MamujocoOptions(env="mamujoco/Hopper-3x1", episode_steps=4)
    vec = VecTeamEnv(cfg, n_envs=3, seed=7, workers=2)
    vec.reset()
    victim, survivor = vec._procs
    os.kill(victim.pid, getattr(signal, kill))
    victim.join(timeout=10)
    how = "killed by SIGKILL, e.g. out of memory" if kill == "SIGKILL" else "killed by SIGTERM"
    with pytest.raises(WorkerDied) as e:
        vec.step(np.zeros((3, 3, 1), np.float32))
    assert str(e.value) == (
        f"environment worker 0 of 2 (pid {victim.pid}, environments 0-1 of 3, mamujoco/Hopper-3x1) died ({how})"
    )
    assert not survivor.is_alive() and vec._procs == []  # the other worker is closed with it
