"""Synthetic episodes for tests and benchmarks: no simulator needed, contents are checkable.

Every step's data encodes (episode seed, step index), so a reader or sampler that returns the wrong
rows, crosses an episode boundary or mixes agents is caught by comparing against
:func:`expected_step_value`.
"""

from __future__ import annotations

import numpy as np

from ma2cl.core.env import ActKind, ObsKind, TeamSpec
from ma2cl.core.seeds import synthetic_episode_seed
from ma2cl.datasets.format import Episode


def synthetic_spec(
    obs_kind: ObsKind = "state",
    n_agents: int = 3,
    obs_size: int = 8,
    hw: tuple[int, int] = (48, 64),
    channels: int = 4,
    act_size: int = 2,
    act_kind: ActKind = "continuous",
    global_state_size: int = 5,
    max_steps: int = 200,
    env_id: str | None = None,
) -> TeamSpec:
    """A spec with a ``position`` label [N, 3]; state obs [N, obs_size] or images [N, H, W, C] uint8."""
    image = obs_kind == "image"
    obs_shape = (*hw, channels) if image else (obs_size,)
    valid = int(np.prod(obs_shape)) if image else obs_size
    return TeamSpec(
        env_id=env_id or f"synthetic/{obs_kind}",
        n_agents=n_agents,
        obs_kind=obs_kind,
        obs_shape=obs_shape,
        obs_dtype="uint8" if image else "float32",
        obs_valid_size=(valid,) * n_agents,
        act_kind=act_kind,
        act_size=act_size,
        act_valid_size=(act_size if act_kind == "continuous" else 1,) * n_agents,
        global_state_size=global_state_size,
        labels={"position": (n_agents, 3)},
        control_hz=48.0,
        max_steps=max_steps,
        options={"synthetic": True},
        label_agent_axis={"position": 0},
    )


def expected_step_value(seed: int, t: np.ndarray) -> np.ndarray:
    """The value stored in obs[..., 0] of agent 0 (state obs) at steps ``t`` of the episode with ``seed``."""
    return (seed % 1000) * 1000.0 + np.asarray(t, np.float64)


def synthetic_episode(spec: TeamSpec, length: int, seed: int, terminated: bool = False) -> Episode:
    """An episode of ``length`` steps. State obs[t, i, 0] = expected_step_value(seed, t) + i/10;
    images are random uint8 with pixel [0, 0] of agent i = (t % 256, i, seed % 256, 255 - t % 256)."""
    rng = np.random.default_rng(seed)
    n, T = spec.n_agents, int(length)
    t = np.arange(T)
    agent = np.arange(n) / 10.0
    if spec.obs_kind == "image":
        obs = rng.integers(0, 256, size=(T + 1, n, *spec.obs_shape), dtype=np.uint8)
        obs[:, :, :8] //= 16  # some structure, so compression has something to do
        marker = np.stack(
            np.broadcast_arrays(
                (np.arange(T + 1) % 256)[:, None],
                np.arange(n)[None, :],
                np.full((T + 1, n), seed % 256),
                (255 - np.arange(T + 1) % 256)[:, None],
            ),
            axis=-1,
        ).astype(np.uint8)
        obs[:, :, 0, 0, : min(4, spec.obs_shape[-1])] = marker[..., : min(4, spec.obs_shape[-1])]
    else:
        obs = rng.normal(size=(T + 1, n, *spec.obs_shape)).astype(np.float32)
        obs[:, :, 0] = (expected_step_value(seed, np.arange(T + 1))[:, None] + agent[None, :]).astype(np.float32)
    if spec.act_kind == "discrete":
        actions = rng.integers(0, spec.act_size, size=(T, n)).astype(np.int64)
    else:
        actions = rng.uniform(-1, 1, size=(T, n, spec.act_size)).astype(np.float32)
    term = np.zeros(T, bool)
    trunc = np.zeros(T, bool)
    (term if terminated else trunc)[-1] = True
    gs = np.repeat(expected_step_value(seed, t)[:, None], spec.global_state_size, axis=1).astype(np.float32)
    labels = {name: rng.normal(size=(T, *shape)).astype(np.float32) for name, shape in spec.labels.items()}
    return Episode(
        obs=obs[:T],
        actions=actions,
        reward=rng.normal(size=T).astype(np.float32),
        terminated=term,
        truncated=trunc,
        global_state=gs,
        labels=labels,
        final_obs=obs[T],
        seed=int(seed),
    )


def synthetic_episodes(spec: TeamSpec, lengths, seed: int = 0) -> list[Episode]:
    """One episode per entry of ``lengths``; episode e has seed ``synthetic_episode_seed(seed, e)``."""
    return [synthetic_episode(spec, L, synthetic_episode_seed(seed, e)) for e, L in enumerate(lengths)]
