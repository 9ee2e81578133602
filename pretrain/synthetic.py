"""Synthetic team specs and batches for tests and benchmarks (no simulator needed).

``identifiable_episodes`` makes trajectories in which each agent's observation carries a fixed
agent-specific signature plus a slowly varying shared signal, so a masked agent can be told apart
from its teammates: the check that MA2CL's retrieval accuracy climbs from chance to ~1.
"""

from __future__ import annotations

import numpy as np
import torch

from ma2cl.collect.env import TeamSpec


def state_spec(n_agents: int = 6, obs_size: int = 9, act_size: int = 1, labels: dict | None = None,
               env_id: str = "synthetic/state", global_state_size: int = 4, max_steps: int = 100) -> TeamSpec:
    """A spec with state observations [N, obs_size] and continuous actions [N, act_size]."""
    return TeamSpec(env_id=env_id, n_agents=n_agents, obs_kind="state", obs_shape=(obs_size,),
                    obs_dtype="float32", obs_valid_size=(obs_size,) * n_agents, act_kind="continuous",
                    act_size=act_size, act_valid_size=(act_size,) * n_agents,
                    global_state_size=global_state_size, labels=dict(labels or {}), control_hz=20.0,
                    max_steps=max_steps)


def image_spec(n_agents: int = 4, hw: tuple[int, int] = (48, 64), channels: int = 4, act_size: int = 3,
               env_id: str = "synthetic/rgb", labels: dict | None = None) -> TeamSpec:
    """A spec with image observations [N, H, W, C] uint8 and continuous actions [N, act_size]."""
    return TeamSpec(env_id=env_id, n_agents=n_agents, obs_kind="image", obs_shape=(*hw, channels),
                    obs_dtype="uint8", obs_valid_size=(hw[0] * hw[1] * channels,) * n_agents,
                    act_kind="continuous", act_size=act_size, act_valid_size=(act_size,) * n_agents,
                    global_state_size=12 * n_agents, labels=dict(labels or {}), control_hz=48.0, max_steps=240)


def random_batch(spec: TeamSpec, batch: int, k: int = 1, generator: torch.Generator | None = None) -> dict:
    """Random tensors shaped like a window batch: obs [B, k+1, N, ...], actions [B, k+1, N, A]."""
    n = spec.n_agents
    if spec.obs_kind == "image":
        obs = torch.randint(0, 256, (batch, k + 1, n, *spec.obs_shape), dtype=torch.uint8, generator=generator)
    else:
        obs = torch.randn(batch, k + 1, n, *spec.obs_shape, generator=generator)
    if spec.act_kind == "discrete":
        actions = torch.randint(0, spec.act_size, (batch, k + 1, n), generator=generator)
    else:
        actions = torch.rand(batch, k + 1, n, spec.act_size, generator=generator) * 2 - 1
    return {"obs": obs, "actions": actions}


def identifiable_batch(spec: TeamSpec, batch: int, k: int = 1, rng: np.random.Generator | None = None,
                       noise: float = 0.1) -> dict:
    """State windows where agent i's observation = signature_i + shared drift + noise.

    obs [B, k+1, N, D]: every step of a window shares a random team signal (so agents cannot be told
    apart by it); each agent adds its own fixed signature; actions are random in [-1, 1].
    """
    rng = rng or np.random.default_rng(0)
    n, d = spec.n_agents, spec.obs_shape[0]
    sig = np.random.default_rng(1234).normal(size=(n, d)).astype(np.float32)
    team = rng.normal(size=(batch, 1, 1, d)).astype(np.float32)
    drift = 0.1 * rng.normal(size=(batch, k + 1, 1, d)).astype(np.float32)
    obs = sig[None, None] + team + drift + noise * rng.normal(size=(batch, k + 1, n, d)).astype(np.float32)
    actions = rng.uniform(-1, 1, size=(batch, k + 1, n, spec.act_size)).astype(np.float32)
    return {"obs": torch.from_numpy(obs), "actions": torch.from_numpy(actions)}
