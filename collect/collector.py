"""``ma2cl collect``: roll out a behaviour policy in W worker processes, one dataset shard each.

Episode ``e`` (0..episodes-1) always gets seed :func:`episode_seed` (seed, e); worker w of W
collects episodes ``todo[w::W]``. A killed collection keeps every committed episode (see
``ma2cl.datasets.writer``); ``--resume`` collects only the missing episode indices, into new
shards, so no episode or seed is ever stored twice.
"""

from __future__ import annotations

import datetime
import multiprocessing as mp
import os
import queue
import re
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from ma2cl.collect.env import TeamSpec
from ma2cl.collect.policies import make_policy
from ma2cl.collect.registry import EnvConfig, make_env
from ma2cl.core.config import to_dict
from ma2cl.core.errors import UserError
from ma2cl.core.progress import progress
from ma2cl.datasets.format import MANIFEST, Episode
from ma2cl.datasets.writer import ShardWriter, shard_name, write_manifest

RESUME_IGNORED = ("episodes", "workers", "resume", "progress", "out")
"""Options that may change on --resume; everything else must match the dataset's collector config."""


@dataclass
class CollectConfig:
    """Collect joint multi-agent trajectories into a dataset directory (one HDF5 shard per worker)."""

    env: Annotated[EnvConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=EnvConfig)
    """Environment and its options."""
    policy: str = "random"
    """Behaviour policy: random, zero, scripted (drones) or the directory of a trained fine-tune run."""
    episodes: int = 100
    """Number of episodes the dataset should hold (with --resume: the total to reach)."""
    workers: int = 1
    """Worker processes; each writes its own shard."""
    seed: int = 0
    """Base seed: episode e gets seed (seed * 1000003 + e) mod 2^31."""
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


def episode_seed(seed: int, index: int) -> int:
    """The seed of episode ``index``: distinct for every index below 2^31 given ``seed``."""
    return int((int(seed) * 1000003 + int(index)) % 2**31)


def run_episode(env, policy, seed: int) -> Episode:
    """Roll out one episode of ``policy`` in ``env`` from ``env.reset(seed)``."""
    spec: TeamSpec = env.spec
    step = env.reset(seed)
    policy.begin(seed, step)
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
    return Episode(obs=np.stack(obs), actions=np.stack(actions), reward=np.asarray(rewards, np.float32),
                   terminated=np.asarray(term, bool), truncated=np.asarray(trunc, bool),
                   global_state=np.stack(gs).astype(np.float32),
                   labels={k: np.stack(v) for k, v in labels.items()}, final_obs=step.obs, seed=int(seed))


def _worker(cfg: CollectConfig, shard: Path, indices: list[int], events) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        env = make_env(cfg.env)
        policy = make_policy(cfg.policy, env.spec, cfg.noise, cfg.deterministic)
        t0 = time.perf_counter()
        steps, stepping = 0, 0.0
        with ShardWriter(shard, env.spec) as writer:
            for e in indices:
                t1 = time.perf_counter()
                ep = run_episode(env, policy, episode_seed(cfg.seed, e))
                stepping += time.perf_counter() - t1
                writer.append(ep, e)
                steps += ep.length
                events.put(("episode", e, ep.length, ep.episode_return))
        env.close()
        events.put(("done", shard.name, steps, time.perf_counter() - t0, stepping))
    except KeyboardInterrupt:
        pass
    except BaseException as e:  # the parent raises it
        events.put(("error", shard.name, e if isinstance(e, UserError) else RuntimeError(f"{type(e).__name__}: {e}")))


def _existing(cfg: CollectConfig, spec: TeamSpec) -> tuple[set[int], int]:
    """On --resume: (committed episode indices, next attempt number); validates the dataset."""
    from ma2cl.core.runs import read_json
    from ma2cl.datasets.reader import open_dataset

    ds = open_dataset(cfg.out)
    manifest = read_json(cfg.out / MANIFEST)
    if ds.spec.to_json() != spec.to_json():
        diff = [k for k, v in spec.to_json().items() if ds.spec.to_json().get(k) != v]
        raise UserError(f"--resume: {cfg.out / MANIFEST} was collected with another environment (field(s) {diff} "
                        f"differ); resume with the same environment options")
    saved = manifest.get("meta", {}).get("collector", {})
    now = to_dict(cfg)
    diff = [k for k in now if k not in RESUME_IGNORED and k in saved and saved[k] != now[k]]
    if diff:
        raise UserError(f"--resume: {cfg.out / MANIFEST} was collected with different option(s) {diff} "
                        f"(saved: {[saved[k] for k in diff]}); resume with the same options")
    attempts = [int(m.group(1)) for p in cfg.out.glob("shard-*.h5")
                if (m := re.fullmatch(r"shard-(\d+)-\d+\.h5", p.name))]
    for stale in cfg.out.glob(".shard-*.tmp"):
        stale.unlink()
    done = set(ds.episode_index.tolist())
    extra = sorted(i for i in done if i >= cfg.episodes)
    if extra:
        raise UserError(f"--episodes {cfg.episodes}: {cfg.out} already holds episode index {extra[0]} "
                        f"({len(done)} episodes); ask for at least {max(done) + 1}")
    return done, (max(attempts) + 1 if attempts else 0)


def collect(cfg: CollectConfig) -> dict:
    """Collect ``cfg.episodes`` episodes into ``cfg.out``; return {episodes, steps, seconds, steps_per_s}."""
    if cfg.episodes < 1:
        raise UserError(f"--episodes {cfg.episodes}: expected at least 1")
    if cfg.workers < 1:
        raise UserError(f"--workers {cfg.workers}: expected at least 1")
    out = Path(cfg.out)
    has_dataset = (out / MANIFEST).exists()
    if cfg.resume and not has_dataset:
        raise UserError(f"--resume: {out / MANIFEST} not found (nothing to resume; drop --resume to start)")
    if not cfg.resume and (has_dataset or (out.exists() and any(out.glob("shard-*.h5")))):
        raise UserError(f"--out {out}: already holds a dataset; pass --resume to continue it or choose another "
                        f"directory")
    env = make_env(cfg.env)
    spec = env.spec
    if spec.options.get("obs_norm"):
        raise UserError("--obs-norm: datasets store raw observations (normalise at training time); "
                        "collect with --no-obs-norm")
    policy = make_policy(cfg.policy, spec, cfg.noise, cfg.deterministic)   # fail early on a bad policy
    env.close()
    started = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    if cfg.resume:
        done, attempt = _existing(cfg, spec)
        from ma2cl.core.runs import read_json

        manifest = read_json(out / MANIFEST)
        meta = manifest["meta"]
        meta.setdefault("attempts", []).append({"attempt": attempt, "started": started, "workers": cfg.workers,
                                                "episodes": cfg.episodes})
        meta["collector"] = to_dict(cfg)
        write_manifest(out, spec, meta, created=manifest.get("created"))
    else:
        done, attempt = set(), 0
        write_manifest(out, spec, {"policy": policy.describe(), "collector": to_dict(cfg),
                                   "attempts": [{"attempt": 0, "started": started, "workers": cfg.workers,
                                                 "episodes": cfg.episodes}]})
    todo = [e for e in range(cfg.episodes) if e not in done]
    if not todo:
        print(f"collect: {out} already holds all {cfg.episodes} episodes")
        return {"episodes": 0, "steps": 0, "seconds": 0.0, "steps_per_s": 0.0, "workers": []}
    n_workers = min(cfg.workers, len(todo))
    ctx = mp.get_context("forkserver")
    events = ctx.Queue()
    procs = []
    for w in range(n_workers):
        p = ctx.Process(target=_worker, args=(cfg, out / shard_name(attempt, w), todo[w::n_workers], events),
                        daemon=True)
        p.start()
        procs.append(p)
    t0 = time.perf_counter()
    steps, episodes, finished, workers = 0, 0, 0, []
    bar = progress(total=cfg.episodes, desc="collect", unit="ep", initial=len(done), enabled=cfg.progress)
    try:
        while finished < n_workers:
            try:
                msg = events.get(timeout=1.0)
            except queue.Empty:
                dead = [p for p in procs if not p.is_alive() and p.exitcode not in (0, None)]
                if dead:
                    raise RuntimeError(f"collect: a worker died (exit code {dead[0].exitcode})")
                continue
            if msg[0] == "episode":
                episodes += 1
                steps += msg[2]
                bar.update(1)
                bar.set_postfix_str(f"{steps / max(time.perf_counter() - t0, 1e-9):.0f} steps/s, "
                                    f"return {msg[3]:.3g}")
            elif msg[0] == "done":
                finished += 1
                workers.append({"shard": msg[1], "steps": msg[2], "seconds": msg[3], "stepping_seconds": msg[4]})
            elif msg[0] == "error":
                raise msg[2]
    finally:
        bar.close()
        for p in procs:
            if p.is_alive() and finished < n_workers:
                p.terminate()
            p.join(timeout=10)
    seconds = time.perf_counter() - t0
    return {"episodes": episodes, "steps": steps, "seconds": seconds, "steps_per_s": steps / max(seconds, 1e-9),
            "workers": workers}


# ----------------------------------------------------------------------------- benchmark

@dataclass
class CollectBenchConfig:
    """Collection steps/s (with writing) next to the environment's own stepping speed; 1 vs 2 workers.

    The stepping speed is measured inside the same one-worker collection: the time the worker spends
    rolling out episodes (environment, policy, episode arrays), without writing them. Both rates
    come from the same episodes in the same process, so machine drift between two separate runs
    (tens of percent within a minute on a shared machine) does not enter the ratio."""

    env: Annotated[EnvConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=EnvConfig)
    """Environment and its options."""
    policy: str = "random"
    """Behaviour policy (as for collect)."""
    episodes: int = 8
    """Episodes per measurement (the 2-worker run collects twice as many)."""
    seed: int = 0
    """Base seed."""
    out: Path | None = None
    """Write the JSON result here too (default: only print it)."""


def bench_collect(cfg: CollectBenchConfig) -> dict:
    """JSON: stepping-only steps/s, collection steps/s with 1 and 2 workers, and the ratios."""
    import json

    result = {"env": cfg.env.env, "policy": cfg.policy, "cpu_count": os.cpu_count()}
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            run = collect(CollectConfig(env=cfg.env, policy=cfg.policy, episodes=cfg.episodes * workers,
                                        workers=workers, seed=cfg.seed, out=Path(tmp) / f"w{workers}",
                                        progress=False))
            # throughput inside the workers (their start-up, i.e. imports and env creation, excluded)
            span = max(w["seconds"] for w in run["workers"])
            result[f"collect_{workers}w_steps_per_s"] = run["steps"] / span
            result[f"collect_{workers}w_wall_steps_per_s"] = run["steps_per_s"]
            if workers == 1:  # the same worker's time in the rollouts alone (env, policy, episode arrays)
                result["step_only_steps_per_s"] = run["steps"] / run["workers"][0]["stepping_seconds"]
    result["ratio_collect_to_step_only"] = result["collect_1w_steps_per_s"] / result["step_only_steps_per_s"]
    result["ratio_2w_to_1w"] = result["collect_2w_steps_per_s"] / result["collect_1w_steps_per_s"]
    text = json.dumps(result, indent=2)
    print(text)
    if cfg.out is not None:
        Path(cfg.out).write_text(text + "\n")
    return result
