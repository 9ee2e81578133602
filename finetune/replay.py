"""``ma2cl finetune --log-dataset DIR``: a fine-tuning run's own rollouts as an ordinary ma2cl dataset (the
``replay`` data tier, D4RL's "replay": everything a training run collected, from its first policy to its last).

What is stored: every step of every environment the run steps, as whole episodes. An episode is written (one
``ShardWriter.append``, committed at once) when it ends, so an episode that straddles rollouts is written in
the rollout it ends in. Episodes still running when training ends are **dropped**: the dataset holds whole
episodes only, each ended by its environment (terminated or truncated), like every collected dataset.
Actions are the clipped actions the environments executed. Episode ``i`` (its index) is the (i+1)-th
episode the run finished (in step order; environments in order within a step); seeds are the run's
training episode seeds (``ma2cl.core.seeds.EpisodeSeeds``), so ``env.reset(seed)`` and the stored actions
replay an episode exactly.

Crash safety and resume: written like a collection (``ma2cl.datasets.writer``): one SWMR shard per attempt of
the run (``shard-<attempt>-000.h5``), each episode committed when appended, the directory locked while the run
writes it, so a crash or Ctrl-C leaves a readable dataset with every committed episode. A checkpoint at env
step S holds per environment the number of episodes it finished (``TrainState.episodes``); their sum n is the
number of episodes finished up to S. ``--resume`` from that checkpoint retracts every committed episode with
index n or more (those of the rollouts after S, which the resumed run collects again;
``datasets.writer.retract_episodes``) and appends the new ones from index n into a new shard: the dataset
holds exactly the rollouts the run trained on, none twice, none missing. On a resume from a checkpoint
written mid-episode the environments start new episodes (as training does), so the steps those unfinished
episodes had before the checkpoint are in no stored episode.
"""

from __future__ import annotations

import datetime
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ma2cl.core.env import TeamSpec
from ma2cl.core.errors import UserError
from ma2cl.datasets.format import MANIFEST, SHARD_GLOB, Episode
from ma2cl.datasets.writer import LOCK_FILE, DatasetLock, ShardWriter, retract_episodes, shard_name, write_manifest

RUN_MARKERS = ("config.json", "checkpoints", "metrics.jsonl")
"""Entries of a training run's directory (``ma2cl.core.runs``): --log-dataset is never one."""


def _observed(b) -> dict[str, np.ndarray]:
    """The K environments' observations, global states and labels in a ``TeamBatch`` (field -> [K, ...])."""
    return {
        "obs": b.obs,
        "global_state": b.global_state.astype(np.float32, copy=False),
        **{f"labels/{name}": v for name, v in b.labels.items()},
    }


def check_log_dataset(path: Path | None, out: Path, resume: bool) -> None:
    """Before the run directory is created: UserError unless ``path`` (``--log-dataset``) can take the dataset:
    a new or empty directory, or (``--resume``) the dataset this run writes; never a file, the run's own
    ``--out`` (or a directory holding it) or another run's directory. The dataset itself is checked when it is
    opened."""
    if path is None:
        return
    path = Path(path)
    if Path(out).resolve().is_relative_to(path.resolve()):
        what = "is the run's --out" if path.resolve() == Path(out).resolve() else f"holds the run's --out {out}"
        raise UserError(f"--log-dataset {path}: {what}; write the dataset into another directory")
    if path.exists() and not path.is_dir():
        raise UserError(f"--log-dataset {path}: is a file; expected a directory (a new or empty one)")
    try:
        entries = sorted(p.name for p in path.iterdir() if p.name != LOCK_FILE) if path.is_dir() else []
    except OSError as e:
        raise UserError(f"--log-dataset {path}: cannot be read ({e.strerror or e})") from None
    if MANIFEST in entries:
        if not resume:
            raise UserError(
                f"--log-dataset {path}: already holds a dataset; choose another directory (or --resume the run "
                f"that writes it)"
            )
        return
    markers = [name for name in RUN_MARKERS if name in entries]
    if markers:
        raise UserError(
            f"--log-dataset {path}: is the directory of a training run (it has {markers[0]}); "
            f"write the dataset into a new or empty directory"
        )
    leftovers = [name for name in entries if not re.fullmatch(r"\.shard-.*\.tmp", name)]
    if leftovers:
        raise UserError(
            f"--log-dataset {path}: is not empty and holds no dataset (it has {leftovers[0]}); write the "
            f"dataset into a new or empty directory"
        )


class _StepBuffer:
    """The steps of K environments from step ``first`` on, one row per step in growable arrays: field ->
    [capacity, K, ...] (the fields of ``datasets.format.step_layout``: obs, actions, reward, ...). Rows before
    ``keep_from`` are no longer needed; they are dropped when the arrays are full (amortised O(1) per step),
    so an episode is one slice per field."""

    def __init__(self) -> None:
        self.arrays: dict[str, np.ndarray] = {}
        self.first = self.n = self.keep_from = 0

    def append(self, row: dict[str, np.ndarray]) -> None:
        """One step: field -> [K, ...]."""
        if not self.arrays:
            self.arrays = {name: np.empty((64, *np.shape(a)), np.asarray(a).dtype) for name, a in row.items()}
        capacity = len(self.arrays["obs"])
        if self.n == capacity:
            drop = self.keep_from - self.first
            keep = self.n - drop
            grow = capacity if keep > capacity // 2 else 0
            for name, a in self.arrays.items():
                new = np.empty((capacity + grow, *a.shape[1:]), a.dtype) if grow else a
                new[:keep] = a[drop : self.n]
                self.arrays[name] = new
            self.first, self.n = self.keep_from, keep
        for name, a in row.items():
            self.arrays[name][self.n] = a
        self.n += 1

    def episode(self, k: int, start: int, stop: int) -> dict[str, np.ndarray]:
        """Environment ``k``'s steps ``start .. stop - 1``: field -> [T, ...] (copies)."""
        lo, hi = start - self.first, stop - self.first
        return {name: a[lo:hi, k].copy() for name, a in self.arrays.items()}


class ReplayLog:
    """The dataset a run writes its rollouts into (made by :func:`open_replay_log`, which holds its lock).

    ``start(first, seed_fn)`` after the environments' reset, ``record(actions, batch)`` after every step of
    the K environments, ``end_rollout()`` after each rollout (updates the manifest's counts), ``close()`` at
    the end (episodes still running are dropped). The steps of the running episodes are kept in memory
    (``_StepBuffer``) until the earliest of those episodes ends."""

    def __init__(self, path: Path, spec: TeamSpec, lock: DatasetLock, attempt: int, manifest: dict):
        self.path, self.spec, self.lock = path, spec, lock
        self.manifest = manifest
        meta = manifest["meta"]
        self.next_index = int(meta["replay"]["episodes"])
        self.return_sum, self.env_steps = float(meta["replay"]["return_sum"]), int(meta["replay"]["env_steps"])
        self.writer = ShardWriter(path / shard_name(attempt, 0), spec)
        self.steps = _StepBuffer()
        self.now = 0
        """Steps of the K environments recorded by this process."""
        self.episode_start: list[int] = []
        """Per environment, the step its running episode began at."""
        self.local_episode: list[int] = []
        self.seed_fn: Callable[[int, int], int] | None = None
        self.before: dict[str, np.ndarray] = {}
        """The environments' current observations, global state and labels: field -> [K, ...]."""
        self.recorded = self.next_index
        self.failed = False
        """A write failed (the error is being reported; closing does not try the disk again)."""

    def start(self, first, seed_fn: Callable[[int, int], int]) -> None:
        """``first``: the K environments' first steps (a ``TeamBatch``); ``seed_fn(k, j)``: the seed of
        environment k's j-th episode of this process (the vectorised environment's own)."""
        k_envs = len(first.obs)
        self.seed_fn, self.local_episode, self.episode_start = seed_fn, [0] * k_envs, [0] * k_envs
        self.before = _observed(first)

    def record(self, actions: np.ndarray, b) -> None:
        """One step of all K environments: ``actions`` [K, ...] as executed, ``b`` the ``TeamBatch`` they
        returned (where done, ``b.obs`` is the next episode's first step and ``b.final_obs`` the last one)."""
        assert self.seed_fn is not None, "start() first"
        row = {**self.before, "actions": actions, "reward": b.reward, "terminated": b.terminated}
        self.steps.append({**row, "truncated": b.truncated})
        self.now += 1
        self.env_steps += len(actions)
        for k in np.flatnonzero(b.done):
            k = int(k)
            fields = self.steps.episode(k, self.episode_start[k], self.now)
            labels = {name[len("labels/") :]: v for name, v in fields.items() if name.startswith("labels/")}
            ep = Episode(
                obs=fields["obs"],
                actions=fields["actions"],
                reward=fields["reward"],
                terminated=fields["terminated"],
                truncated=fields["truncated"],
                global_state=fields["global_state"],
                labels=labels,
                final_obs=np.array(b.final_obs[k]),
                seed=self.seed_fn(k, self.local_episode[k]),
            )
            self._write(ep)
            self.local_episode[k] += 1
            self.episode_start[k] = self.now
        self.steps.keep_from = min(self.episode_start)
        self.before = _observed(b)

    def _write(self, ep: Episode) -> None:
        try:
            self.writer.append(ep, self.next_index)
        except OSError as e:
            self.failed = True
            raise UserError(
                f"--log-dataset {self.path}: writing {self.writer.path.name} failed ({e.strerror or e}); the "
                f"{self.next_index} episodes committed so far are kept: fix that, then --resume the run"
            ) from None
        self.next_index += 1
        self.return_sum += ep.episode_return

    def end_rollout(self) -> None:
        """After a rollout: store the episode count and mean return in the manifest (when they changed)."""
        if self.next_index == self.recorded:
            return
        self._write_manifest()

    def _write_manifest(self) -> None:
        meta = self.manifest["meta"]
        n = self.next_index
        meta["mean_return"] = self.return_sum / n if n else None
        meta["mean_return_episodes"] = n
        meta["replay"].update(episodes=n, return_sum=self.return_sum, env_steps=self.env_steps)
        try:
            self.manifest = write_manifest(
                self.path, self.spec, meta, self.manifest["created"], self.manifest.get("shard_limits")
            )
        except OSError as e:
            raise UserError(f"--log-dataset {self.path}: cannot write {MANIFEST} ({e.strerror or e})") from None
        self.recorded = n

    def summary(self) -> str:
        """One line: where the dataset is, its episodes and mean return, the running episodes left out."""
        running = sum(1 for start in self.episode_start if start < self.now)
        mean = f", mean return {self.return_sum / self.next_index:.4g}" if self.next_index else ""
        return (
            f"--log-dataset {self.path}: {self.next_index} episodes{mean} ({running} episodes still running at "
            f"the end are not stored)"
        )

    def close(self) -> None:
        """Close the shard, update the manifest, release the directory (the running episodes are dropped)."""
        try:
            self.writer.close()
            self._write_manifest()
        except (OSError, UserError):
            if not self.failed:
                raise
        finally:
            self.lock.release()


def open_replay_log(
    path: Path, spec: TeamSpec, run_dir: Path, algo: str, seed: int, env_steps: int, finished: int
) -> ReplayLog:
    """Lock ``path`` and start the dataset of the run in ``run_dir`` (``algo``, ``seed``), or continue it on a
    run resumed from a checkpoint at ``env_steps`` by which its environments had ``finished`` episodes in all:
    the later episodes are retracted, the new ones go into a new shard."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        lock = DatasetLock(path, job="finetune", flag="--log-dataset").acquire()
    except OSError as e:
        raise UserError(f"--log-dataset {path}: cannot write there ({e.strerror or e})") from None
    try:
        policy = {"name": "replay", "run": str(Path(run_dir).resolve()), "algo": algo, "seed": seed}
        attempt = {
            "started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "from_step": int(env_steps),
            "from_episode": int(finished),
        }
        if (path / MANIFEST).is_file():
            number, manifest = _continue(path, spec, policy, attempt)
        else:
            number, manifest = 0, _new_manifest(path, spec, policy, attempt)
        return ReplayLog(path, spec, lock, number, manifest)
    except OSError as e:
        lock.release()
        raise UserError(f"--log-dataset {path}: cannot write there ({e.strerror or e})") from None
    except BaseException:
        lock.release()
        raise


def _new_manifest(path: Path, spec: TeamSpec, policy: dict, attempt: dict) -> dict:
    """The manifest of a new replay dataset (only for a run starting from step 0)."""
    if attempt["from_step"] > 0:
        raise UserError(
            f"--log-dataset {path}: holds no dataset, but the run resumes from env step {attempt['from_step']} "
            f"(the episodes before it would be missing); pass the directory the run logged into"
        )
    replay = {"episodes": 0, "return_sum": 0.0, "env_steps": 0, "attempts": [{"attempt": 0, **attempt}]}
    meta = {"policy": policy, "mean_return": None, "mean_return_episodes": 0, "replay": replay}
    return write_manifest(path, spec, meta)


def _continue(path: Path, spec: TeamSpec, policy: dict, attempt: dict) -> tuple[int, dict]:
    """On --resume: check that ``path`` is this run's replay, retract what came after the checkpoint; -> (the
    new attempt number, the manifest)."""
    from ma2cl.datasets.reader import open_dataset

    ds = open_dataset(path)
    saved = ds.meta.get("policy")
    if not isinstance(saved, dict) or saved.get("name") != "replay" or saved.get("run") != policy["run"]:
        raise UserError(
            f"--log-dataset {path}: holds another dataset (behaviour policy {ds.meta.get('policy')}), not the "
            f"replay of the run {policy['run']}; pass the directory this run logged into"
        )
    if ds.spec.to_json() != spec.to_json():
        diff = [k for k, v in spec.to_json().items() if ds.spec.to_json().get(k) != v]
        raise UserError(f"--log-dataset {path}: was written for another environment (spec field(s) {diff} differ)")
    ds.close()
    for stale in path.glob(".shard-*.tmp"):
        stale.unlink()
    n = attempt["from_episode"]
    kept = retract_episodes(path, n)
    ds = open_dataset(path)
    try:
        if kept != n or not np.array_equal(ds.episode_index, np.arange(n)):
            raise UserError(
                f"--log-dataset {path}: holds {kept} of the {n} episodes the run finished up to its checkpoint at "
                f"env step {attempt['from_step']} (shards are missing); restore them or start a new run"
            )
        numbers = [int(m.group(1)) for p in path.glob(SHARD_GLOB) if (m := re.fullmatch(r"shard-(\d+)-.*", p.name))]
        number = max(numbers, default=-1) + 1
        meta = ds.meta
        replay = meta.setdefault("replay", {})
        replay.setdefault("attempts", []).append({"attempt": number, **attempt})
        total = float(ds.episode_return.sum())
        replay.update(episodes=n, return_sum=total, env_steps=attempt["from_step"])
        meta.update(mean_return=total / n if n else None, mean_return_episodes=n)
        manifest = write_manifest(path, ds.spec, meta, ds.manifest.get("created"), ds.shard_limits)
    finally:
        ds.close()
    return number, manifest
