"""``ma2cl collect --ray ADDRESS``: the collection workers as Ray tasks, one per shard.

Task w of W runs what a local worker process runs (``_write_shard``) for episodes ``todo[w::W]``
into its own shard of the one output directory (a path every node sees), so episode indices, seeds
and data are those of ``--workers W`` on this machine. Each task asks Ray for 1 CPU and is never
retried (a retry would write a shard that already exists). Every finished episode is sent to the
collecting process through a ``ray.util.queue.Queue`` (the progress bar); a task's UserError or
refused write comes back as the same one-line error as a local worker's, a task whose worker died
(killed, out of memory, its node lost) as "the Ray task writing SHARD died".

Crash safety: the collecting process holds the lock on --out (``DatasetLock``; Ray tasks, possibly
on other machines, cannot share it). On an error or Ctrl-C it cancels the running tasks (killing
their workers) and waits until they have ended before the lock is released; if the collecting
process is killed, Ray ends the tasks it owns. What the tasks committed is kept and ``--resume``
(locally or on Ray) collects the missing indices.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from pathlib import Path

from ma2cl.collect.collector import CollectConfig, _ShardWriteFailed, _Tally, _WorkerDied, _write_shard
from ma2cl.core.cluster import connect_ray, first_line
from ma2cl.core.errors import UserError

CANCEL_WAIT_S = 60.0
"""How long cancelled tasks may take to end before the collecting process gives up waiting (and unlocks --out)."""


@contextlib.contextmanager
def ray_session(address: str) -> Iterator[None]:
    """Ray, connected for the collection (``ma2cl.core.cluster.connect_ray``); disconnected at the end if connected
    here."""
    ray, connected = connect_ray(address)
    try:
        yield
    finally:
        if connected:
            ray.shutdown()


def _task(cfg: CollectConfig, shard: Path, indices: list[int], events) -> tuple:
    """One Ray task: collect ``indices`` into ``shard``, putting (index, length, return) on ``events``
    per episode. Returns ("done", shard name, steps, seconds) or ("error", exception): an error is
    returned, not raised, so that the collecting process raises the exception itself (Ray would wrap
    it in a traceback); an unexpected one becomes a RuntimeError, as in a local worker."""
    try:
        steps, seconds = _write_shard(cfg, shard, indices, lambda e, ep: events.put((e, ep.length, ep.episode_return)))
        return ("done", shard.name, steps, seconds)
    except (UserError, _ShardWriteFailed) as e:
        return ("error", e)
    except Exception as e:
        return ("error", RuntimeError(f"{type(e).__name__}: {e}"))


def collect_in_ray(cfg: CollectConfig, shards: list[Path], todo: list[int], tally: _Tally) -> None:
    """One Ray task per shard; task w collects ``todo[w::W]``. Raises a task's UserError or
    _ShardWriteFailed, or _WorkerDied for a task whose worker died; cancels the others then."""
    import ray
    from ray.util.queue import Queue

    events = Queue(actor_options={"num_cpus": 0})
    task = ray.remote(_task).options(num_cpus=1, max_retries=0)
    running = {
        task.remote(cfg, shard.absolute(), todo[w :: len(shards)], events): shard.name for w, shard in enumerate(shards)
    }
    tally.t0 = time.perf_counter()  # throughput from here, as the tasks start up
    pending = list(running)
    try:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1, timeout=1.0)
            _report_episodes(events, tally)  # (a task's episodes are all on the queue when it returns)
            for ref in ready:
                _finish(ray, ref, running[ref], tally)
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        if pending:  # only once they have ended may the caller unlock --out
            ray.wait(pending, num_returns=len(pending), timeout=CANCEL_WAIT_S)
        events.shutdown(force=True)


def _report_episodes(events, tally: _Tally) -> None:
    """Count the episodes the tasks reported since the last call."""
    n = events.qsize()
    for _, length, episode_return in events.get_nowait_batch(n) if n else []:
        tally.episode(length, episode_return)


def _finish(ray, ref, shard: str, tally: _Tally) -> None:
    """Record the finished task ``ref`` (writing ``shard``), or raise its error."""
    try:
        result = ray.get(ref)
    except ray.exceptions.RayError as e:  # its worker died: killed, out of memory, its node lost
        raise _WorkerDied(shard, ray_reason=f"{type(e).__name__}: {first_line(e)}") from None
    if result[0] == "error":
        raise result[1]
    tally.shard_done(*result[1:])
