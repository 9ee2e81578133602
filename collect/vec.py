"""K environments in P worker processes, stepped together.

Each worker holds a contiguous slice of the K environments and steps its slice in turn, so one
message per worker carries many environments (and the policy acts on all K at once). Environment k
gets the same seeds whatever P is, so results do not depend on the number of workers.
Arrays carry a leading K axis. When an episode ends, the worker resets its environment at once
(with the next seed from ``seed_fn``) and returns the first step of the new episode; the finished
episode's last observation and global state are kept in ``final_obs`` / ``final_global_state``
(used to bootstrap values on truncation). Workers exit when the parent dies or closes them.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
from collections.abc import Callable
from dataclasses import dataclass, fields

import numpy as np

from ma2cl.collect.registry import EnvOptions, make_env
from ma2cl.core.env import TeamSpec, TeamStep
from ma2cl.core.errors import UserError, process_exit
from ma2cl.core.seeds import EpisodeSeeds


@dataclass
class TeamBatch:
    """K joint steps. obs [K, N, ...]; global_state [K, S]; reward/terminated/truncated [K]."""

    obs: np.ndarray
    global_state: np.ndarray
    labels: dict[str, np.ndarray]
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    final_obs: np.ndarray
    """Where done: the finished episode's last observation (obs holds the new episode's first)."""
    final_global_state: np.ndarray
    episode_return: np.ndarray
    """Where done: the return of the finished episode (else NaN)."""
    episode_length: np.ndarray
    """Where done: the length of the finished episode (else 0)."""

    @property
    def done(self) -> np.ndarray:
        return self.terminated | self.truncated


class WorkerDied(UserError):
    """An environment worker process ended without being asked to (killed, e.g. by the out-of-memory killer)."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class _AutoReset:
    """One env plus its episode bookkeeping; used in workers and in-process alike."""

    def __init__(self, cfg: EnvOptions, k: int, seed_fn: Callable[[int, int], int]):
        self.env = make_env(cfg)
        self.k, self.seed_fn, self.episode = k, seed_fn, 0
        self.ret, self.length = 0.0, 0

    def reset(self) -> tuple:
        step = self.env.reset(self.seed_fn(self.k, self.episode))
        self.ret, self.length = 0.0, 0
        return _pack(step, step.obs, step.global_state, np.nan, 0)

    def step(self, actions: np.ndarray) -> tuple:
        step = self.env.step(actions)
        self.ret += step.reward
        self.length += 1
        if not (step.terminated or step.truncated):
            return _pack(step, step.obs, step.global_state, np.nan, 0)
        final_obs, final_gs, ret, length = step.obs, step.global_state, self.ret, self.length
        self.episode += 1
        first = self.env.reset(self.seed_fn(self.k, self.episode))
        self.ret, self.length = 0.0, 0
        out = _pack(first, final_obs, final_gs, ret, length)
        return (*out[:3], step.reward, step.terminated, step.truncated, *out[6:])


def _pack(step: TeamStep, final_obs, final_gs, ret, length) -> tuple:
    return (
        step.obs,
        step.global_state,
        step.labels,
        step.reward,
        step.terminated,
        step.truncated,
        final_obs,
        final_gs,
        ret,
        length,
    )


def _worker(conn, cfg: EnvOptions, ks: list[int], seed_fn, parent_pid: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and closes us
    envs: list[_AutoReset] = []
    try:
        envs = [_AutoReset(cfg, k, seed_fn) for k in ks]
        conn.send(("ok", envs[0].env.spec))
        while True:
            if not conn.poll(1.0):
                if not _alive(parent_pid):  # (a forkserver child's getppid() is the server, not the parent)
                    return
                continue
            cmd, arg = conn.recv()
            if cmd == "reset":
                conn.send(("ok", _stack([e.reset() for e in envs])))
            elif cmd == "step":
                conn.send(("ok", _stack([e.step(a) for e, a in zip(envs, arg)])))
            elif cmd == "close":
                return
    except (EOFError, BrokenPipeError, KeyboardInterrupt):
        return
    except BaseException as e:  # report to the parent, which raises it
        try:
            conn.send(("error", e))
        except Exception:
            pass
    finally:
        for auto in envs:
            auto.env.close()


def default_workers(n_envs: int) -> int:
    """One worker process per CPU core this process may use, at most one per environment."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, min(n_envs, cores))


class VecTeamEnv:
    """K copies of one environment in ``workers`` processes (0 = stepped in this process; unset = one
    per CPU core, at most K). Worker p holds environments ``slices[p]``."""

    def __init__(
        self,
        cfg: EnvOptions,
        n_envs: int,
        seed: int = 0,
        workers: int | None = None,
        seed_fn: Callable[[int, int], int] | None = None,
    ):
        if n_envs < 1:
            raise ValueError(f"n_envs {n_envs}: expected at least 1")
        self.n_envs, self.env_id = n_envs, cfg.env
        self.seed_fn = seed_fn or EpisodeSeeds(seed)
        self._procs, self._conns, self._local = [], [], []
        n_workers = default_workers(n_envs) if workers is None else min(int(workers), n_envs)
        if n_workers < 0:
            raise ValueError(f"workers {workers}: expected 0 (in this process) or more")
        self.workers = n_workers
        bounds = np.linspace(0, n_envs, max(n_workers, 1) + 1).round().astype(int)
        self.slices = [list(range(a, b)) for a, b in zip(bounds[:-1], bounds[1:])]
        if n_workers:
            ctx = mp.get_context("forkserver")
            for ks in self.slices:
                parent, child = ctx.Pipe()
                p = ctx.Process(target=_worker, args=(child, cfg, ks, self.seed_fn, os.getpid()), daemon=True)
                p.start()
                child.close()
                self._procs.append(p)
                self._conns.append(parent)
            specs = [self._recv(c) for c in self._conns]
            self.spec: TeamSpec = specs[0]
        else:
            self._local = [_AutoReset(cfg, k, self.seed_fn) for k in range(n_envs)]
            self.spec = self._local[0].env.spec

    def _recv(self, conn):
        try:
            status, payload = conn.recv()
        except (EOFError, OSError):  # the worker's end of the pipe closed: it died
            raise self._died(self._conns.index(conn)) from None
        if status == "error":
            self.close()
            raise payload
        return payload

    def _send(self, p: int, message: tuple) -> None:
        try:
            self._conns[p].send(message)
        except OSError:
            raise self._died(p) from None

    def _died(self, p: int) -> WorkerDied:
        """The error for worker ``p``, which stopped answering; closes the others."""
        proc, ks = self._procs[p], self.slices[p]
        proc.join(timeout=5)
        error = WorkerDied(
            f"environment worker {p} of {len(self._procs)} (pid {proc.pid}, environments {ks[0]}-{ks[-1]} of "
            f"{self.n_envs}, {self.env_id}) died ({process_exit(proc.exitcode)})"
        )
        self.close()
        return error

    def _all(self, cmd: str, actions: np.ndarray | None = None) -> TeamBatch:
        if self._local:
            if cmd == "reset":
                return _stack([e.reset() for e in self._local])
            return _stack([e.step(a) for e, a in zip(self._local, actions)])  # type: ignore[arg-type]
        for p, ks in enumerate(self.slices):
            self._send(p, (cmd, None if actions is None else actions[ks[0] : ks[-1] + 1]))
        return _concat([self._recv(c) for c in self._conns])

    def reset(self) -> TeamBatch:
        return self._all("reset")

    def step(self, actions: np.ndarray) -> TeamBatch:
        """actions: [K, N, A] (continuous) or [K, N] (discrete)."""
        if len(actions) != self.n_envs:
            raise ValueError(f"actions: expected {self.n_envs} rows (one per environment), got {len(actions)}")
        return self._all("step", np.asarray(actions))

    def close(self) -> None:
        for c in self._conns:
            try:
                c.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for p in self._procs:
            p.join(timeout=5)
            if p.is_alive():
                p.kill()
        for e in self._local:
            e.env.close()
        self._procs, self._conns, self._local = [], [], []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


def _stack(rows: list[tuple]) -> TeamBatch:
    obs, gs, labels, rew, term, trunc, fobs, fgs, ret, length = zip(*rows)
    return TeamBatch(
        obs=np.stack(obs),
        global_state=np.stack(gs),
        labels={k: np.stack([lab[k] for lab in labels]) for k in labels[0]},
        reward=np.asarray(rew, np.float32),
        terminated=np.asarray(term, bool),
        truncated=np.asarray(trunc, bool),
        final_obs=np.stack(fobs),
        final_global_state=np.stack(fgs),
        episode_return=np.asarray(ret, np.float64),
        episode_length=np.asarray(length, np.int64),
    )


def _concat(batches: list[TeamBatch]) -> TeamBatch:
    """Workers' batches (in environment order) -> one batch over all K environments."""
    if len(batches) == 1:
        return batches[0]
    parts = {
        f.name: np.concatenate([getattr(b, f.name) for b in batches]) for f in fields(TeamBatch) if f.name != "labels"
    }
    labels = {k: np.concatenate([b.labels[k] for b in batches]) for k in batches[0].labels}
    return TeamBatch(labels=labels, **parts)
