"""Synthetic team specs and batches for tests and benchmarks (no simulator needed).

``identifiable_episodes`` makes trajectories in which each agent's observation carries a fixed
agent-specific signature plus a slowly varying shared signal, so a masked agent can be told apart
from its teammates: the check that MA2CL's retrieval accuracy climbs from chance to ~1.
"""

from __future__ import annotations

import numpy as np
import torch

from ma2cl.core.env import TeamSpec
from ma2cl.core.seeds import synthetic_episode_seed


def state_spec(
    n_agents: int = 6,
    obs_size: int = 9,
    act_size: int = 1,
    labels: dict | None = None,
    env_id: str = "synthetic/state",
    global_state_size: int = 4,
    max_steps: int = 100,
    label_agent_axis: dict | None = None,
) -> TeamSpec:
    """A spec with state observations [N, obs_size] and continuous actions [N, act_size]
    (``label_agent_axis``: each label's agent axis, see ``TeamSpec``)."""
    return TeamSpec(
        env_id=env_id,
        n_agents=n_agents,
        obs_kind="state",
        obs_shape=(obs_size,),
        obs_dtype="float32",
        obs_valid_size=(obs_size,) * n_agents,
        act_kind="continuous",
        act_size=act_size,
        act_valid_size=(act_size,) * n_agents,
        global_state_size=global_state_size,
        labels=dict(labels or {}),
        control_hz=20.0,
        max_steps=max_steps,
        label_agent_axis=dict(label_agent_axis or {}),
    )


def image_spec(
    n_agents: int = 4,
    hw: tuple[int, int] = (48, 64),
    channels: int = 4,
    act_size: int = 3,
    env_id: str = "synthetic/rgb",
    labels: dict | None = None,
    label_agent_axis: dict | None = None,
) -> TeamSpec:
    """A spec with image observations [N, H, W, C] uint8 and continuous actions [N, act_size]
    (``label_agent_axis``: each label's agent axis, see ``TeamSpec``)."""
    return TeamSpec(
        env_id=env_id,
        n_agents=n_agents,
        obs_kind="image",
        obs_shape=(*hw, channels),
        obs_dtype="uint8",
        obs_valid_size=(hw[0] * hw[1] * channels,) * n_agents,
        act_kind="continuous",
        act_size=act_size,
        act_valid_size=(act_size,) * n_agents,
        global_state_size=12 * n_agents,
        labels=dict(labels or {}),
        control_hz=48.0,
        max_steps=240,
        label_agent_axis=dict(label_agent_axis or {}),
    )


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


def identifiable_batch(
    spec: TeamSpec, batch: int, k: int = 1, rng: np.random.Generator | None = None, noise: float = 0.1
) -> dict:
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


def linear_team_episodes(
    spec: TeamSpec, n_episodes: int, length: int, noise: float = 0.1, seed: int = 0, signature: float = 1.0
):
    """Episodes (``ma2cl.datasets.format.Episode``) whose observations are a known linear map of labels.

    ``spec`` must be a state spec with labels ``position`` and ``velocity`` [N, 3] (``drone_like_spec``).
    Per agent: labels = a stationary AR(1) process (position) and independent white noise (velocity),
    all components independent with unit variance;
    obs_i = [position_i + noise*e, velocity_i + noise*e'] @ M + signature * s_i, with a fixed random
    invertible M [6, 6] and a fixed agent signature s_i (so agents are identifiable when signature > 0).
    ``teammates_rel_position`` [N, N-1, 3] = position_j - position_i of the others, in index order.
    """
    from ma2cl.datasets.format import Episode

    n, d = spec.n_agents, spec.obs_shape[0]
    if d != 6:
        raise ValueError("linear_team_episodes needs obs_size 6 (position and velocity, mixed)")
    fixed = np.random.default_rng(4321)
    mix = fixed.normal(size=(6, 6)).astype(np.float32) / np.sqrt(6)
    sig = fixed.normal(size=(n, 6)).astype(np.float32)
    others = np.array([[j for j in range(n) if j != i] for i in range(n)])
    out = []
    for e in range(n_episodes):
        ep_seed = synthetic_episode_seed(seed, e)
        rng = np.random.default_rng(ep_seed)
        vel = rng.normal(size=(length + 1, n, 3)).astype(np.float32)
        pos = np.empty((length + 1, n, 3), np.float32)  # stationary AR(1), variance 1
        pos[0] = rng.normal(size=(n, 3))
        innov = rng.normal(size=(length + 1, n, 3)) * np.sqrt(1 - 0.9**2)
        for t in range(1, length + 1):
            pos[t] = 0.9 * pos[t - 1] + innov[t]
        clean = np.concatenate([pos, vel], axis=-1)  # [T+1, N, 6]
        obs = (clean + noise * rng.normal(size=clean.shape).astype(np.float32)) @ mix + signature * sig
        labels = {"position": pos[:length], "velocity": vel[:length]}
        if "teammates_rel_position" in spec.labels:
            labels["teammates_rel_position"] = (pos[:length, others] - pos[:length, :, None]).astype(np.float32)
        if "constant" in spec.labels:
            labels["constant"] = np.ones((length, *spec.labels["constant"]), np.float32)
        actions = rng.uniform(-1, 1, size=(length, n, spec.act_size)).astype(np.float32)
        trunc = np.zeros(length, bool)
        trunc[-1] = True
        out.append(
            Episode(
                obs=obs[:length].astype(np.float32),
                actions=actions,
                reward=rng.normal(size=length).astype(np.float32),
                terminated=np.zeros(length, bool),
                truncated=trunc,
                global_state=pos[:length].reshape(length, -1)[:, : spec.global_state_size],
                labels=labels,
                final_obs=obs[length].astype(np.float32),
                seed=ep_seed,
            )
        )
    return out


def drone_like_spec(n_agents: int = 4, act_size: int = 3, constant_label: bool = False) -> TeamSpec:
    """A state spec (obs 6) with drone-style labels: position, velocity [N, 3], teammates_rel_position [N, N-1, 3]."""
    labels = {
        "position": (n_agents, 3),
        "velocity": (n_agents, 3),
        "teammates_rel_position": (n_agents, n_agents - 1, 3),
    }
    if constant_label:
        labels["constant"] = (n_agents,)
    return state_spec(
        n_agents=n_agents,
        obs_size=6,
        act_size=act_size,
        labels=labels,
        env_id="synthetic/drone_like",
        global_state_size=3 * n_agents,
        label_agent_axis=dict.fromkeys(labels, 0),
    )
