"""Faults during collection, with real processes where the fault is a process dying: only the main
process killed (its workers stop, the dataset stays locked until they are gone, --resume stores each
index once), a second writer refused, a dead lock holder releasing the lock, disk full, unusable
--out directories, bad --config files and non-finite flags: one line each, never a traceback."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import pytest
from procs import PROC, all_stats, running

from ma2cl.collect.collector import CollectConfig, collect
from ma2cl.collect.registry import DronesOptions, MamujocoOptions
from ma2cl.core.config import load_json, parse
from ma2cl.core.errors import UserError
from ma2cl.core.seeds import collection_episode_seed
from ma2cl.datasets.jobs import InfoConfig
from ma2cl.datasets.reader import open_dataset
from ma2cl.datasets.writer import LOCK_FILE, ShardWriter

ENV = MamujocoOptions(env="mamujoco/HalfCheetah-6x1", episode_steps=20)
needs_proc = pytest.mark.skipif(not (PROC / "self" / "stat").exists(), reason="reads process trees from /proc")


def _cfg(out, **kw) -> CollectConfig:
    return CollectConfig(env=ENV, out=out, progress=False, **{"episodes": 4, "workers": 0, **kw})


def _descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (the forkserver, the resource tracker, the workers)."""
    children: dict[int, list[int]] = {}
    for child, fields in all_stats().items():
        children.setdefault(int(fields[1]), []).append(child)
    found, todo = [], [pid]
    while todo:
        kids = children.get(todo.pop(), [])
        found += kids
        todo += kids
    return found


def _wait_until_each_shard_committed(out: Path, shards: int, proc: subprocess.Popen, timeout: float = 120) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        assert proc.poll() is None, "the collection ended early"
        if len(list(out.glob("shard-*.h5"))) == shards:
            try:
                ds = open_dataset(out)
                if len(set(ds.episode_shard.tolist())) == shards:
                    return
            except UserError:
                pass
        time.sleep(0.2)
    raise AssertionError(f"{out}: no episode committed in each of {shards} shards within {timeout} s")


@needs_proc
def test_killing_only_the_main_process_stops_its_workers_and_resume_stores_each_index_once(tmp_path, capsys):
    out = tmp_path / "d"
    args = [
        "collect",
        ENV.env,
        "--episode-steps",
        "20",
        "--episodes",
        "5000",
        "--workers",
        "2",
        "--seed",
        "3",
        "--out",
        str(out),
        "--no-progress",
    ]
    main = subprocess.Popen(
        [sys.executable, "-m", "ma2cl.core.cli", *args],
        start_new_session=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        _wait_until_each_shard_committed(out, 2, main)
        below = _descendants(main.pid)
        assert len(below) >= 3  # forkserver (+ resource tracker) and the two workers
        for pid in below:  # frozen, the workers cannot react to the parent's death yet
            os.kill(pid, signal.SIGSTOP)
        os.kill(main.pid, signal.SIGKILL)  # only the main process, as the OOM killer does
        main.wait()
        resume = _cfg(out, episodes=5000, workers=2, seed=3, resume=True)
        with pytest.raises(UserError, match=rf"--out {out}: is being written by collect \(pid {main.pid} on host "):
            collect(resume)  # the workers still hold the lock, though the main process is gone
        for pid in below:  # one resumed first may already have ended another (the forkserver its children)
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
        deadline = time.time() + 5
        while any(running(pid) for pid in below) and time.time() < deadline:
            time.sleep(0.05)
        assert not [pid for pid in below if running(pid)], "processes of the killed collection kept running"
        ds = open_dataset(out)
        killed_at, top = ds.n_episodes, int(ds.episode_index.max())
        final = top + 3
        capsys.readouterr()
        collect(_cfg(out, episodes=final, seed=3, resume=True))
    finally:
        try:
            os.killpg(main.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    ds = open_dataset(out)
    np.testing.assert_array_equal(ds.episode_index, np.arange(final))  # every index once, none lost
    np.testing.assert_array_equal(ds.episode_seed, [collection_episode_seed(3, e) for e in range(final)])
    assert ds.n_steps == 20 * final and not (out / LOCK_FILE).exists()
    assert capsys.readouterr().out.splitlines()[-1] == (
        f"collect: {out}: {final} episodes, {20 * final} steps ({final - killed_at} episodes collected now)"
    )


def test_a_second_writer_is_refused_until_the_holder_dies(tmp_path):
    out = tmp_path / "d"
    out.mkdir()
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from ma2cl.datasets.writer import DatasetLock; "
            "DatasetLock(sys.argv[1]).acquire(); print('locked', flush=True); time.sleep(60)",
            str(out),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline() == "locked\n"
        with pytest.raises(
            UserError,
            match=rf"--out {out}: is being written by collect \(pid {holder.pid} on host "
            rf"\S+, since \S+\); wait for it to end",
        ):
            collect(_cfg(out, episodes=1))
    finally:
        holder.kill()
        holder.wait()
    assert (out / LOCK_FILE).exists()  # left behind by the killed holder, but no longer locked
    collect(_cfg(out, episodes=1))
    assert open_dataset(out).n_episodes == 1 and not (out / LOCK_FILE).exists()


def _fill_the_disk_at_the_third_episode(monkeypatch, where: str) -> None:
    """From the third episode on, writing fails as on a full disk: ``ShardWriter.append`` raises the
    OSError, or HDF5's flush raises what h5py raises then (a RuntimeError naming errno 28)."""
    if where == "append":
        append = ShardWriter.append

        def append_until_full(writer, episode, index):
            if writer.n_episodes == 2:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            append(writer, episode, index)

        monkeypatch.setattr(ShardWriter, "append", append_until_full)
        return
    flush, calls = h5py.File.flush, []

    def flush_until_full(f):
        calls.append(f)
        if len(calls) >= 5:  # two flushes per episode
            raise RuntimeError(
                "Unable to synchronously flush file (file write failed: time = Wed Dec 16 15:14:41 "
                "2026\n, filename = 'x.h5', file descriptor = 4, errno = 28, error message = 'No "
                "space left on device', buf = 0x5567, total write size = 71535)"
            )
        flush(f)

    monkeypatch.setattr(h5py.File, "flush", flush_until_full)


@pytest.mark.parametrize("where", ["append", "hdf5"])
def test_disk_full_keeps_the_committed_episodes_and_says_so(tmp_path, monkeypatch, capsys, where):
    out = tmp_path / "d"
    _fill_the_disk_at_the_third_episode(monkeypatch, where)
    with pytest.raises(UserError) as e:
        collect(_cfg(out, episodes=4))
    assert str(e.value) == (
        f"--out {out}: disk full while writing shard-00-000.h5 (No space left on device); "
        f"the 2 episodes committed so far are kept: free space, then run the same command "
        f"with --resume to collect the rest"
    )
    monkeypatch.undo()
    assert open_dataset(out).n_episodes == 2 and not (out / LOCK_FILE).exists()
    capsys.readouterr()
    collect(_cfg(out, episodes=4, resume=True))
    np.testing.assert_array_equal(open_dataset(out).episode_index, np.arange(4))
    last_line = capsys.readouterr().out.splitlines()[-1]
    assert last_line == f"collect: {out}: 4 episodes, 80 steps (2 episodes collected now)"


@needs_proc
def test_a_worker_killed_midway_is_one_line_that_counts_what_is_kept(tmp_path, writer_pid):
    out = tmp_path / "d"
    shard = out / "shard-00-001.h5"

    def kill_the_second_worker() -> None:
        deadline = time.time() + 60
        while time.time() < deadline and (not shard.exists() or shard.stat().st_size < 200_000):
            time.sleep(0.05)
        pid = writer_pid(shard)
        if pid is not None:
            os.kill(pid, signal.SIGKILL)

    killer = threading.Thread(target=kill_the_second_worker, daemon=True)
    killer.start()
    with pytest.raises(UserError) as e:
        collect(_cfg(out, episodes=5000, workers=2))
    killer.join()
    kept = open_dataset(out).n_episodes
    assert 0 < kept < 5000
    assert str(e.value) == (
        f"collect: the worker writing {shard} died (killed by SIGKILL, e.g. out of memory); "
        f"the {kept} episodes committed so far are kept: run the same command with --resume "
        f"to collect the rest"
    )


def test_unusable_out_directories_are_refused_in_one_line(tmp_path):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    with pytest.raises(UserError, match=rf"--out {a_file}: is a file; expected a directory"):
        collect(_cfg(a_file))
    with pytest.raises(UserError, match=rf"--out {a_file / 'd'}: cannot write there \(Not a directory\)"):
        collect(_cfg(a_file / "d"))
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.json").write_text("{}")
    for resume in (False, True):
        with pytest.raises(
            UserError,
            match=rf"--out {run}: is the run directory of a training job "
            r"\(it has config.json\)",
        ):
            collect(_cfg(run, resume=resume))
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("x")
    (other / "b.txt").write_text("x")
    with pytest.raises(
        UserError,
        match=rf"--out {other}: is not empty and holds no dataset \(it has b.txt and 1 "
        r"more\); collect into a new or empty directory",
    ):
        collect(_cfg(other))
    assert sorted(p.name for p in other.iterdir()) == ["b.txt", "notes.txt"]
    empty = tmp_path / "empty"
    empty.mkdir()
    collect(_cfg(empty, episodes=1))
    assert open_dataset(empty).n_episodes == 1


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only directories")
def test_a_directory_the_os_refuses_is_one_line(tmp_path):
    locked = tmp_path / "ro"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        with pytest.raises(UserError, match=rf"--out {locked / 'd'}: cannot write there \(Permission denied\)"):
            collect(_cfg(locked / "d"))
        with pytest.raises(UserError, match=rf"--out {locked}: cannot write there \(Permission denied\)"):
            collect(_cfg(locked))
    finally:
        locked.chmod(0o700)


def _cli(capsys, *args) -> tuple[int, str]:
    from ma2cl.core.cli import main

    with pytest.raises(SystemExit) as e:
        main(list(args))
    return e.value.code, capsys.readouterr().err


def test_bad_config_files_and_flags_are_one_line_errors(tmp_path, capsys):
    bad = tmp_path / "config.json"
    bad.write_text(json.dumps({"episodes": "ten"}))
    assert _cli(capsys, "collect", "--config", str(bad)) == (
        2,
        f"ma2cl: error: {bad}: field 'episodes': expected an integer, got 'ten' (str)\n",
    )
    bad.write_text(json.dumps({"env": {"env": ENV.env, "episode_steps": 2.5}, "resume": "yes"}))
    code, err = _cli(capsys, "collect", "--config", str(bad))
    assert (
        code == 2
        and err == f"ma2cl: error: {bad}: field 'env': field 'episode_steps': expected an integer, got 2.5 (float)\n"
    )
    bad.write_text('{"episodes": 3, "se')
    code, err = _cli(capsys, "collect", "--config", str(bad))
    assert code == 2 and err.startswith(f"ma2cl: error: --config {bad}: not valid JSON") and err.count("\n") == 1
    bad.write_bytes(b"\xff\xfe\x00garbage")
    code, err = _cli(capsys, "collect", "--config", str(bad))
    assert code == 2 and err.startswith(f"ma2cl: error: --config {bad}: not valid JSON") and err.count("\n") == 1
    partial = tmp_path / "partial.json"  # a required field missing: from the command line, or named
    partial.write_text(json.dumps({"json": True}))
    assert parse(InfoConfig, ["--config", str(partial), "some/dir"], prog="info") == InfoConfig(Path("some/dir"), True)
    with pytest.raises(UserError, match=rf"^{partial}: missing field\(s\) \['path'\] for InfoConfig$"):
        load_json(InfoConfig, partial)
    assert _cli(capsys, "collect", ENV.env, "--noise", "nan", "--out", str(tmp_path / "x")) == (
        2,
        "ma2cl: error: --noise nan: expected a finite number\n",
    )
    assert not (tmp_path / "x").exists()
    with pytest.raises(UserError, match=r"^--noise -1.0: expected a finite number >= 0 \(the scripted policy's"):
        collect(
            CollectConfig(
                env=DronesOptions("drones/flock", episode_steps=5),
                policy="scripted",
                noise=-1.0,
                out=tmp_path / "s",
                episodes=1,
                workers=0,
                progress=False,
            )
        )


@dataclass
class _Loss:
    temperature: float = 0.1


@dataclass
class _Job:
    lr: float = 1e-3
    loss: _Loss = field(default_factory=_Loss)
    limit: float = float("inf")


def test_non_finite_float_flags_are_named():
    with pytest.raises(UserError, match=r"^--lr nan: expected a finite number$"):
        parse(_Job, ["--lr", "nan"], prog="job")
    with pytest.raises(UserError, match=r"^--loss.temperature -inf: expected a finite number$"):
        parse(_Job, ["--loss.temperature", "-inf"], prog="job")
    assert parse(_Job, ["--lr", "0.5"], prog="job") == _Job(lr=0.5)  # inf stays allowed where it is the default
