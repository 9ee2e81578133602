"""Behaviour policies for collection: random, zero, scripted (drones), or a trained run.

Every policy is a ``BehaviourPolicy``, driven once per episode and once per step::

    policy.reset(first_step, seed)     # seed: the episode's seed (so an episode does not depend
    actions = policy.act(step)         #   on which worker collects it); actions [N, A] or [N]

``describe()`` is what a dataset records as its behaviour policy (:func:`policy_record` adds, for a
trained run, the checkpoint it loaded and its step).

``--policy NAME`` is looked up in ``POLICIES`` (``register_policy`` adds to it); ``--policy DIR``
is a trained run (its last checkpoint) or one checkpoint of it (``RUN/checkpoints/<step>``), loaded by
the loader registered under the entry-point group
``ma2cl.behaviour_policies`` with the name ``run`` (fine-tuning's, declared in pyproject.toml), so
collection imports no training code.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib.metadata import entry_points
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from ma2cl.core.env import TeamSpec, TeamStep
from ma2cl.core.errors import UserError

LOADER_GROUP = "ma2cl.behaviour_policies"
"""Entry-point group of run loaders: name ``run`` -> ``loader(run_dir, spec, deterministic)``."""


@runtime_checkable
class BehaviourPolicy(Protocol):
    """What the collector drives: ``reset`` at the start of each episode, ``act`` every step."""

    def reset(self, step: TeamStep, seed: int | None = None) -> None:
        """Start of an episode: ``step`` is its first step, ``seed`` the episode's seed (reseeds the
        policy's randomness; None continues it)."""

    def act(self, step: TeamStep) -> np.ndarray:
        """Actions for ``step``: [N, A] float32 in [-1, 1] (or [N] int64 discrete)."""

    def describe(self) -> dict:
        """JSON-able description, stored in the dataset manifest (``name`` first)."""


PolicyBuilder = Callable[[TeamSpec, float, bool], BehaviourPolicy]
"""builder(spec, noise, deterministic) -> a policy for environments of ``spec``."""


class RandomPolicy:
    """Uniform actions in [-1, 1] (continuous) or uniform choices (discrete)."""

    def __init__(self, spec: TeamSpec):
        self.spec = spec
        self.rng = np.random.default_rng(0)

    def reset(self, step: TeamStep, seed: int | None = None) -> None:
        if seed is not None:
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

    def reset(self, step: TeamStep, seed: int | None = None) -> None:
        pass

    def act(self, step: TeamStep) -> np.ndarray:
        n = self.spec.n_agents
        if self.spec.act_kind == "discrete":
            return np.zeros(n, np.int64)
        return np.zeros((n, self.spec.act_size), np.float32)

    def describe(self) -> dict:
        return {"name": "zero"}


def _scripted(spec: TeamSpec, noise: float, deterministic: bool) -> BehaviourPolicy:
    """The drones' scripted formation flight (``ma2cl.collect.drones.policy.ScriptedPolicy``)."""
    if not spec.env_id.startswith("drones/"):
        raise UserError(
            f"--policy scripted: no scripted policy for '{spec.env_id}' (it exists for drones/...; "
            f"use --policy random, zero or a trained run directory)"
        )
    from ma2cl.collect.drones.policy import ScriptedPolicy

    return ScriptedPolicy(spec, noise, 0)


POLICIES: dict[str, PolicyBuilder] = {
    "random": lambda spec, noise, deterministic: RandomPolicy(spec),
    "zero": lambda spec, noise, deterministic: ZeroPolicy(spec),
    "scripted": _scripted,
}
"""``--policy`` name -> builder."""


def register_policy(name: str, builder: PolicyBuilder) -> None:
    """Make ``--policy name`` build ``builder(spec, noise, deterministic)``."""
    if not name or Path(name).name != name:
        raise ValueError(f"policy name {name!r}: expected a plain name (a path means a trained run)")
    POLICIES[name] = builder


def run_loader() -> Callable[[Path, TeamSpec, bool], BehaviourPolicy]:
    """The loader of trained runs (entry point ``run`` of group ``ma2cl.behaviour_policies``)."""
    found = entry_points(group=LOADER_GROUP, name="run")
    if not found:
        raise UserError(
            f"--policy RUN_DIR: no loader of trained runs is installed (entry point 'run' of group "
            f"'{LOADER_GROUP}'; reinstall ma2cl with 'make setup')"
        )
    return next(iter(found)).load()


def make_policy(name: str, spec: TeamSpec, noise: float = 0.3, deterministic: bool = False) -> BehaviourPolicy:
    """``name``: a name in ``POLICIES`` (random, zero, scripted) or the directory of a trained run."""
    if name in POLICIES:
        return POLICIES[name](spec, noise, deterministic)
    from ma2cl.core.runs import checkpoint_dir

    path = checkpoint_dir(Path(name))
    if not path.is_dir():
        raise UserError(
            f"--policy {name}: expected {', '.join(POLICIES)} or the directory of a trained run "
            f"(written by 'ma2cl finetune')"
        )
    return run_loader()(path, spec, deterministic)


def policy_record(name: str, policy: BehaviourPolicy) -> dict:
    """What a dataset records as its behaviour policy (manifest ``meta.policy``): ``policy.describe()`` and, for
    a trained run (``--policy DIR``) in the run layout of ``ma2cl.core.runs``, its run directory, the checkpoint
    directory it loaded and that checkpoint's step (a directory in another layout, which a registered loader
    may read, records only ``describe()``)."""
    record = dict(policy.describe())
    if name in POLICIES:
        return record
    from ma2cl.core.jsonio import read_json
    from ma2cl.core.runs import CHECKPOINTS, resolve_checkpoint

    try:
        ckpt = resolve_checkpoint(Path(name)).resolve()
        step = int(read_json(ckpt / "training_state" / "state.json")["step"])
    except (UserError, KeyError, TypeError, ValueError):
        return record
    run_dir = ckpt.parent.parent if ckpt.parent.name == CHECKPOINTS else Path(name).resolve()
    record.update({"run_dir": str(run_dir), "checkpoint": str(ckpt), "step": step})
    return record
