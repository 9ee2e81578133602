"""The native trajectory format: what one episode holds, and the on-disk schema constants.

A dataset is a directory (schema documented in ``docs/dataset-format.md``)::

    DIR/manifest.json            format name, schema version, env spec, metadata (JSON)
    DIR/shard-<A>-<W>.h5         one HDF5 file per collection worker W of collection attempt A

Each shard stores the steps of its episodes back to back along axis 0 and a per-episode index;
a 2-element ``committed`` dataset (episodes, steps) says how much of it is complete. Readers
ignore everything beyond it, so a collection killed at any moment leaves a readable dataset.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ma2cl.core.env import TeamSpec
from ma2cl.core.errors import UserError

FORMAT_NAME = "ma2cl-trajectories"
SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
SHARD_GLOB = "shard-*.h5"
SHARD_LIMITS = "shard_limits"
"""Optional manifest field: shard file name -> how many of its committed episodes belong to the dataset
(the first ones; later ones were retracted, e.g. the rollouts after the checkpoint a fine-tuning run resumed
from). Readers use ``min(limit, committed)`` episodes of such a shard."""

STEP_FIELDS = ("obs", "actions", "reward", "terminated", "truncated", "global_state")
"""Per-step fields besides ``labels/<name>``; each is stored as ``steps/<field>`` in a shard."""
EPISODE_FIELDS = ("index", "seed", "start", "length", "return", "final_obs")
"""Per-episode rows, stored as ``episodes/<field>``; ``start`` is local to the shard."""
EPISODE_COLUMNS = {"index": np.int64, "seed": np.int64, "start": np.int64, "length": np.int64, "return": np.float64}
"""The scalar ones among EPISODE_FIELDS (all but ``final_obs``) and their dtypes."""

STATE_CHUNK_BYTES = 256 * 1024
"""Target chunk size of state-like step data (see bench/bench_datasets.py for the measurement)."""


@dataclass
class Episode:
    """One finished episode of all N agents jointly, T steps.

    ``obs[t]`` is the observation before action ``t``; ``reward[t]``, ``terminated[t]`` and
    ``truncated[t]`` follow action ``t``; ``final_obs`` is the observation after the last action.
    """

    obs: np.ndarray
    """[T, N, D] float32 or [T, N, H, W, C] uint8."""
    actions: np.ndarray
    """[T, N, A] float32 (or [T, N] int64 discrete)."""
    reward: np.ndarray
    """[T] float32 team reward after action t."""
    terminated: np.ndarray
    """[T] bool."""
    truncated: np.ndarray
    """[T] bool."""
    global_state: np.ndarray
    """[T, S] float32."""
    labels: dict[str, np.ndarray]
    """name -> [T, *spec.labels[name]]."""
    final_obs: np.ndarray
    """[N, ...] observation after the last action."""
    seed: int

    @property
    def length(self) -> int:
        return int(len(self.reward))

    @property
    def episode_return(self) -> float:
        return float(np.asarray(self.reward, np.float64).sum())


def step_layout(spec: TeamSpec, label_dtypes: dict[str, np.dtype] | None = None) -> dict[str, tuple[tuple, np.dtype]]:
    """Per-step field -> (shape of one step, dtype), for every field a shard stores."""
    n = spec.n_agents
    act = ((n, spec.act_size), np.dtype(np.float32)) if spec.act_kind == "continuous" else ((n,), np.dtype(np.int64))
    layout = {
        "obs": ((n, *spec.obs_shape), np.dtype(spec.obs_dtype)),
        "actions": act,
        "reward": ((), np.dtype(np.float32)),
        "terminated": ((), np.dtype(bool)),
        "truncated": ((), np.dtype(bool)),
        "global_state": ((spec.global_state_size,), np.dtype(np.float32)),
    }
    for name, shape in spec.labels.items():
        dtype = (label_dtypes or {}).get(name, np.dtype(np.float32))
        layout[f"labels/{name}"] = (tuple(shape), np.dtype(dtype))
    return layout


def label_dtype(values: np.ndarray) -> np.dtype:
    """Labels keep integer and boolean dtypes; everything else is stored as float32."""
    dt = np.asarray(values).dtype
    if dt.kind == "b":
        return np.dtype(bool)
    if np.issubdtype(dt, np.integer):
        return np.dtype(np.int64)
    return np.dtype(np.float32)


def episode_arrays(ep: Episode) -> dict[str, np.ndarray]:
    """The per-step arrays of an episode keyed like :func:`step_layout`."""
    out = {
        "obs": ep.obs,
        "actions": ep.actions,
        "reward": ep.reward,
        "terminated": ep.terminated,
        "truncated": ep.truncated,
        "global_state": ep.global_state,
    }
    for name, v in ep.labels.items():
        out[f"labels/{name}"] = v
    return out


def check_episode(ep: Episode, spec: TeamSpec, where: str = "episode") -> dict[str, np.ndarray]:
    """Validate shapes and dtypes against ``spec``; return the per-step arrays converted to stored dtypes."""
    if not isinstance(ep, Episode):
        raise UserError(f"{where}: expected an Episode, got {type(ep).__name__}")
    arrays = episode_arrays(ep)
    missing = sorted(set(spec.labels) - set(ep.labels))
    extra = sorted(set(ep.labels) - set(spec.labels))
    if missing or extra:
        raise UserError(f"{where}: labels {sorted(ep.labels)} do not match the spec's {sorted(spec.labels)}")
    length = np.asarray(ep.reward).shape[0] if np.asarray(ep.reward).ndim == 1 else -1
    if length < 1:
        raise UserError(f"{where}: field 'reward' must have shape [T] with T >= 1, got {np.asarray(ep.reward).shape}")
    layout = step_layout(spec, {k: label_dtype(v) for k, v in ep.labels.items()})
    out = {}
    for name, (shape, dtype) in layout.items():
        a = np.asarray(arrays[name])
        if a.shape != (length, *shape):
            raise UserError(
                f"{where}: field '{name}' has shape {a.shape}, expected {(length, *shape)} "
                f"(T={length} steps of {spec.env_id})"
            )
        if dtype == np.uint8 and a.dtype != np.uint8:
            raise UserError(f"{where}: field '{name}' has dtype {a.dtype}, expected uint8 images")
        if spec.act_kind == "discrete" and name == "actions" and not np.issubdtype(a.dtype, np.integer):
            raise UserError(f"{where}: field 'actions' has dtype {a.dtype}, expected integer (discrete actions)")
        out[name] = np.ascontiguousarray(a, dtype=dtype)
        _check_finite(out[name], name, where, per_step=True)
    final = np.asarray(ep.final_obs)
    obs_shape = (spec.n_agents, *spec.obs_shape)
    if final.shape != obs_shape:
        raise UserError(f"{where}: field 'final_obs' has shape {final.shape}, expected {obs_shape}")
    out["final_obs"] = np.ascontiguousarray(final, dtype=np.dtype(spec.obs_dtype))
    _check_finite(out["final_obs"], "final_obs", where, per_step=False)
    return out


def _check_finite(a: np.ndarray, name: str, where: str, per_step: bool) -> None:
    """A dataset stores finite numbers only: NaN or Inf would poison every model trained on it."""
    if a.dtype.kind != "f" or np.isfinite(a).all():
        return
    first = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
    at = f"step {first[0]}, entry {list(first[1:])}" if per_step else f"entry {list(first)}"
    raise UserError(
        f"{where}: field '{name}' is {a[first]} at {at}; datasets hold finite numbers only "
        f"(check the environment or the behaviour policy)"
    )


def state_chunk_steps(step_shape: tuple, dtype: np.dtype) -> int:
    """Steps per chunk for non-image step data: about ``STATE_CHUNK_BYTES`` per chunk, 64..16384 steps."""
    step_bytes = max(1, int(np.prod(step_shape, dtype=np.int64)) * np.dtype(dtype).itemsize)
    steps = STATE_CHUNK_BYTES // step_bytes
    return int(min(16384, max(64, 1 << max(0, int(steps).bit_length() - 1))))


def split_of_seeds(seeds: np.ndarray) -> np.ndarray:
    """Split id per episode seed: 0 = train (70%), 1 = val (10%), 2 = test (20%).

    A fixed hash (splitmix64) of the seed, so an episode's split depends only on its seed:
    adding episodes never moves existing ones between splits.
    """
    z = np.asarray(seeds, dtype=np.int64).astype(np.uint64) + np.uint64(0x9E3779B97F4A7C15)
    with np.errstate(over="ignore"):
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    bucket = (z % np.uint64(100)).astype(np.int64)
    return np.where(bucket < 70, 0, np.where(bucket < 80, 1, 2))


SPLITS = {"train": 0, "val": 1, "test": 2}
