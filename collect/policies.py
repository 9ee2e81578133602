"""Behaviour policies for collection: random, zero, scripted (drones), or a trained fine-tune run.

Every policy is driven the same way, once per episode and once per step::

    policy.begin(seed, first_step)     # seed: the episode's seed (so an episode does not depend
    actions = policy.act(step)         #   on which worker collects it); actions [N, A] or [N]

``describe()`` is what a dataset records as its behaviour policy.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ma2cl.collect.env import TeamSpec, TeamStep
from ma2cl.core.errors import UserError

BUILTIN = ("random", "zero", "scripted")


class RandomPolicy:
    """Uniform actions in [-1, 1] (continuous) or uniform choices (discrete)."""

    def __init__(self, spec: TeamSpec):
        self.spec = spec
        self.rng = np.random.default_rng(0)

    def begin(self, seed: int, step: TeamStep) -> None:
        self.rng = np.random.default_rng([int(seed), 0x5EED])

    def act(self, step: TeamStep) -> np.ndarray:
        n = self.spec.n_agents
        if self.spec.act_kind == "discrete":
            return self.rng.integers(0, self.spec.act_size, size=n).astype(np.int64)
        return self.rng.uniform(-1.0, 1.0, size=(n, self.spec.act_size)).astype(np.float32)

    def describe(self) -> dict:
        return {"name": "random"}


class ZeroPolicy:
    """All-zero actions (drones pid: hold position; mamujoco: no torque)."""

    def __init__(self, spec: TeamSpec):
        self.spec = spec

    def begin(self, seed: int, step: TeamStep) -> None:
        pass

    def act(self, step: TeamStep) -> np.ndarray:
        n = self.spec.n_agents
        if self.spec.act_kind == "discrete":
            return np.zeros(n, np.int64)
        return np.zeros((n, self.spec.act_size), np.float32)

    def describe(self) -> dict:
        return {"name": "zero"}


class ScriptedBehaviour:
    """The drones' scripted formation flight (``ma2cl.collect.drones.policy.ScriptedPolicy``)."""

    def __init__(self, spec: TeamSpec, noise: float):
        if not spec.env_id.startswith("drones/"):
            raise UserError(f"--policy scripted: no scripted policy for '{spec.env_id}' (it exists for drones/...; "
                            f"use --policy random, zero or a trained run directory)")
        try:
            from ma2cl.collect.drones.policy import ScriptedPolicy
        except ModuleNotFoundError as e:
            raise UserError(f"--policy scripted: the drones scripted policy is not available ({e})") from None
        self._cls, self.spec, self.noise = ScriptedPolicy, spec, float(noise)
        self._policy = ScriptedPolicy(spec, self.noise, 0)   # validates spec and noise now

    def begin(self, seed: int, step: TeamStep) -> None:
        self._policy = self._cls(self.spec, self.noise, int(seed))
        self._policy.reset(step)

    def act(self, step: TeamStep) -> np.ndarray:
        return self._policy.act(step)

    def describe(self) -> dict:
        return {"name": "scripted", "noise": self.noise}


class RunPolicy:
    """A trained fine-tuning run (its last checkpoint); torch's generator is seeded per episode."""

    def __init__(self, run_dir: Path, spec: TeamSpec, deterministic: bool):
        try:
            from ma2cl.finetune.policy import load_policy
        except ModuleNotFoundError as e:
            raise UserError(f"--policy {run_dir}: trained policies are not available in this version ({e})") from None
        import torch

        torch.set_num_threads(1)
        self._torch = torch
        self.run_dir, self.deterministic = Path(run_dir), deterministic
        self._policy = load_policy(self.run_dir, spec, deterministic=deterministic)

    def begin(self, seed: int, step: TeamStep) -> None:
        self._torch.manual_seed(int(seed))
        self._policy.reset(step)

    def act(self, step: TeamStep) -> np.ndarray:
        return self._policy.act(step)

    def describe(self) -> dict:
        return {"name": "run", "run_dir": str(self.run_dir.resolve()), "deterministic": self.deterministic}


def make_policy(name: str, spec: TeamSpec, noise: float = 0.3, deterministic: bool = False):
    """``name``: random, zero, scripted, or the directory of a trained ``ma2cl finetune`` run."""
    if name == "random":
        return RandomPolicy(spec)
    if name == "zero":
        return ZeroPolicy(spec)
    if name == "scripted":
        return ScriptedBehaviour(spec, noise)
    path = Path(name)
    if not path.is_dir():
        raise UserError(f"--policy {name}: expected random, zero, scripted or the directory of a trained run "
                        f"(written by 'ma2cl finetune')")
    return RunPolicy(path, spec, deterministic)
