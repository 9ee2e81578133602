"""Gymnasium-Robotics Multi-Agent MuJoCo (``mamujoco_v1``) behind the TeamEnv contract.

Ids are ``mamujoco/<Scenario>-<layout>`` (see :mod:`ma2cl.collect.mamujoco.layouts`). The adapter
builds Gymnasium-Robotics' ``parallel_env`` once, for its joint graph, partition and observation
categories, then steps the underlying single-agent MuJoCo env itself and gathers every agent's
observation with one precomputed index array. The index array is traced from Gymnasium-Robotics'
own ``build_obs``, so observations are exactly ``parallel_env``'s (checked once at construction and
by the tests); only the per-step Python dict building is gone.

Per step (N agents, A = largest action size, D = common observation size):

    obs          [N, D] float32   [agent's own observation | zeros | one-hot id (N, if agent_id)]
    global_state [S] float32      the single-agent v5 observation (``parallel_env.state()``)
    actions      [N, A] float32   in [-1, 1], mapped linearly onto each joint's control range:
                                  control = (high + low) / 2 + a * (high - low) / 2
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import tempfile
import warnings

import numpy as np

from ma2cl.collect.mamujoco.layouts import EACH_JOINT, LAYOUTS, Layout, parse_id
from ma2cl.collect.mamujoco.options import MamujocoOptions
from ma2cl.core.env import TeamEnv, TeamSpec, TeamStep
from ma2cl.core.errors import UserError

os.environ.setdefault("MUJOCO_GL", "egl")

DEFAULT_EPISODE_STEPS = 1000
RENDER_WIDTH, RENDER_HEIGHT = 320, 240

# the MuJoCo data arrays observations are built from, in the order of the flat source vector
_DATA_FIELDS = ("qpos", "qvel", "cinert", "cvel", "qfrc_actuator", "cfrc_ext")
_TRACE_SCALE = 2.0**-20  # source index i is traced as (i + 1) * 2**-20: exact, and far inside every clip range
_PROBE_BIG = 1e9
_TRN_JOINT = 0  # mujoco.mjtTrn.mjTRN_JOINT: the actuator transmits to the joint actuator_trnid[:, 0]


def ids() -> list[str]:
    """All environment ids of this family."""
    return list(LAYOUTS)


def _import_mamujoco():
    # gymnasium_robotics prints a notice about its Adroit environments to stderr on import, once per
    # process (every worker would repeat it); it does not concern MA-MuJoCo
    with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
        warnings.simplefilter("ignore")
        from gymnasium_robotics import mamujoco_v1
        from gymnasium_robotics.envs.multiagent_mujoco import obsk
    return mamujoco_v1, obsk


def _partition(layout: Layout):
    """Gymnasium-Robotics ``agent_factorization`` dict for a custom layout, else None."""
    if not layout.custom:
        return None
    _, obsk = _import_mamujoco()
    (all_joints,), edges, globals_ = obsk.get_parts_and_edges(layout.scenario, None)
    if layout.groups == EACH_JOINT:
        parts = [(j,) for j in sorted(all_joints, key=lambda j: j.act_ids)]
    else:
        by_label = {j.label: j for j in all_joints}
        parts = [tuple(by_label[label] for label in group) for group in layout.groups or ()]
    return {"partition": parts, "edges": edges, "globals": globals_}


@contextlib.contextmanager
def quiet_model_compiler():
    """Drop MuJoCo's compiler warning about the stock HalfCheetah model's deprecated attribute.

    MuJoCo would print it and write MUJOCO_LOG.TXT into the working directory for every env built;
    other MuJoCo warnings raised inside the block are re-raised as Python warnings.
    """
    import mujoco

    previous = mujoco.get_mju_user_warning()
    messages: list[str] = []
    mujoco.set_mju_user_warning(messages.append)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)
        for message in messages:
            if "settotalmass" not in message:
                warnings.warn(f"MuJoCo: {message}", stacklevel=3)


def _base_env(layout: Layout, render_mode: str | None):
    """The single-agent Gymnasium MuJoCo env (wrapped by gymnasium.make) that the layout factorises."""
    import gymnasium

    size = {"width": RENDER_WIDTH, "height": RENDER_HEIGHT}
    if layout.scenario == "ManySegmentSwimmer":
        # build the generated model in a private temporary file: Gymnasium-Robotics writes it into
        # its package folder under a fixed name, which races between worker processes
        from gymnasium_robotics.envs.multiagent_mujoco import many_segment_swimmer

        n_agents, per_agent = (int(v) for v in layout.name.split("x"))
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, f"many_segment_swimmer_{n_agents * per_agent}.xml")
            many_segment_swimmer.gen_asset(n_segs=n_agents * per_agent, asset_path=path)
            with quiet_model_compiler():
                return gymnasium.make("Swimmer-v5", xml_file=path, render_mode=render_mode, **size)
    with quiet_model_compiler():
        return gymnasium.make(f"{layout.scenario}-v5", render_mode=render_mode, **size)


def make_parallel_env(layout: Layout | str, agent_obsk: int = 1, render_mode: str | None = None):
    """Gymnasium-Robotics' own ``parallel_env`` for a layout (the reference the adapter reproduces)."""
    mamujoco_v1, _ = _import_mamujoco()
    layout = parse_id(layout) if isinstance(layout, str) else layout
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return mamujoco_v1.parallel_env(
            layout.scenario,
            layout.name,
            agent_obsk=agent_obsk,
            agent_factorization=_partition(layout),
            gym_env=_base_env(layout, render_mode),
        )


class _Trace:
    """Stand-in for ``mujoco.MjData`` whose arrays hold one constant or traced source indices."""

    def __init__(self, data, fields: tuple[str, ...], fill: float | None):
        offset = 0
        for name in _DATA_FIELDS:
            shape = getattr(data, name).shape
            if name in fields:
                size = int(np.prod(shape))
                values = (np.arange(size) + offset + 1) * _TRACE_SCALE if fill is None else np.full(size, fill)
                offset += size
            else:
                values = np.full(int(np.prod(shape)), np.nan)
            setattr(self, name, values.reshape(shape))


class MaMuJoCoEnv(TeamEnv):
    """One MaMuJoCo layout as a TeamEnv (see the module docstring for shapes)."""

    def __init__(
        self, layout: Layout, agent_obsk: int = 1, agent_id: bool = True, episode_steps: int = DEFAULT_EPISODE_STEPS
    ):
        self.layout = layout
        self.ma_env = make_parallel_env(layout, agent_obsk, render_mode="rgb_array")
        self._inner = self.ma_env.single_agent_env.unwrapped  # stepped directly: no wrapper overhead
        self._data = self._inner.data
        self.agents = list(self.ma_env.possible_agents)
        n = len(self.agents)
        parts = self.ma_env.agent_action_partitions
        self.joint_groups: list[tuple[str, ...]] = [tuple(j.label for j in part) for part in parts]
        """Per agent, the Gymnasium-Robotics labels of the joints it drives (= its action entries)."""
        act_sizes = [len(p) for p in parts]
        a_max = max(act_sizes)
        self._init_actions(parts, act_sizes)
        obs_sizes, d_obs = self._init_observations(n, agent_id)
        self._init_labels(parts, a_max)

        state_size = int(self.ma_env.single_agent_env.observation_space.shape[0])
        self.spec = TeamSpec(
            env_id=layout.env_id,
            n_agents=n,
            obs_kind="state",
            obs_shape=(d_obs,),
            obs_dtype="float32",
            obs_valid_size=tuple(obs_sizes),
            act_kind="continuous",
            act_size=a_max,
            act_valid_size=tuple(act_sizes),
            global_state_size=state_size,
            labels={
                "joint_pos": (n, a_max),
                "joint_vel": (n, a_max),
                "root_pos": (3,),
                "root_vel": (3,),
                "teammates_joint_state": (n, n - 1, 2 * a_max),
            },
            label_agent_axis={
                "joint_pos": 0,
                "joint_vel": 0,
                "root_pos": None,
                "root_vel": None,
                "teammates_joint_state": 0,
            },
            control_hz=1.0 / float(self._inner.dt),
            max_steps=int(episode_steps),
            # "obs_norm" (an option since removed) stays False in the spec: datasets and encoders keep their specs
            options={
                "env": layout.env_id,
                "agent_obsk": int(agent_obsk),
                "agent_id": bool(agent_id),
                "obs_norm": False,
                "episode_steps": int(episode_steps),
            },
        )
        self._t = 0
        self._self_check()

    # construction steps ------------------------------------------------------------------------
    def _init_actions(self, parts, act_sizes: list[int]) -> None:
        """The map of [N, A] actions in [-1, 1] onto the global control vector [U], in each
        actuator's range."""
        a_max = max(act_sizes)
        space = self.ma_env.single_agent_env.action_space
        n_ctrl = space.shape[0]
        self._act_agent = np.zeros(n_ctrl, dtype=np.intp)
        self._act_slot = np.zeros(n_ctrl, dtype=np.intp)
        for i, part in enumerate(parts):
            for j, joint in enumerate(part):
                self._act_agent[joint.act_ids], self._act_slot[joint.act_ids] = i, j
        self._act_flat = self._act_agent * a_max + self._act_slot  # index into the flattened [N, A]
        low, high = space.low.astype(np.float64), space.high.astype(np.float64)
        self._act_center, self._act_half = (high + low) / 2.0, (high - low) / 2.0  # control = center + a * half
        self._act_valid = np.arange(a_max)[None, :] < np.asarray(act_sizes)[:, None]  # [N, A] bool

    def _init_observations(self, n: int, agent_id: bool) -> tuple[list[int], int]:
        """The traced gather index (and clip bounds) of every observation entry; returns the
        agents' own observation sizes and the padded size D."""
        self._obs_fields = self._used_fields()
        probe = _Trace(self._data, self._obs_fields, None)
        traced = [self._build_obs(i, probe) for i in range(n)]
        upper = [self._build_obs(i, _Trace(self._data, self._obs_fields, _PROBE_BIG)) for i in range(n)]
        lower = [self._build_obs(i, _Trace(self._data, self._obs_fields, -_PROBE_BIG)) for i in range(n)]
        obs_sizes = [len(t) for t in traced]
        source_size = sum(getattr(self._data, f).size for f in self._obs_fields)
        zero_slot, one_slot = source_size, source_size + 1  # two constants appended to the source vector
        d_obs = max(obs_sizes) + (n if agent_id else 0)
        index = np.full((n, d_obs), zero_slot, dtype=np.intp)
        low = np.full((n, d_obs), -np.inf)
        high = np.full((n, d_obs), np.inf)
        for i, (t, up, lo) in enumerate(zip(traced, upper, lower)):
            src = np.rint(t / _TRACE_SCALE) - 1
            if not (np.all(np.abs(src - (t / _TRACE_SCALE - 1)) == 0) and np.all((src >= 0) & (src < source_size))):
                raise RuntimeError(f"{self.layout.env_id}: cannot trace the observation of agent {i}")
            index[i, : len(t)] = src.astype(np.intp)
            high[i, : len(t)] = np.where(up >= _PROBE_BIG, np.inf, up)
            low[i, : len(t)] = np.where(lo <= -_PROBE_BIG, -np.inf, lo)
            if agent_id:
                index[i, d_obs - n + i] = one_slot
        self._obs_index = index
        self._clip = (low, high) if np.isfinite(low).any() or np.isfinite(high).any() else None
        self._tail = np.array([0.0, 1.0])
        return obs_sizes, d_obs

    def _init_labels(self, parts, a_max: int) -> None:
        """Gather indices of the labels: one index into [qpos | qvel | 0] gives each agent's own
        joint positions then velocities [N, 2J], padded with 0 to the largest agent.

        Action entry j of agent i drives actuator ``act_ids``; its label is the joint that actuator
        transmits to in the MuJoCo model (``actuator_trnid``), not Gymnasium-Robotics' node
        ``qpos_ids``/``qvel_ids``, which on Humanoid swap abdomen_y and abdomen_z (docs/mamujoco.md)."""
        n = len(parts)
        model = self._inner.model
        nq, nv = self._data.qpos.size, self._data.qvel.size
        self._joint_state_index = np.full((n, 2 * a_max), nq + nv, dtype=np.intp)
        for i, part in enumerate(parts):
            for j, joint in enumerate(part):
                act = int(joint.act_ids)
                if int(model.actuator_trntype[act]) != _TRN_JOINT:
                    raise RuntimeError(f"{self.layout.env_id}: actuator {act} does not drive a joint")
                jid = int(model.actuator_trnid[act, 0])
                self._joint_state_index[i, j] = int(model.jnt_qposadr[jid])
                self._joint_state_index[i, a_max + j] = nq + int(model.jnt_dofadr[jid])
        self._root_index = np.array([0, 1, 2, nq, nq + 1, nq + 2], dtype=np.intp)
        self._teammates = np.array([[k for k in range(n) if k != i] for i in range(n)], dtype=np.intp)

    # construction helpers ----------------------------------------------------------------------
    def _used_fields(self) -> tuple[str, ...]:
        cats = {c for depth in self.ma_env.local_categories for c in depth} | set(self.ma_env.global_categories)
        unknown = cats - set(_DATA_FIELDS)
        if unknown:
            raise UserError(f"{self.layout.env_id}: observation categories {sorted(unknown)} are not supported")
        return tuple(f for f in _DATA_FIELDS if f in cats)

    def _build_obs(self, agent: int, data) -> np.ndarray:
        _, obsk = _import_mamujoco()
        e = self.ma_env
        return obsk.build_obs(data, e.k_dicts[agent], e.local_categories, e.mujoco_globals, e.global_categories)

    def _self_check(self) -> None:
        """The traced observations must equal Gymnasium-Robotics' own at a non-trivial state."""
        import mujoco

        # a state off the initial pose, with velocities beyond the clip ranges (the env's seeded
        # random generator is left untouched; reset() must come before the first step anyway)
        qpos = self._inner.init_qpos + np.linspace(-0.1, 0.1, self._data.qpos.size)
        self._inner.set_state(qpos, np.linspace(-30.0, 30.0, self._data.qvel.size))
        mujoco.mj_rnePostConstraint(self._inner.model, self._data)
        fast = self._raw_obs()
        for i, agent in enumerate(self.agents):
            ref = self.ma_env._get_obs_agent(i)
            if not np.array_equal(fast[i, : ref.size], ref):
                raise RuntimeError(
                    f"{self.layout.env_id}: traced observation of {agent} differs from Gymnasium-Robotics' build_obs"
                )

    # per-step work -------------------------------------------------------------------------------
    def _raw_obs(self) -> np.ndarray:
        """[N, D] float64: every agent's observation, padding and one-hot id, gathered in one index."""
        d = self._data
        source = np.concatenate([getattr(d, f).ravel() for f in self._obs_fields] + [self._tail])
        obs = source[self._obs_index]
        if self._clip is not None:
            np.clip(obs, self._clip[0], self._clip[1], out=obs)
        return obs

    def _labels(self) -> dict[str, np.ndarray]:
        d = self._data
        source = np.concatenate([d.qpos, d.qvel, self._tail[:1]])
        joint_state = source[self._joint_state_index].astype(np.float32)  # [N, 2J]: qpos | qvel
        root = source[self._root_index].astype(np.float32)
        j = self._act_valid.shape[1]
        return {
            "joint_pos": joint_state[:, :j],
            "joint_vel": joint_state[:, j:],
            "root_pos": root[:3],
            "root_vel": root[3:],
            "teammates_joint_state": joint_state[self._teammates],
        }

    def _control_from_checked(self, actions) -> np.ndarray:
        """[N, A] normalised actions -> [U] control vector; padded entries are never read.

        The same checks as ``TeamEnv.check_actions`` (shape, finite; then clipped to [-1, 1]) on
        the entries that are used, without its per-step copies.
        """
        a = np.asarray(actions, dtype=np.float32)
        if a.shape != self._act_valid.shape:
            self.check_actions(a)  # raises the contract's shape error
        used = a.take(self._act_flat).astype(np.float64)  # [U], in control order
        if not math.isfinite(used.sum()):
            self.check_actions(np.where(self._act_valid, a, 0.0))  # raises naming the agent and entry
        np.maximum(used, -1.0, out=used)
        np.minimum(used, 1.0, out=used)
        np.multiply(used, self._act_half, out=used)
        return np.add(used, self._act_center, out=used)

    def _obs(self) -> np.ndarray:
        return self._raw_obs().astype(np.float32)

    # the contract ----------------------------------------------------------------------------------
    def _reset(self, seed: int | None) -> TeamStep:
        state, info = self._inner.reset(seed=seed)
        self._t = 0
        return TeamStep(
            obs=self._obs(),
            global_state=state.astype(np.float32),
            labels=self._labels(),
            reward=0.0,
            terminated=False,
            truncated=False,
            info=info,
        )

    def _step(self, actions: np.ndarray) -> TeamStep:
        """actions: [N, A] in [-1, 1]; entries past ``spec.act_valid_size[i]`` are ignored."""
        control = self._control_from_checked(actions)
        state, reward, terminated, _, info = self._inner.step(control)
        self._t += 1
        truncated = self._t >= self.spec.max_steps
        return TeamStep(
            obs=self._obs(),
            global_state=state.astype(np.float32),
            labels=self._labels(),
            reward=float(reward),
            terminated=bool(terminated),
            truncated=truncated,
            info=info,
        )

    def _render(self) -> np.ndarray:
        """RGB frame [240, 320, 3] uint8 of the current state (headless with MUJOCO_GL=egl)."""
        return np.ascontiguousarray(self._inner.render())

    def _close(self) -> None:
        self.ma_env.close()

    # action mapping (public so callers and tests can check it) ----------------------------------
    def to_control(self, actions: np.ndarray) -> np.ndarray:
        """[N, A] normalised actions in [-1, 1] -> [U] float64 control vector of the MuJoCo model."""
        a = np.asarray(actions, dtype=np.float64)
        return self._act_center + a[self._act_agent, self._act_slot] * self._act_half

    def from_control(self, control: np.ndarray) -> np.ndarray:
        """[U] control vector -> [N, A] float32 normalised actions (padded entries 0)."""
        out = np.zeros(self._act_valid.shape, dtype=np.float64)
        out[self._act_agent, self._act_slot] = (
            np.asarray(control, dtype=np.float64) - self._act_center
        ) / self._act_half
        return out.astype(np.float32)


def make(cfg: MamujocoOptions) -> MaMuJoCoEnv:
    """Build ``cfg.env`` (registered in ``ma2cl.collect.registry`` for the mamujoco/... ids)."""
    layout = parse_id(cfg.env)
    if cfg.agent_obsk < 0:
        raise UserError(f"--agent-obsk {cfg.agent_obsk}: expected an integer >= 0 (joint hops observed)")
    if cfg.episode_steps < 0:
        raise UserError(
            f"--episode-steps {cfg.episode_steps}: expected >= 1, or 0 for the default ({DEFAULT_EPISODE_STEPS})"
        )
    return MaMuJoCoEnv(
        layout,
        agent_obsk=cfg.agent_obsk,
        agent_id=cfg.agent_id,
        episode_steps=cfg.episode_steps or DEFAULT_EPISODE_STEPS,
    )
