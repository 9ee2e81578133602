"""Multi-Agent MuJoCo adapter: exact observations vs Gymnasium-Robotics, action mapping, episodes, options."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from ma2cl.collect.mamujoco.env import DEFAULT_EPISODE_STEPS, _partition, ids, make, quiet_model_compiler
from ma2cl.collect.mamujoco.layouts import LAYOUTS
from ma2cl.collect.mamujoco.options import MamujocoOptions
from ma2cl.collect.registry import EnvConfig, make_env
from ma2cl.core.errors import UserError

REQUIRED_IDS = [
    "mamujoco/HalfCheetah-2x3",
    "mamujoco/HalfCheetah-6x1",
    "mamujoco/HalfCheetah-3x2",
    "mamujoco/Ant-2x4",
    "mamujoco/Ant-4x2",
    "mamujoco/Ant-8x1",
    "mamujoco/Walker2d-2x3",
    "mamujoco/Walker2d-6x1",
    "mamujoco/Walker2d-3x2",
    "mamujoco/Hopper-3x1",
    "mamujoco/Humanoid-9|8",
    "mamujoco/Humanoid-17x1",
    "mamujoco/Swimmer-2x1",
    "mamujoco/ManySegmentSwimmer-10x2",
]
STEPS = 60


def reference_env(env_id: str, agent_obsk: int = 1):
    """Gymnasium-Robotics' own parallel_env, built the documented way (no adapter code but the partition)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from gymnasium_robotics import mamujoco_v1
    layout = LAYOUTS[env_id]
    with quiet_model_compiler():
        return mamujoco_v1.parallel_env(
            layout.scenario, layout.name, agent_obsk=agent_obsk, agent_factorization=_partition(layout)
        )


def raw_actions(ref, actions: np.ndarray) -> dict[str, np.ndarray]:
    """Normalised [N, A] actions -> per-agent actions in the reference env's raw action ranges."""
    out = {}
    for i, agent in enumerate(ref.possible_agents):
        space = ref.action_space(agent)
        low, high = space.low.astype(np.float64), space.high.astype(np.float64)
        a = actions[i, : space.shape[0]].astype(np.float64)
        out[agent] = (high + low) / 2.0 + a * ((high - low) / 2.0)
    return out


def assert_same_obs(step, ref_obs: dict, ref, n_id: int):
    for i, agent in enumerate(ref.possible_agents):
        size = ref_obs[agent].shape[0]
        assert step.obs.dtype == np.float32
        np.testing.assert_array_equal(step.obs[i, :size], ref_obs[agent].astype(np.float32))
        np.testing.assert_array_equal(step.obs[i, size : step.obs.shape[1] - n_id], 0.0)
        if n_id:
            np.testing.assert_array_equal(step.obs[i, -n_id:], np.eye(n_id, dtype=np.float32)[i])


def test_ids_cover_the_required_layouts():
    assert set(REQUIRED_IDS) <= set(ids())
    assert all(i.startswith("mamujoco/") for i in ids())


@pytest.mark.parametrize("env_id", REQUIRED_IDS)
def test_observations_equal_gymnasium_robotics(env_id):
    env = make(MamujocoOptions(env=env_id))
    ref = reference_env(env_id)
    n, spec = env.spec.n_agents, env.spec
    assert spec.obs_valid_size == tuple(ref.observation_space(a).shape[0] for a in ref.possible_agents)
    assert spec.act_valid_size == tuple(ref.action_space(a).shape[0] for a in ref.possible_agents)
    step = env.reset(seed=7)
    ref_obs, _ = ref.reset(seed=7)
    assert_same_obs(step, ref_obs, ref, n)
    np.testing.assert_array_equal(step.global_state, ref.state().astype(np.float32))
    rng = np.random.default_rng(0)
    for _ in range(STEPS):
        actions = rng.uniform(-1, 1, size=(n, spec.act_size)).astype(np.float32)
        step = env.step(actions)
        ref_obs, rewards, terms, truncs, _ = ref.step(raw_actions(ref, actions))
        assert_same_obs(step, ref_obs, ref, n)
        np.testing.assert_array_equal(step.global_state, ref.state().astype(np.float32))
        assert step.reward == rewards["agent_0"]
        assert step.terminated == terms["agent_0"] and step.truncated == truncs["agent_0"]
        for key, shape in spec.labels.items():
            assert step.labels[key].shape == shape and step.labels[key].dtype == np.float32, key
        if step.terminated:
            break
    env.close()
    ref.close()


@pytest.mark.parametrize(
    "env_id,agent_obsk",
    [("mamujoco/Ant-4x2", 0), ("mamujoco/Walker2d-3x2", 2), ("mamujoco/Hopper-3x1", 2), ("mamujoco/Humanoid-9|8", 0)],
)
def test_observations_equal_for_other_depths_without_ids(env_id, agent_obsk):
    env = make(MamujocoOptions(env=env_id, agent_obsk=agent_obsk, agent_id=False))
    ref = reference_env(env_id, agent_obsk)
    step, (ref_obs, _) = env.reset(seed=3), ref.reset(seed=3)
    assert_same_obs(step, ref_obs, ref, 0)
    rng = np.random.default_rng(1)
    for _ in range(10):
        actions = rng.uniform(-1, 1, size=(env.spec.n_agents, env.spec.act_size)).astype(np.float32)
        step, (ref_obs, *_) = env.step(actions), ref.step(raw_actions(ref, actions))
        assert_same_obs(step, ref_obs, ref, 0)


@pytest.mark.parametrize("env_id", REQUIRED_IDS)
def test_every_joint_is_driven_by_exactly_one_agent(env_id):
    env = make(MamujocoOptions(env=env_id))
    act_ids = sorted(j.act_ids for part in env.ma_env.agent_action_partitions for j in part)
    assert act_ids == list(range(env.ma_env.single_agent_env.action_space.shape[0]))
    assert [len(g) for g in env.joint_groups] == list(env.spec.act_valid_size)
    name = LAYOUTS[env_id].name
    if "|" in name:  # "9|8": joints per agent
        assert env.spec.act_valid_size == tuple(int(v) for v in name.split("|"))
    else:  # "NxM": N agents with M joints each
        n_agents, per_agent = (int(v) for v in name.split("x"))
        assert env.spec.act_valid_size == (per_agent,) * n_agents


def test_action_mapping_round_trips_and_matches_gymnasium_robotics():
    rng = np.random.default_rng(0)
    for env_id in ("mamujoco/Humanoid-9|8", "mamujoco/Ant-8x1", "mamujoco/HalfCheetah-3x2"):
        env = make(MamujocoOptions(env=env_id))
        ref = env.ma_env
        space = ref.single_agent_env.action_space
        a = rng.uniform(-1, 1, size=(env.spec.n_agents, env.spec.act_size)).astype(np.float32)
        a[~env._act_valid] = 0.0
        control = env.to_control(a)
        np.testing.assert_array_equal(control, ref.map_local_actions_to_global_action(raw_actions(ref, a)))
        np.testing.assert_allclose(env.from_control(control), a, atol=1e-6)
        ones = np.ones_like(a)
        np.testing.assert_allclose(env.to_control(ones), space.high, rtol=1e-6)
        np.testing.assert_allclose(env.to_control(-ones), space.low, rtol=1e-6)
        u = rng.uniform(space.low, space.high)
        np.testing.assert_allclose(env.to_control(env.from_control(u)), u, atol=1e-6)


def test_padded_action_entries_are_ignored():
    env = make(MamujocoOptions(env="mamujoco/Humanoid-9|8"))
    assert env.spec.act_valid_size == (9, 8)
    a = np.random.default_rng(0).uniform(-1, 1, size=(2, 9)).astype(np.float32)
    b = a.copy()
    b[1, 8] = np.nan
    s1 = env.reset(seed=0)
    s1 = env.step(a)
    s2 = env.reset(seed=0)
    s2 = env.step(b)
    np.testing.assert_array_equal(s1.obs, s2.obs)


def test_same_seed_same_trajectory_other_seed_differs():
    def rollout(seed):
        env = make(MamujocoOptions(env="mamujoco/Ant-4x2"))
        rng = np.random.default_rng(5)
        steps = [env.reset(seed=seed)]
        for _ in range(15):
            steps.append(env.step(rng.uniform(-1, 1, size=(4, 2))))
        return np.stack([s.obs for s in steps]), np.array([s.reward for s in steps])

    obs_a, rew_a = rollout(11)
    obs_b, rew_b = rollout(11)
    obs_c, _ = rollout(12)
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(rew_a, rew_b)
    assert not np.array_equal(obs_a, obs_c)


def test_truncation_and_termination_are_separate():
    env = make(MamujocoOptions(env="mamujoco/HalfCheetah-6x1", episode_steps=5))
    assert env.spec.max_steps == 5
    env.reset(seed=0)
    flags = [(s.terminated, s.truncated) for s in (env.step(np.zeros((6, 1))) for _ in range(5))]
    assert flags == [(False, False)] * 4 + [(False, True)]
    with pytest.raises(UserError, match="reset"):
        env.step(np.zeros((6, 1)))
    assert make(MamujocoOptions(env="mamujoco/HalfCheetah-6x1")).spec.max_steps == DEFAULT_EPISODE_STEPS

    hopper = make(MamujocoOptions(env="mamujoco/Hopper-3x1"))
    hopper.reset(seed=0)
    for _ in range(300):
        step = hopper.step(np.array([[1.0], [-1.0], [1.0]]))  # a full push makes the hopper fall
        if step.terminated:
            break
    assert step.terminated and not step.truncated and hopper._t < 300


def test_labels_are_the_agents_joint_states():
    env = make(MamujocoOptions(env="mamujoco/Walker2d-3x2"))
    env.reset(seed=0)
    step = env.step(np.random.default_rng(0).uniform(-1, 1, size=(3, 2)))
    data = env._data
    for i, part in enumerate(env.ma_env.agent_action_partitions):
        for j, joint in enumerate(part):
            assert step.labels["joint_pos"][i, j] == np.float32(data.qpos[joint.qpos_ids])
            assert step.labels["joint_vel"][i, j] == np.float32(data.qvel[joint.qvel_ids])
    np.testing.assert_array_equal(step.labels["root_pos"], data.qpos[:3].astype(np.float32))
    np.testing.assert_array_equal(step.labels["root_vel"], data.qvel[:3].astype(np.float32))
    mates = step.labels["teammates_joint_state"]
    assert mates.shape == (3, 2, 4)
    np.testing.assert_array_equal(
        mates[0, 1], np.concatenate([step.labels["joint_pos"][2], step.labels["joint_vel"][2]])
    )
    # heterogeneous joint counts are padded with 0
    het = make(MamujocoOptions(env="mamujoco/Humanoid-9|8"))
    assert het.reset(seed=0).labels["joint_pos"][1, 8] == 0.0


def test_obs_norm_was_removed_and_is_refused_in_one_line(tmp_path, capsys):
    from ma2cl.core.cli import main
    from ma2cl.core.config import from_dict

    with pytest.raises(SystemExit) as e:
        main(["collect", "mamujoco/HalfCheetah-2x3", "--obs-norm", "--episodes", "1", "--out", str(tmp_path / "d")])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and "--obs-norm: removed" in err[0], err
    assert not (tmp_path / "d").exists()
    with pytest.raises(UserError, match="--obs-norm: removed"):  # a saved config that turned it on
        from_dict(MamujocoOptions, {"env": "mamujoco/HalfCheetah-2x3", "obs_norm": True}, "config.json")
    env = make(from_dict(MamujocoOptions, {"env": "mamujoco/HalfCheetah-2x3", "obs_norm": False}, "config.json"))
    assert env.spec.options["obs_norm"] is False  # specs (and datasets) are unchanged
    assert not hasattr(env, "get_obs_norm_state")


def test_bad_input_gives_user_errors():
    with pytest.raises(UserError, match="HalfCheetah.*Walker2d"):
        make_env("mamujoco/Cheetah-2x3")
    with pytest.raises(UserError, match="mamujoco/Ant-2x4, mamujoco/Ant-4x2, mamujoco/Ant-8x1"):
        make_env("mamujoco/Ant-3x3")
    with pytest.raises(UserError, match=r"^obs is an option of drones/\.\.\. environments, not of mamujoco/Ant-4x2$"):
        make_env("mamujoco/Ant-4x2", obs="rgb")
    with pytest.raises(UserError, match="agent-obsk"):
        make_env("mamujoco/Ant-4x2", agent_obsk=-1)
    # the former flat options: another family's option is accepted at its default only
    with pytest.raises(UserError, match="agents is an option of drones/"):
        EnvConfig(env="mamujoco/Ant-4x2", act="pid", agents=7)
    env = make_env(EnvConfig(env="mamujoco/Ant-4x2", act="pid", agents=4))
    assert env.spec.n_agents == 4 and env.spec.options == {
        "env": "mamujoco/Ant-4x2",
        "episode_steps": 1000,
        "agent_obsk": 1,
        "agent_id": True,
        "obs_norm": False,
    }
    with pytest.raises(UserError, match="before reset"):
        env.step(np.zeros((4, 2)))
    env.reset(seed=0)
    with pytest.raises(UserError, match=r"expected \(4, 2\)"):
        env.step(np.zeros((4, 3)))
    with pytest.raises(UserError, match=r"expected \(4, 2\)"):
        env.step(np.zeros(2))
    bad = np.zeros((4, 2))
    bad[2, 1] = np.nan
    with pytest.raises(UserError, match="agent 2"):
        env.step(bad)


def test_spec_round_trips_and_rebuilds_the_env():
    env = make(MamujocoOptions(env="mamujoco/Swimmer-2x1", agent_obsk=2, episode_steps=0))
    from ma2cl.core.env import TeamSpec

    spec = TeamSpec.from_json(json.loads(json.dumps(env.spec.to_json())))
    assert spec == env.spec
    rebuilt = make_env(MamujocoOptions(**spec.options))
    assert rebuilt.spec == env.spec
    assert spec.control_hz == pytest.approx(25.0)  # Swimmer: 0.01 s x 4 frames


def test_worker_processes_build_and_auto_reset():
    from ma2cl.collect.vec import VecTeamEnv

    # ManySegmentSwimmer generates its model file: two workers building it at once must not collide
    cfg = MamujocoOptions(env="mamujoco/ManySegmentSwimmer-10x2", episode_steps=3)
    with VecTeamEnv(cfg, n_envs=2, seed=0, workers=2) as vec:
        batch = vec.reset()
        assert batch.obs.shape == (2, 10, 16) and batch.global_state.shape == (2, 44)
        for _ in range(3):
            batch = vec.step(np.zeros((2, 10, 2), np.float32))
        assert batch.truncated.all() and not batch.terminated.any()
        assert (batch.episode_length == 3).all()
