"""The on-policy rollout buffer: T steps of K auto-resetting environments with N agents.

Layout (MAPPO's): observations, global states and values [T+1, K, ...]; actions, log-probs,
rewards, flags [T, K, ...]. ``obs[t]`` is the observation before action t; when an episode ends
at step t, ``obs[t + 1]`` is the first observation of the next episode and ``final_values[t]``
the value of the finished episode's last state (for bootstrapping on truncation).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ma2cl.core.env import TeamSpec
from ma2cl.finetune.ppo import gae


class RolloutBuffer:
    def __init__(self, spec: TeamSpec, steps: int, n_envs: int):
        T, K, N = steps, n_envs, spec.n_agents
        self.spec, self.steps, self.n_envs = spec, T, K
        obs_dtype = torch.uint8 if spec.obs_dtype == "uint8" else torch.float32
        self.obs = torch.zeros((T + 1, K, N, *spec.obs_shape), dtype=obs_dtype)
        self.global_state = torch.zeros((T + 1, K, spec.global_state_size))
        if spec.act_kind == "discrete":
            self.actions = torch.zeros((T, K, N), dtype=torch.long)
            self.log_prob = torch.zeros((T, K, N))
        else:
            # the policy's unclipped samples (what the log-probabilities score); the environment gets them clipped
            self.actions = torch.zeros((T, K, N, spec.act_size))
            # log-probabilities per action dimension (summed in the loss for --ratio joint)
            self.log_prob = torch.zeros((T, K, N, spec.act_size))
        self.values = torch.zeros((T + 1, K, N))
        """Critic outputs as predicted (normalised when a ValueNorm is used)."""
        self.final_values = torch.zeros((T, K, N))
        """Raw (denormalised) value of the finished episode's last state where an episode ended."""
        self.rewards = torch.zeros((T, K))
        self.terminated = torch.zeros((T, K), dtype=torch.bool)
        self.truncated = torch.zeros((T, K), dtype=torch.bool)
        self.active = torch.ones((T, K, N))
        """1 where the agent is alive (every agent of these environments always is)."""
        self.advantages = torch.zeros((T, K, N))
        self.returns = torch.zeros((T, K, N))

    def compute_returns(self, raw_values: Tensor, gamma: float, lam: float) -> None:
        """raw_values: [T+1, K, N] denormalised values of ``obs``; fills advantages and returns."""
        N = self.spec.n_agents
        rewards = self.rewards[..., None].expand(-1, -1, N).numpy()
        adv, ret = gae(
            rewards,
            raw_values.numpy(),
            self.final_values.numpy(),
            self.terminated.numpy(),
            self.truncated.numpy(),
            gamma,
            lam,
        )
        self.advantages = torch.from_numpy(adv)
        self.returns = torch.from_numpy(ret)

    def flat(self) -> dict[str, Tensor]:
        """Training rows: every (t, k) as one row with all N agents; tensors [T*K, N, ...]."""
        T, K = self.steps, self.n_envs

        def f(x: Tensor) -> Tensor:
            return x[:T].reshape(T * K, *x.shape[2:])

        return {
            "obs": f(self.obs),
            "global_state": f(self.global_state),
            "actions": f(self.actions),
            "log_prob": f(self.log_prob),
            "values": f(self.values),
            "returns": f(self.returns),
            "advantages": f(self.advantages),
            "active": f(self.active),
        }

    def window_starts(self, k: int) -> np.ndarray:
        """(t, env) pairs [M, 2] whose window t-k..t lies inside one episode and inside this rollout."""
        done = (self.terminated | self.truncated).numpy()  # [T, K]
        T = self.steps
        if k == 0:
            t, e = np.meshgrid(np.arange(T), np.arange(self.n_envs), indexing="ij")
            return np.stack([t.ravel(), e.ravel()], 1)
        # a window ending at t is valid when no episode ended at steps t-k .. t-1
        csum = np.concatenate([np.zeros((1, self.n_envs), np.int64), np.cumsum(done, 0)])  # [T+1, K]
        t = np.arange(k, T)
        crossings = csum[t] - csum[t - k]  # [T-k, K]
        tt, ee = np.nonzero(crossings == 0)
        return np.stack([t[tt], ee], 1)

    def sample_windows(
        self, k: int, batch: int, generator: torch.Generator | None = None, starts: np.ndarray | None = None
    ) -> dict[str, Tensor] | None:
        """An auxiliary batch like a dataset window batch: obs [B, k+1, N, ...], actions [B, k+1, N, A]
        ([B, k+1, N] int64 for discrete actions). Continuous actions are clipped to [-1, 1]: what the
        environment executed and what a dataset records (the buffer keeps the policy's unclipped samples).

        Windows never cross an episode boundary; None when the rollout has no valid window.
        ``starts``: ``window_starts(k)`` computed once for this rollout (recomputed when None).
        """
        if starts is None:
            starts = self.window_starts(k)
        if len(starts) == 0:
            return None
        idx = torch.randint(len(starts), (batch,), generator=generator).numpy()
        t, e = starts[idx, 0], starts[idx, 1]
        steps = t[:, None] + np.arange(-k, 1)[None, :]  # [B, k+1]
        envs = e[:, None].repeat(k + 1, 1)
        obs = self.obs[steps, envs]
        actions = self.actions[steps, envs]
        if self.spec.act_kind == "continuous":
            actions = actions.clamp(-1.0, 1.0)
        return {"obs": obs, "actions": actions}
