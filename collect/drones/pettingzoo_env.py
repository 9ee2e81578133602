"""A PettingZoo ``ParallelEnv`` over the same drone simulator (for code that expects that API).

    from ma2cl.collect.drones.pettingzoo_env import DronesParallelEnv
    env = DronesParallelEnv(DronesOptions("drones/flock", agents=4))
    obs, infos = env.reset(seed=0)                  # {"drone_0": [12] float32, ...}
    obs, rewards, terminations, truncations, infos = env.step({a: env.action_space(a).sample() for a in env.agents})

Each agent's reward is its individual reward (their sum is the TeamEnv team reward); ``state()``
is the global state. All agents finish together at the time limit.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from ma2cl.collect.drones.env import DroneTeamEnv
from ma2cl.collect.drones.options import DronesOptions
from ma2cl.core.errors import UserError


class DronesParallelEnv(ParallelEnv):
    metadata = {"name": "ma2cl_drones_v0", "render_modes": ["rgb_array"]}

    def __init__(self, cfg: DronesOptions | None = None, render_mode: str | None = None):
        self.team = DroneTeamEnv(cfg or DronesOptions())
        spec = self.team.spec
        self.render_mode = render_mode
        self.possible_agents = [f"drone_{i}" for i in range(spec.n_agents)]
        self.agents: list[str] = []
        if spec.obs_kind == "state":
            obs_space = spaces.Box(-1.0, 1.0, spec.obs_shape, np.float32)
        else:
            obs_space = spaces.Box(0, 255, spec.obs_shape, np.uint8)
        self._obs_spaces = {a: obs_space for a in self.possible_agents}
        act_space = spaces.Box(-1.0, 1.0, (spec.act_size,), np.float32)
        self._act_spaces = {a: act_space for a in self.possible_agents}
        self._state = np.zeros(spec.global_state_size, np.float32)

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self._act_spaces[agent]

    def _split(self, step) -> tuple[dict, dict]:
        self._state = step.global_state
        obs = {a: step.obs[i] for i, a in enumerate(self.possible_agents)}
        return obs, {a: {} for a in self.possible_agents}

    def reset(self, seed: int | None = None, options: dict | None = None):
        step = self.team.reset(seed)
        self.agents = list(self.possible_agents)
        return self._split(step)

    def step(self, actions: dict):
        if not self.agents:
            raise UserError("DronesParallelEnv.step: the episode is over; call reset() first")
        missing = [a for a in self.possible_agents if a not in actions]
        if missing:
            raise UserError(f"DronesParallelEnv.step: no action for {', '.join(missing)} (all drones act together)")
        joint = np.stack([np.asarray(actions[a], dtype=np.float32) for a in self.possible_agents])
        step = self.team.step(joint)
        obs, infos = self._split(step)
        r = step.info["agent_rewards"]
        rewards = {a: float(r[i]) for i, a in enumerate(self.possible_agents)}
        terminations = {a: bool(step.terminated) for a in self.possible_agents}
        truncations = {a: bool(step.truncated) for a in self.possible_agents}
        if step.terminated or step.truncated:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """[12 N] float32 global state (all drones' kinematic vectors)."""
        return self._state

    def render(self) -> np.ndarray | None:
        return self.team.render() if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        self.team.close()
