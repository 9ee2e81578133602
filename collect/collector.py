"""``ma2cl collect``: roll out a behaviour policy in W worker processes, one dataset shard each
(``--workers 0``: in this process, into one shard; e.g. for an environment family registered in a
notebook or a test, which worker processes cannot import).

Episode ``e`` (0..episodes-1) always gets seed ``collection_episode_seed(seed, e)``
(``ma2cl.core.seeds``); worker w of W collects episodes ``todo[w::W]``. A killed collection keeps
every committed episode (see ``ma2cl.datasets.writer``); ``--resume`` collects only the missing
episode indices, into new shards, so no episode or seed is ever stored twice.

One job writes a dataset at a time: the collecting process locks ``--out``
(``ma2cl.datasets.writer.DatasetLock``) and shares the lock with its workers, and the workers end
as soon as the collecting process is gone (however it ended, kill -9 included), so a ``--resume``
can never run beside orphaned workers and store an index twice. Faults end the job with one line
(``ma2cl.core.errors.UserError``): an unusable ``--out``, the OS refusing a write (disk full,
permissions; what was committed is kept, and says so), a worker that died.

``--ray ADDRESS`` runs the workers as Ray tasks instead, with the same shards, episode indices and
seeds (``ma2cl.collect.ray_workers``).
"""

from __future__ import annotations

import contextlib
import datetime
import errno
import multiprocessing as mp
import os
import queue
import re
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from ma2cl.collect.drones.options import DronesOptions
from ma2cl.collect.policies import BehaviourPolicy, make_policy, policy_record
from ma2cl.collect.registry import EnvOptions, make_env, options_from_json
from ma2cl.core.config import to_dict
from ma2cl.core.env import TeamEnv, TeamSpec
from ma2cl.core.errors import UserError, process_exit
from ma2cl.core.progress import progress
from ma2cl.core.seeds import collection_episode_seed
from ma2cl.datasets.format import MANIFEST, SHARD_LIMITS, Episode
from ma2cl.datasets.writer import (
    LOCK_FILE,
    DatasetLock,
    ShardWriter,
    record_mean_return,
    shard_name,
    write_manifest,
)

RESUME_IGNORED = ("episodes", "workers", "ray", "resume", "progress", "out")
"""Options that may change on --resume; everything else must match the dataset's collector config."""
LOW_DISK_BYTES = 64 * 2**20
"""A dead worker's message adds the free space of --out's disk when below this (HDF5 can crash on a full disk)."""
RUN_MARKERS = ("config.json", "checkpoints", "metrics.jsonl")
"""Entries of the run directory of a training job (``ma2cl.core.runs``): --out is never one."""


@dataclass
class CollectConfig:
    """Collect joint multi-agent trajectories into a dataset directory (one HDF5 shard per worker)."""

    env: Annotated[EnvOptions, tyro.conf.OmitArgPrefixes] = field(default_factory=DronesOptions)
    """Environment and its options (those of its family)."""
    policy: str = "random"
    """Behaviour policy: random, zero, scripted (drones), the directory of a trained fine-tune run (its last
    checkpoint), one checkpoint of it (RUN/checkpoints/<step>; `ma2cl tiers RUN` lists them) or its best
    (RUN/checkpoints/best: the best eval return logged at a checkpoint's step)."""
    episodes: int = 100
    """Number of episodes the dataset should hold (with --resume: the total to reach)."""
    workers: int = 1
    """Worker processes; each writes its own shard (0 = collect in this process, one shard; with --ray: Ray tasks)."""
    ray: str | None = None
    """Run the workers as Ray tasks (1 CPU each) on the cluster at this address ('auto' = the running one,
    'local' = start one here); --out must be a path every node sees. Needs the optional dependency ma2cl[ray]."""
    seed: int = 0
    """Base seed: episode e gets seed (seed * COLLECTION_EPISODE_STRIDE + e) mod 2^31 (``ma2cl.core.seeds``)."""
    out: Path = Path("data/dataset")
    """Dataset directory to create (or to continue with --resume)."""
    resume: bool = False
    """Continue an interrupted collection in --out toward --episodes (no episode or seed twice)."""
    noise: float = 0.3
    """(scripted) Exploration noise of the scripted policy."""
    deterministic: bool = False
    """(trained run) Take the most likely action instead of sampling."""
    progress: bool = True
    """Show a progress bar (a log line every 10 s off a terminal)."""


def run_episode(env: TeamEnv, policy: BehaviourPolicy, seed: int) -> Episode:
    """Roll out one episode of ``policy`` in ``env`` from ``env.reset(seed)``."""
    spec: TeamSpec = env.spec
    step = env.reset(seed)
    policy.reset(step, seed)
    obs, actions, rewards, term, trunc, gs = [], [], [], [], [], []
    labels: dict[str, list] = {k: [] for k in spec.labels}
    limit = 10 * max(spec.max_steps, 1)
    while True:
        a = np.asarray(policy.act(step))
        if spec.act_kind == "continuous":
            a = np.clip(a, -1.0, 1.0).astype(np.float32)
        obs.append(step.obs)
        gs.append(step.global_state)
        for k in labels:
            labels[k].append(step.labels[k])
        step = env.step(a)
        actions.append(a)
        rewards.append(step.reward)
        term.append(step.terminated)
        trunc.append(step.truncated)
        if step.terminated or step.truncated:
            break
        if len(rewards) > limit:
            raise RuntimeError(f"{spec.env_id}: episode did not end within {limit} steps (max_steps={spec.max_steps})")
    return Episode(
        obs=np.stack(obs),
        actions=np.stack(actions),
        reward=np.asarray(rewards, np.float32),
        terminated=np.asarray(term, bool),
        truncated=np.asarray(trunc, bool),
        global_state=np.stack(gs).astype(np.float32),
        labels={k: np.stack(v) for k, v in labels.items()},
        final_obs=step.obs,
        seed=int(seed),
    )


def collect_shard(
    env: TeamEnv,
    policy: BehaviourPolicy,
    writer,
    indices: list[int],
    seed: int,
    on_episode: Callable[[int, Episode], None] | None = None,
) -> int:
    """Roll out episode ``e`` for each ``e`` in ``indices`` (seed ``collection_episode_seed(seed, e)``)
    and append it to ``writer`` (a ``ShardWriter`` or anything with its ``append(episode, index)``);
    ``on_episode(e, episode)`` runs after each append. Returns the number of steps. This is what
    each worker process runs."""
    steps = 0
    for e in indices:
        ep = run_episode(env, policy, collection_episode_seed(seed, e))
        writer.append(ep, e)
        steps += ep.length
        if on_episode is not None:
            on_episode(e, ep)
    return steps


class _ShardWriteFailed(Exception):
    """The OS refused a write to a shard (disk full, permissions): (shard name, errno or None, reason)."""

    def __init__(self, shard: str, code: int | None, reason: str):
        super().__init__(shard, code, reason)
        self.shard, self.code, self.reason = shard, code, reason


class _WorkerDied(Exception):
    """A worker ended without reporting: (shard name, exit code of its process; or, for a Ray task, Ray's reason)."""

    def __init__(self, shard: str, exitcode: int = 0, ray_reason: str = ""):
        super().__init__(shard, exitcode, ray_reason)
        self.shard, self.exitcode, self.ray_reason = shard, exitcode, ray_reason


def _write_shard(
    cfg: CollectConfig, shard: Path, indices: list[int], on_episode: Callable[[int, Episode], None]
) -> tuple[int, float]:
    """Collect episodes ``indices`` into the new shard ``shard`` (what each worker runs; --workers 0:
    this process): (steps, seconds, environment creation excluded). An OSError while writing (disk
    full, permissions) is raised as _ShardWriteFailed."""
    with make_env(cfg.env) as env:
        policy = make_policy(cfg.policy, env.spec, cfg.noise, cfg.deterministic)
        t0 = time.perf_counter()
        try:
            with ShardWriter(shard, env.spec) as writer:
                steps = collect_shard(env, policy, writer, indices, cfg.seed, on_episode)
        except OSError as e:
            raise _ShardWriteFailed(shard.name, e.errno, _os_reason(e)) from None
    return steps, time.perf_counter() - t0


def _exit_with_parent(lifeline) -> None:
    """In a worker: end this process as soon as the collecting process is gone, however it ended.

    ``lifeline`` is the read end of a pipe whose write end only the collecting process holds; a
    thread blocks on it (no cost to the collection) and sees end-of-file when that process dies,
    then ends this one at once (what it committed is kept, as after kill -9). A forkserver worker's
    parent is the server process, which outlives the collecting process while workers run, so
    neither ``os.getppid()`` nor Linux's PR_SET_PDEATHSIG would notice."""

    def wait() -> None:
        try:
            lifeline.recv_bytes()
        except (EOFError, OSError):
            pass
        os._exit(1)

    threading.Thread(target=wait, name="collect-lifeline", daemon=True).start()


def _worker(cfg: CollectConfig, shard: Path, indices: list[int], events, lifeline, lock: DatasetLock) -> None:
    """A worker process: collect ``indices`` into ``shard``, reporting each episode to ``events``.
    ``lock`` is the collecting process's lock on --out, held by this process too until it exits."""
    _exit_with_parent(lifeline)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        steps, seconds = _write_shard(
            cfg, shard, indices, lambda e, ep: events.put(("episode", e, ep.length, ep.episode_return))
        )
        events.put(("done", shard.name, steps, seconds))
    except KeyboardInterrupt:
        pass
    except BaseException as e:  # the parent raises it
        known = isinstance(e, (UserError, _ShardWriteFailed))
        events.put(("error", shard.name, e if known else RuntimeError(f"{type(e).__name__}: {e}")))
        events.close()
        events.join_thread()  # sent before this process exits (HDF5 may crash at exit after a failed write)


def _family_options(saved: dict, key: str, source: str) -> dict:
    """``saved`` with its environment options ``saved[key]`` as its family's options (datasets
    collected when options were shared by all families hold every family's fields)."""
    if not isinstance(saved.get(key), dict):
        return saved
    return {**saved, key: to_dict(options_from_json(saved[key], source))}


def _existing(cfg: CollectConfig, spec: TeamSpec) -> tuple[set[int], int, int]:
    """On --resume: (committed episode indices, next attempt number, steps held); validates the dataset."""
    from ma2cl.core.jsonio import read_json
    from ma2cl.datasets.reader import open_dataset

    ds = open_dataset(cfg.out)
    manifest = read_json(cfg.out / MANIFEST)
    saved_spec = _family_options(ds.spec.to_json(), "options", f"{cfg.out / MANIFEST}: spec")
    if saved_spec != spec.to_json():
        diff = [k for k, v in spec.to_json().items() if saved_spec.get(k) != v]
        raise UserError(
            f"--resume: {cfg.out / MANIFEST} was collected with another environment (field(s) {diff} "
            f"differ); resume with the same environment options"
        )
    if "collector" not in manifest.get("meta", {}):
        raise UserError(
            f"--resume: {cfg.out / MANIFEST} was not written by 'ma2cl collect' (behaviour policy "
            f"{manifest.get('meta', {}).get('policy')}); collect into a new directory"
        )
    saved = _family_options(manifest["meta"]["collector"], "env", f"{cfg.out / MANIFEST}: collector")
    now = to_dict(cfg)
    diff = [k for k in now if k not in RESUME_IGNORED and k in saved and saved[k] != now[k]]
    if diff:
        raise UserError(
            f"--resume: {cfg.out / MANIFEST} was collected with different option(s) {diff} "
            f"(saved: {[saved[k] for k in diff]}); resume with the same options"
        )
    attempts = [
        int(m.group(1)) for p in cfg.out.glob("shard-*.h5") if (m := re.fullmatch(r"shard-(\d+)-\d+\.h5", p.name))
    ]
    for stale in cfg.out.glob(".shard-*.tmp"):
        stale.unlink()
    done = set(ds.episode_index.tolist())
    extra = sorted(i for i in done if i >= cfg.episodes)
    if extra:
        raise UserError(
            f"--episodes {cfg.episodes}: {cfg.out} already holds episode index {extra[0]} "
            f"({len(done)} episodes); ask for at least {max(done) + 1}"
        )
    return done, (max(attempts) + 1 if attempts else 0), ds.n_steps


def collect(cfg: CollectConfig) -> dict:
    """Collect ``cfg.episodes`` episodes into ``cfg.out``; return {episodes, steps, seconds, steps_per_s,
    workers}. Ends by printing one line: where the dataset is and how many episodes and steps it holds."""
    out = _check_request(cfg)
    spec, policy = _probe(cfg)
    with _ray_session(cfg.ray), _lock_output(out) as lock:
        _check_out(cfg, out)  # again, under the lock: another job may have written there meanwhile
        done, attempt, steps_held = _start_attempt(cfg, out, spec, policy)
        todo = [e for e in range(cfg.episodes) if e not in done]
        if not todo:
            _record_mean_return(out)
            print(f"collect: {out} already holds all {cfg.episodes} episodes")
            return {"episodes": 0, "steps": 0, "seconds": 0.0, "steps_per_s": 0.0, "workers": []}
        tally = _Tally(progress(total=cfg.episodes, desc="collect", unit="ep", initial=len(done), enabled=cfg.progress))
        try:
            shards = [out / shard_name(attempt, w) for w in range(max(min(cfg.workers, len(todo)), 1))]
            if cfg.workers == 0:
                _collect_here(cfg, shards[0], todo, tally)
            elif cfg.ray:
                from ma2cl.collect.ray_workers import collect_in_ray

                collect_in_ray(cfg, shards, todo, tally)
            else:
                _collect_in_workers(cfg, shards, todo, tally, lock)
        except (_ShardWriteFailed, _WorkerDied) as e:
            raise UserError(_failure_message(out, e, len(done) + tally.episodes)) from None
        finally:
            tally.bar.close()
        _record_mean_return(out)
    seconds = time.perf_counter() - tally.t0
    print(
        f"collect: {out}: {len(done) + tally.episodes} episodes, {steps_held + tally.steps} steps "
        f"({tally.episodes} episodes collected now)"
    )
    return {
        "episodes": tally.episodes,
        "steps": tally.steps,
        "seconds": seconds,
        "steps_per_s": tally.steps / max(seconds, 1e-9),
        "workers": tally.workers,
    }


def _start_attempt(cfg: CollectConfig, out: Path, spec: TeamSpec, policy: BehaviourPolicy) -> tuple[set[int], int, int]:
    """Record this attempt in the manifest (written here on a first collection; checked against the
    dataset on --resume): (the episode indices already held, the attempt number, the steps held)."""
    from ma2cl.core.jsonio import read_json

    started = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    backend = "ray" if cfg.ray else "local"
    attempt_meta = {"started": started, "workers": cfg.workers, "episodes": cfg.episodes, "backend": backend}
    record = policy_record(cfg.policy, policy)
    try:
        if not cfg.resume:
            write_manifest(
                out,
                spec,
                {"policy": record, "collector": to_dict(cfg), "attempts": [{"attempt": 0, **attempt_meta}]},
            )
            return set(), 0, 0
        done, attempt, steps_held = _existing(cfg, spec)
        manifest = read_json(out / MANIFEST)
        meta = manifest["meta"]
        _check_same_policy(out, meta.get("policy"), record)
        meta.setdefault("attempts", []).append({"attempt": attempt, **attempt_meta})
        meta["collector"] = to_dict(cfg)
        write_manifest(out, spec, meta, created=manifest.get("created"), shard_limits=manifest.get(SHARD_LIMITS))
        return done, attempt, steps_held
    except OSError as e:
        raise UserError(f"--out {out}: cannot write there ({_os_reason(e)}); nothing new was collected") from None


def _check_same_policy(out: Path, saved: dict | None, now: dict) -> None:
    """On --resume: UserError if the behaviour policy is not the one that collected ``out`` (e.g. ``--policy
    RUN`` whose last checkpoint moved on since); fields only one of the two records are not compared."""
    if not isinstance(saved, dict):
        return
    diff = sorted(k for k in saved.keys() & now.keys() if saved[k] != now[k])
    if diff:
        pin = f"; pass --policy {saved['checkpoint']} to continue with that checkpoint" if "checkpoint" in saved else ""
        raise UserError(
            f"--resume: {out / MANIFEST} was collected by another behaviour policy (field(s) {diff} differ: saved "
            f"{[saved[k] for k in diff]}, now {[now[k] for k in diff]}){pin}"
        )


def _committed(out: Path) -> int | None:
    """How many episodes the dataset in ``out`` holds now (None if it cannot be read)."""
    from ma2cl.datasets.reader import open_dataset

    try:
        ds = open_dataset(out)
        n = ds.n_episodes
        ds.close()
        return n
    except Exception:  # only for the message of a failure already being reported
        return None


def _record_mean_return(out: Path) -> None:
    """Store the dataset's mean episode return in its manifest (``meta.mean_return``)."""
    try:
        record_mean_return(out)
    except OSError as e:
        raise UserError(f"--out {out}: cannot write {MANIFEST} ({_os_reason(e)}); the episodes are kept") from None


def _failure_message(out: Path, e: _ShardWriteFailed | _WorkerDied, reported: int) -> str:
    """One line for a collection that failed midway: what happened, and that committed episodes are kept
    (as many as the dataset holds now; ``reported``, those this process was told of, if it cannot be read)."""
    n = _committed(out)
    kept = f"the {reported if n is None else n} episodes committed so far are kept"
    rerun = "run the same command with --resume to collect the rest"
    if isinstance(e, _WorkerDied) and e.ray_reason:
        return f"collect: the Ray task writing {out / e.shard} died ({e.ray_reason}{_low_disk(out)}); {kept}: {rerun}"
    if isinstance(e, _WorkerDied):
        how = process_exit(e.exitcode)
        return f"collect: the worker writing {out / e.shard} died ({how}{_low_disk(out)}); {kept}: {rerun}"
    if e.code == errno.ENOSPC or "No space left" in e.reason:
        return f"--out {out}: disk full while writing {e.shard} ({e.reason}); {kept}: free space, then {rerun}"
    return f"--out {out}: writing {e.shard} failed ({e.reason}); {kept}: fix that, then {rerun}"


def _low_disk(out: Path) -> str:
    """', the disk holding --out has 1.2 MiB free' where it has less than LOW_DISK_BYTES free, else ''."""
    try:
        free = shutil.disk_usage(out).free
    except OSError:
        return ""
    return f", the disk holding --out has {free / 2**20:.1f} MiB free" if free < LOW_DISK_BYTES else ""


def _os_reason(e: OSError) -> str:
    """The OS's reason in an OSError ('Permission denied'), also inside h5py's longer messages."""
    text = e.strerror or str(e)
    found = re.search(r"error message = '([^']*)'", text)
    return found.group(1) if found else text


def _check_request(cfg: CollectConfig) -> Path:
    """Check the counts and the output directory (``_check_out``); returns the output directory."""
    if cfg.episodes < 1:
        raise UserError(f"--episodes {cfg.episodes}: expected at least 1")
    if cfg.workers < 0:
        raise UserError(f"--workers {cfg.workers}: expected at least 1 (or 0: in this process)")
    if cfg.ray == "":
        raise UserError("--ray: expected an address ('auto', 'local' or a cluster address)")
    if cfg.ray is not None and cfg.workers == 0:
        raise UserError(f"--ray {cfg.ray} --workers 0: --workers is the number of Ray tasks; expected at least 1")
    out = Path(cfg.out)
    _check_out(cfg, out)
    return out


def _check_out(cfg: CollectConfig, out: Path) -> None:
    """--out is a dataset directory with --resume; else a new or empty directory (never a file, the
    run directory of a training job or a directory holding anything else)."""
    try:
        is_file = out.exists() and not out.is_dir()
        entries = sorted(p.name for p in out.iterdir() if p.name != LOCK_FILE) if out.is_dir() else []
    except OSError as e:
        raise UserError(f"--out {out}: cannot be read ({_os_reason(e)})") from None
    if is_file:
        raise UserError(
            f"--out {out}: is a file; expected a directory (a new or empty one, or a dataset with --resume)"
        )
    has_dataset = MANIFEST in entries
    run_entries = [name for name in RUN_MARKERS if name in entries]
    if run_entries and not has_dataset:
        raise UserError(
            f"--out {out}: is the run directory of a training job (it has {run_entries[0]}); "
            f"collect into a new or empty directory"
        )
    if cfg.resume and not has_dataset:
        raise UserError(f"--resume: {out / MANIFEST} not found (nothing to resume; drop --resume to start)")
    if not cfg.resume and (has_dataset or any(re.fullmatch(r"shard-.*\.h5", name) for name in entries)):
        raise UserError(
            f"--out {out}: already holds a dataset; pass --resume to continue it or choose another directory"
        )
    if not cfg.resume and entries:
        more = f" and {len(entries) - 1} more" if len(entries) > 1 else ""
        raise UserError(
            f"--out {out}: is not empty and holds no dataset (it has {entries[0]}{more}); collect "
            f"into a new or empty directory"
        )


def _ray_session(address: str | None) -> contextlib.AbstractContextManager:
    """With --ray: Ray connected for the collection (``ray_workers.ray_session``); else nothing."""
    if address is None:
        return contextlib.nullcontext()
    from ma2cl.collect.ray_workers import ray_session

    return ray_session(address)


def _lock_output(out: Path) -> DatasetLock:
    """--out, created if needed, locked for this job (UserError naming another holder, or what the OS refused)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        return DatasetLock(out, job="collect").acquire()
    except OSError as e:
        raise UserError(f"--out {out}: cannot write there ({_os_reason(e)})") from None


def _probe(cfg: CollectConfig) -> tuple[TeamSpec, BehaviourPolicy]:
    """The environment's spec and the policy, built once here so that bad options fail early."""
    env = make_env(cfg.env)
    spec = env.spec
    env.close()
    return spec, make_policy(cfg.policy, spec, cfg.noise, cfg.deterministic)


class _Tally:
    """Progress of a collection: counts, the bar and each finished shard's numbers."""

    def __init__(self, bar):
        self.bar, self.t0 = bar, time.perf_counter()
        self.steps, self.episodes, self.workers = 0, 0, []

    def episode(self, length: int, episode_return: float) -> None:
        self.episodes += 1
        self.steps += length
        self.bar.update(1)
        self.bar.set_postfix_str(
            f"{self.steps / max(time.perf_counter() - self.t0, 1e-9):.0f} steps/s, return {episode_return:.3g}"
        )

    def shard_done(self, shard: str, steps: int, seconds: float) -> None:
        self.workers.append({"shard": shard, "steps": steps, "seconds": seconds})


def _collect_here(cfg: CollectConfig, shard: Path, todo: list[int], tally: _Tally) -> None:
    """--workers 0: every episode in this process, into one shard."""
    steps, seconds = _write_shard(cfg, shard, todo, lambda e, ep: tally.episode(ep.length, ep.episode_return))
    tally.shard_done(shard.name, steps, seconds)


def _collect_in_workers(
    cfg: CollectConfig, shards: list[Path], todo: list[int], tally: _Tally, lock: DatasetLock
) -> None:
    """One worker process per shard; worker w collects ``todo[w::W]``. The workers share ``lock`` and end
    when this process ends: they hold the read end of a pipe whose write end only this process has."""
    ctx = mp.get_context("forkserver")
    events = ctx.Queue()
    lifeline, keep_alive = ctx.Pipe(duplex=False)
    procs = []
    for w, shard in enumerate(shards):
        p = ctx.Process(target=_worker, args=(cfg, shard, todo[w :: len(shards)], events, lifeline, lock), daemon=True)
        p.start()
        procs.append(p)
    lifeline.close()
    tally.t0 = time.perf_counter()  # throughput from here, as the workers start up
    finished, checked, reported = 0, time.monotonic(), set()
    try:
        while finished < len(procs):
            try:
                msg = events.get(timeout=1.0)
            except queue.Empty:
                msg = None
            if msg is None or time.monotonic() - checked > 1.0:  # (the others' messages may never pause)
                checked = time.monotonic()
                dead = [
                    (shard, p.exitcode)
                    for shard, p in zip(shards, procs)
                    if not p.is_alive() and p.exitcode and shard.name not in reported
                ]
                if dead:
                    raise _WorkerDied(dead[0][0].name, int(dead[0][1] or 0))
            if msg is None:
                continue
            if msg[0] == "episode":
                tally.episode(msg[2], msg[3])
            elif msg[0] == "done":
                finished += 1
                reported.add(msg[1])
                tally.shard_done(*msg[1:])
            elif msg[0] == "error":
                raise msg[2]
    finally:
        for p in procs:
            if p.is_alive() and finished < len(procs):
                p.terminate()
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():  # it would keep the lock on --out
                p.kill()
                p.join()
        keep_alive.close()
