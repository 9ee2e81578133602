"""The environment contract every simulator implements and every job uses.

A ``TeamEnv`` steps all N agents of a team jointly:

    step = env.reset(seed)            # TeamStep
    step = env.step(actions)          # actions: [N, A] float32 in [-1, 1] (or int64 [N] discrete)

``TeamStep.obs`` is ``[N, D]`` float32 for state observations (padded to a common D; agent i's
real size is ``spec.obs_valid_size[i]``) or ``[N, H, W, C]`` uint8 for images. The base class
guards the episode (``step()`` before ``reset()``, after the episode ended, anything after
``close()``: a UserError naming the env); a family implements ``_reset`` and ``_step``. Its
options are a subclass of ``ma2cl.collect.options.EnvOptions``, and ``spec.options`` holds them
resolved, so a dataset or a policy can rebuild the env.
"""

from __future__ import annotations

import abc
import math
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

from ma2cl.core.errors import UserError

ObsKind = Literal["state", "image"]
ActKind = Literal["continuous", "discrete"]


@dataclass(frozen=True)
class TeamSpec:
    """What a job needs to know about an environment, without stepping it."""

    env_id: str
    """Registry id, e.g. ``drones/flock`` or ``mamujoco/HalfCheetah-6x1``."""
    n_agents: int
    obs_kind: ObsKind
    obs_shape: tuple[int, ...]
    """Per-agent observation shape: (D,) for state vectors, (H, W, C) for images."""
    obs_dtype: str
    """``float32`` for state vectors, ``uint8`` for images."""
    obs_valid_size: tuple[int, ...]
    """Per agent, how many leading entries of a padded state vector are real (= D when unpadded)."""
    act_kind: ActKind
    act_size: int
    """Per-agent action size (continuous, padded to the largest agent) or number of choices (discrete)."""
    act_valid_size: tuple[int, ...]
    """Per agent, how many leading action entries it really uses (continuous)."""
    global_state_size: int
    labels: dict[str, tuple[int, ...]]
    """Per-step ground-truth labels for probes: name -> shape (e.g. ``position``: (N, 3))."""
    control_hz: float
    max_steps: int
    """Episode step limit (truncation)."""
    options: dict[str, Any] = field(default_factory=dict)
    """The full resolved environment options, so a dataset or policy can rebuild the env."""
    label_agent_axis: dict[str, int | None] = field(default_factory=dict)
    """Per label, which axis of its shape is the agent axis (its size is N), or None for a team-level
    label (e.g. ``position``: 0, ``root_pos``: None). Every label declares one."""

    def __post_init__(self) -> None:
        if set(self.label_agent_axis) != set(self.labels):
            missing = sorted(set(self.labels) - set(self.label_agent_axis))
            extra = sorted(set(self.label_agent_axis) - set(self.labels))
            raise UserError(
                f"{self.env_id}: field 'label_agent_axis' must name every label exactly once "
                f"(missing {missing}, unknown {extra})"
            )
        for name, axis in self.label_agent_axis.items():
            shape = tuple(self.labels[name])
            if axis is not None and not (0 <= axis < len(shape) and shape[axis] == self.n_agents):
                raise UserError(
                    f"{self.env_id}: label '{name}' of shape {list(shape)} has no agent axis {axis} "
                    f"of size {self.n_agents} (field 'label_agent_axis')"
                )

    def to_json(self) -> dict:
        d = asdict(self)
        d["labels"] = {k: list(v) for k, v in self.labels.items()}
        return d

    @classmethod
    def from_json(cls, d: dict) -> TeamSpec:
        d = dict(d)
        for k in ("obs_shape", "obs_valid_size", "act_valid_size"):
            d[k] = tuple(d[k])
        d["labels"] = {k: tuple(v) for k, v in d["labels"].items()}
        if "label_agent_axis" not in d:
            # written before labels declared their agent axis: the old rule, a leading axis of size N
            # is the agent axis (this makes [3] labels of 3-agent layouts per-agent, as they were read then)
            n = int(d["n_agents"])
            d["label_agent_axis"] = {k: 0 if len(v) >= 1 and v[0] == n else None for k, v in d["labels"].items()}
        return cls(**d)

    def agent_axis(self, label: str) -> int | None:
        """The declared agent axis of ``label`` (see ``label_agent_axis``)."""
        return self.label_agent_axis[label]

    def check_compatible(
        self,
        other: TeamSpec,
        what: str,
        fields: tuple[str, ...] = ("n_agents", "obs_kind", "obs_shape", "obs_dtype", "act_kind", "act_size"),
    ) -> None:
        """Raise a UserError naming the first field where ``other`` differs from this spec."""
        for f in fields:
            a, b = getattr(self, f), getattr(other, f)
            if a != b:
                raise UserError(f"{what}: field '{f}' is {b!r} but {a!r} is needed ({self.env_id})")


@dataclass
class TeamStep:
    """One joint step of a team."""

    obs: np.ndarray
    """[N, D] float32 or [N, H, W, C] uint8."""
    global_state: np.ndarray
    """[S] float32: what a centralised critic sees."""
    labels: dict[str, np.ndarray]
    reward: float
    """Team reward (sum of the individual rewards where those exist)."""
    terminated: bool
    truncated: bool
    info: dict = field(default_factory=dict)


_NEW, _RUNNING, _ENDED, _CLOSED = 0, 1, 2, 3
"""TeamEnv episode stages: before the first reset, in an episode, after it ended, closed."""


class TeamEnv(abc.ABC):
    """Base class of every environment: a family implements ``_reset``, ``_step`` (and ``_close``,
    ``_render`` where it has them) and sets ``self.spec``; the public methods guard the episode:
    ``step()`` before ``reset()``, after the episode ended (terminated or truncated) or anything
    after ``close()`` raises a UserError naming the env."""

    spec: TeamSpec
    _stage: int = _NEW

    def reset(self, seed: int | None = None) -> TeamStep:
        """Start an episode; returns its first step (reward 0). ``seed`` reseeds the env's randomness."""
        if self._stage == _CLOSED:
            raise self._misuse("reset()")
        step = self._reset(seed)
        self._stage = _RUNNING
        return step

    def step(self, actions: np.ndarray) -> TeamStep:
        """One joint step: actions [N, A] float32 in [-1, 1] (or int64 [N] discrete)."""
        if self._stage != _RUNNING:
            raise self._misuse("step()")
        step = self._step(actions)
        if step.terminated or step.truncated:
            self._stage = _ENDED
        return step

    def render(self) -> np.ndarray:
        """An RGB frame [H, W, 3] uint8 of the current state, for videos."""
        if self._stage == _CLOSED:
            raise self._misuse("render()")
        return self._render()

    def close(self) -> None:
        """Release the simulator; a second call does nothing."""
        if self._stage != _CLOSED:
            self._stage = _CLOSED
            self._close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # what a family implements -------------------------------------------------------------------
    @abc.abstractmethod
    def _reset(self, seed: int | None) -> TeamStep:
        """Start an episode (the base class has checked that the env is open)."""

    @abc.abstractmethod
    def _step(self, actions: np.ndarray) -> TeamStep:
        """Advance one step (the base class has checked that an episode is running)."""

    def _render(self) -> np.ndarray:
        """The frame of ``render()`` (families without a renderer keep this)."""
        raise NotImplementedError(f"{self.spec.env_id} cannot render frames")

    def _close(self) -> None:  # noqa: B027 (optional: a family without resources keeps it)
        """Release the simulator (called once, by the first ``close()``)."""

    def _misuse(self, call: str) -> UserError:
        env_id = self.spec.env_id if hasattr(self, "spec") else type(self).__name__
        why = {_NEW: "before reset()", _ENDED: "after the episode ended; call reset() first", _CLOSED: "after close()"}[
            self._stage
        ]
        return UserError(f"{env_id}: {call} called {why}")

    # helpers for subclasses -----------------------------------------------------------------
    def check_actions(self, actions: Any) -> np.ndarray:
        """Validate shape and finiteness; return float32 [N, A] clipped to [-1, 1] (or int64 [N])."""
        spec = self.spec
        a = np.asarray(actions)
        if spec.act_kind == "discrete":
            if a.shape != (spec.n_agents,):
                raise UserError(f"{spec.env_id}: actions have shape {a.shape}, expected ({spec.n_agents},)")
            a = a.astype(np.int64)
            if (a < 0).any() or (a >= spec.act_size).any():
                raise UserError(f"{spec.env_id}: discrete actions must be in [0, {spec.act_size})")
            return a
        if a.shape != (spec.n_agents, spec.act_size):
            raise UserError(f"{spec.env_id}: actions have shape {a.shape}, expected ({spec.n_agents}, {spec.act_size})")
        a = a.astype(np.float32)  # a fresh copy: clipped in place below
        consts = self.__dict__.get("_action_consts")
        if consts is None or consts[1].shape != a.shape:
            ones = np.ones(a.shape, dtype=np.float32)
            consts = self._action_consts = (np.ones(a.size), ones, -ones)
        # one dot product with float64 ones instead of an elementwise isfinite or a reduction (both
        # cost several times more on these tiny arrays): a float64 sum of float32 values cannot
        # overflow, so it is non-finite exactly when some entry is
        if not math.isfinite(a.reshape(-1) @ consts[0]):
            bad = np.argwhere(~np.isfinite(a))[0]
            raise UserError(
                f"{spec.env_id}: action of agent {bad[0]} entry {bad[1]} is {a[tuple(bad)]}; "
                f"actions must be finite numbers in [-1, 1]"
            )
        # (np.clip has a higher fixed cost; array bounds are cheaper than scalars)
        np.minimum(a, consts[1], out=a)
        np.maximum(a, consts[2], out=a)
        return a
