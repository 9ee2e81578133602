"""The drones TeamEnv: spaces, labels, rewards, determinism, bad input, and the PettingZoo wrapper."""

import numpy as np
import pybullet as p
import pytest

from ma2cl.collect.drones import tasks
from ma2cl.collect.drones.env import ids
from ma2cl.collect.drones.options import DronesOptions
from ma2cl.collect.registry import make_env
from ma2cl.core.errors import UserError


def _env(**kw):
    kw.setdefault("agents", 3)
    kw.setdefault("episode_steps", 20)
    return make_env(kw.pop("env", "drones/flock"), **kw)


def test_ids_and_spec():
    assert ids() == ["drones/flock", "drones/leader_follower"]
    env = _env(act="rpm", agents=4)
    s = env.spec
    assert (s.n_agents, s.obs_shape, s.obs_dtype, s.act_size, s.global_state_size) == (4, (12,), "float32", 4, 48)
    assert s.labels["teammates_rel_position"] == (4, 3, 3) and s.labels["position"] == (4, 3)
    assert s.max_steps == 20 and s.control_hz == 48.0 and s.options["act"] == "rpm"
    assert _env(episode_steps=0).spec.max_steps == 240 and _env(act="pid").spec.act_size == 3
    env.close()


def test_kin_observation_is_normalised_and_clipped():
    env = _env(agents=2)
    env.reset(0)
    quat = np.array([p.getQuaternionFromEuler([0.1, -0.2, 0.3]), [0, 0, 0, 1]])
    env.world.place(
        np.array([[3.0, -1.5, 2.5], [20.0, -20.0, 9.0]]),
        quat=quat,
        vel=np.array([[1.5, -0.3, 0.6], [5.0, -5.0, -5.0]]),
        ang_vel=np.array([[2.0, 0, -1.0], [30, 0, 0]]),
    )
    step = env._observe(0.0, np.zeros(2), False)
    np.testing.assert_allclose(
        step.obs[0], [0.2, -0.1, 0.5, 0.1 / np.pi, -0.2 / np.pi, 0.3 / np.pi, 0.5, -0.1, 0.2, 0.2, 0.0, -0.1], atol=1e-5
    )
    np.testing.assert_allclose(step.obs[1], [1, -1, 1, 0, 0, 0, 1, -1, -1, 1, 0, 0], atol=1e-6)
    assert step.obs.dtype == np.float32 and step.global_state.dtype == np.float32
    np.testing.assert_array_equal(step.global_state, step.obs.reshape(-1))
    np.testing.assert_allclose(step.labels["velocity"][0], [1.5, -0.3, 0.6], atol=1e-6)
    np.testing.assert_allclose(step.labels["attitude"][0], [0.1, -0.2, 0.3], atol=1e-6)
    np.testing.assert_allclose(step.labels["angular_velocity"][1], [30, 0, 0], atol=1e-5)
    env.close()


def test_observations_stay_in_bounds_under_random_actions():
    env = _env(act="rpm", agents=2, episode_steps=60)
    env.reset(1)
    rng = np.random.default_rng(0)
    for _ in range(60):
        step = env.step(rng.uniform(-1, 1, (2, 4)))
        assert step.obs.shape == (2, 12) and np.isfinite(step.obs).all()
        assert step.obs.min() >= -1 and step.obs.max() <= 1 and (step.obs[:, 2] >= 0).all()
    assert step.truncated and not step.terminated
    env.close()


def test_teammates_relative_positions_in_index_order():
    env = _env(agents=3)
    env.reset(0)
    pos = np.array([[0.0, 0.0, 1.0], [1.0, 2.0, 1.5], [-1.0, 0.5, 0.5]])
    env.world.place(pos)
    rel = env._observe(0.0, np.zeros(3), False).labels["teammates_rel_position"]
    expected = np.array(
        [[pos[1] - pos[0], pos[2] - pos[0]], [pos[0] - pos[1], pos[2] - pos[1]], [pos[0] - pos[2], pos[1] - pos[2]]]
    )
    np.testing.assert_allclose(rel, expected, atol=1e-6)
    env.close()


POS = np.array([[0.5, -0.2, 0.7], [1.0, 0.3, 1.1], [0.2, -0.4, 0.2]])


def _reward_oracle(task, variant, pos):
    """The reward formulas of docs/drones.md written directly in NumPy (independent of RewardFunction's
    term lists): pos [N, 3] -> [N] individual rewards."""
    n = pos.shape[0]
    out = np.empty(n)
    d = tasks.TARGET[task] - pos[0]
    out[0] = -(d @ d)
    if task == "flock":
        axis = 1 if variant == "paper" else 2
        out[1:] = -np.square(pos[1:, axis] - pos[:-1, axis])
    elif variant == "paper":
        out[1:] = -np.square(pos[1:] - pos[0]).sum(axis=1) / n
    else:
        out[1:] = -np.square(pos[1:, 2] - pos[0, 2]) / n
    return out


@pytest.mark.parametrize(
    "task,variant,expected",
    [
        # r_0 = -||p - x_0||^2 with p = (0, 0, 1): 0.25 + 0.04 + 0.09 = 0.38
        ("flock", "paper", [-0.38, -((0.3 + 0.2) ** 2), -((-0.4 - 0.3) ** 2)]),
        ("flock", "original", [-0.38, -((1.1 - 0.7) ** 2), -((0.2 - 1.1) ** 2)]),
        # p = (0, 0, 0.5): 0.25 + 0.04 + 0.04 = 0.33; followers -(1/3) ||x_i - x_0||^2
        ("leader_follower", "paper", [-0.33, -(0.25 + 0.25 + 0.16) / 3, -(0.09 + 0.04 + 0.25) / 3]),
        ("leader_follower", "original", [-0.33, -(0.4**2) / 3, -(0.5**2) / 3]),
    ],
)
def test_reward_formulas(task, variant, expected):
    rewards, team = tasks.RewardFunction(task, variant, 3)(POS)
    np.testing.assert_allclose(rewards, expected, rtol=1e-12)
    assert team == pytest.approx(sum(expected), rel=1e-12)


def test_team_reward_is_the_sum_of_individual_rewards_from_the_stepped_state():
    env = _env(env="drones/leader_follower", reward="original", random_init=True)
    env.reset(3)
    step = env.step(np.zeros((3, 3)))
    r = _reward_oracle("leader_follower", "original", env.world.pos)
    np.testing.assert_allclose(step.info["agent_rewards"], r, rtol=1e-12)
    assert step.reward == pytest.approx(r.sum())
    env.close()


def test_random_init_is_seeded_and_separated():
    env = _env(agents=6, random_init=True)
    a, b, c = env.reset(7).labels["position"], env.reset(7).labels["position"], env.reset(8).labels["position"]
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    d = np.linalg.norm(a[:, None] - a[None], axis=2) + np.eye(6)
    assert d.min() >= 0.25 and (a[:, 2] >= 0.1).all()
    published = _env(agents=6).reset(7).labels["position"]
    np.testing.assert_allclose(published[:, 2], 0.1125)
    env.close()


@pytest.mark.parametrize("act", ["rpm", "pid", "vel"])
def test_same_seed_and_actions_give_bit_identical_observations(act):
    cfg = dict(act=act, agents=3, random_init=True, episode_steps=30)
    envs = [_env(**cfg), _env(**cfg)]
    actions = np.random.default_rng(1).uniform(-1, 1, (30, 3, envs[0].spec.act_size))

    def rollout(env, seed):
        out = [env.reset(seed).obs]
        out += [env.step(a).obs for a in actions]
        return np.stack(out)

    first = rollout(envs[0], 5)
    assert np.array_equal(first, rollout(envs[1], 5))
    assert np.array_equal(first, rollout(envs[0], 5))  # after a reset of a used env, too
    assert not np.array_equal(first, rollout(envs[1], 6))
    for e in envs:
        e.close()


def test_rgb_observations_shape_depth_and_yaw_sensitivity():
    env = _env(obs="rgb", agents=2, episode_steps=3, frame_every=2)
    step = env.reset(0)
    assert env.spec.obs_shape == (48, 64, 4) and env.spec.obs_dtype == "uint8"
    assert step.obs.shape == (2, 48, 64, 4) and step.obs.dtype == np.uint8
    depth = step.obs[0, :, :, 3]
    assert depth.min() < 100 and depth.max() == 255  # the ground is near, the horizon far
    assert depth[-1].mean() < depth[0].mean()  # bottom rows see the ground close by
    first = step.obs.copy()
    start = env.world.pos.copy()
    quat = np.array([p.getQuaternionFromEuler([0, 0, np.pi / 2])] * 2)
    env.world.place(start, quat=quat)
    step = env.step(np.zeros((2, 3)))  # t = 1: frame_every=2 keeps the old frame
    np.testing.assert_array_equal(step.obs, first)
    step = env.step(np.zeros((2, 3)))  # t = 2: refreshed, now looking along +y
    assert np.abs(step.obs[0, :, :, :3].astype(int) - first[0, :, :, :3]).mean() > 5
    alpha = _env(obs="rgb", agents=2, rgb_fourth="alpha").reset(0).obs
    assert (alpha[..., 3] == 255).all()
    env.close()


def test_render_returns_the_chase_view():
    env = _env(agents=2)
    env.reset(0)
    frame = env.render()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8 and frame.std() > 5
    env.close()


@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(agents=1), "--agents 1"),
        (dict(obs="depth"), "--obs 'depth'"),
        (dict(act="torque"), "--act 'torque'"),
        (dict(reward="dense"), "--reward 'dense'"),
        (dict(episode_steps=-1), "--episode-steps -1"),
        (dict(physics_hz=240, control_hz=50), "--physics-hz 240"),
        (dict(frame_every=0), "--frame-every 0"),
        (dict(env="drones/hover"), "drones/hover"),
        (dict(agents=2.0), "--agents 2.0: expected an integer"),
        (dict(agent_obsk=2), "^agent_obsk is an option of mamujoco/... environments, not of drones/flock$"),
        (dict(frames=2), "^frames: unknown option for drones/flock; its options are episode_steps, obs, act"),
    ],
)
def test_bad_options_raise_user_errors(kw, match):
    with pytest.raises(UserError, match=match):
        _env(**kw)


def test_bad_actions_raise_user_errors_and_out_of_range_actions_are_clipped():
    env = _env(act="pid", agents=2)
    env.reset(0)
    with pytest.raises(UserError, match=r"shape \(2, 4\)"):
        env.step(np.zeros((2, 4)))
    bad = np.zeros((2, 3))
    bad[1, 2] = np.nan
    with pytest.raises(UserError, match="agent 1 entry 2"):
        env.step(bad)
    with pytest.raises(UserError, match="inf"):
        env.step(np.full((2, 3), np.inf))
    big, one = _env(act="rpm", agents=2), _env(act="rpm", agents=2)
    big.reset(0), one.reset(0)
    np.testing.assert_array_equal(big.step(np.full((2, 4), 7.0)).obs, one.step(np.ones((2, 4))).obs)
    for e in (env, big, one):
        e.close()


def test_pettingzoo_parallel_api():
    from pettingzoo.test import parallel_api_test

    from ma2cl.collect.drones.pettingzoo_env import DronesParallelEnv

    env = DronesParallelEnv(DronesOptions("drones/leader_follower", agents=3, episode_steps=15))
    parallel_api_test(env, num_cycles=40)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"drone_0", "drone_1", "drone_2"} and env.state().shape == (36,)
    _, rewards, _, trunc, _ = env.step({a: np.zeros(3, np.float32) for a in env.agents})
    team = _reward_oracle("leader_follower", "paper", env.team.world.pos)
    np.testing.assert_allclose([rewards[f"drone_{i}"] for i in range(3)], team)
    env.close()


@pytest.mark.parametrize("task", tasks.TASKS)
@pytest.mark.parametrize("variant", tasks.REWARDS)
def test_reward_function_matches_the_formulas(task, variant):
    pos = np.random.default_rng(0).normal(size=(5, 3))
    rewards, team = tasks.RewardFunction(task, variant, 5)(pos)
    expected = _reward_oracle(task, variant, pos)
    np.testing.assert_allclose(rewards, expected, rtol=1e-12, atol=1e-14)
    assert team == pytest.approx(expected.sum(), rel=1e-12)


@pytest.mark.parametrize("task", tasks.TASKS)
@pytest.mark.parametrize("variant", tasks.REWARDS)
def test_reward_function_on_the_flat_state_list_matches_the_formulas(task, variant):
    rng = np.random.default_rng(3)
    fn = tasks.RewardFunction(task, variant, 4)
    for stride in (12, 3, 12):  # the offsets are remade when the stride changes
        rows = rng.normal(size=(4, stride))
        rewards, team = fn.of_flat(rows.reshape(-1).tolist(), stride)
        expected = _reward_oracle(task, variant, rows[:, :3])
        np.testing.assert_allclose(rewards, expected, rtol=1e-12, atol=1e-14)
        assert team == pytest.approx(expected.sum(), rel=1e-12)


@pytest.mark.parametrize("act,agents", [("rpm", 2), ("pid", 2), ("pid", 3), ("rpm", 5)])
def test_plain_float_step_paths_give_the_generic_paths_trajectory(act, agents):
    # rpm and pid steps on the world's state lists against action_to_rpm on the arrays (check_actions,
    # NumPy state): bit-identical observations, labels and rewards, clipped and float64 actions included
    fast, ref = _env(act=act, agents=agents, episode_steps=30), _env(act=act, agents=agents, episode_steps=30)
    assert fast._rpm_lists or fast._pid_lists or agents > 3
    ref._rpm_lists = ref._pid_lists = False
    rng = np.random.default_rng(4)
    a, b = fast.reset(0), ref.reset(0)
    for t in range(40):
        act_t = rng.uniform(-1.2, 1.2, (agents, fast.spec.act_size))
        act_t = act_t.astype(np.float32) if t % 2 else act_t
        a, b = fast.step(act_t), ref.step(act_t)
        assert a.obs.tobytes() == b.obs.tobytes() and a.global_state.tobytes() == b.global_state.tobytes()
        assert list(a.labels) == list(b.labels)
        for k in a.labels:
            assert a.labels[k].dtype == b.labels[k].dtype and a.labels[k].shape == b.labels[k].shape
            assert a.labels[k].tobytes() == b.labels[k].tobytes(), k
        assert a.reward == b.reward and a.truncated == b.truncated and a.info["t"] == b.info["t"]
        assert a.info["agent_rewards"].tobytes() == b.info["agent_rewards"].tobytes()
        if a.truncated:
            a, b = fast.reset(), ref.reset()
    fast.close()
    ref.close()


def test_returned_steps_are_not_changed_by_later_steps():
    env = _env(act="pid", agents=2)
    env.reset(0)
    first = env.step(np.full((2, 3), 0.5, np.float32))
    kept = (first.obs.copy(), {k: v.copy() for k, v in first.labels.items()}, first.info["agent_rewards"].copy())
    for _ in range(3):
        env.step(np.full((2, 3), -0.5, np.float32))
    np.testing.assert_array_equal(first.obs, kept[0])
    np.testing.assert_array_equal(first.global_state, kept[0].reshape(-1))
    for k, v in kept[1].items():
        np.testing.assert_array_equal(first.labels[k], v)
    np.testing.assert_array_equal(first.info["agent_rewards"], kept[2])
    env.close()


def test_action_rows_equal_check_actions_and_raise_the_same_errors():
    env = _env(act="rpm", agents=2)
    rng = np.random.default_rng(5)
    for a in (
        rng.uniform(-1, 1, (2, 4)).astype(np.float32),
        rng.uniform(-2, 2, (2, 4)),
        np.ones((2, 4), np.int64),
        np.array([[1.0, -1.0, 0.0, 2.0], [0.5, -3.0, 1.0, -1.0]], np.float32),
    ):
        assert env._action_rows(a) == env.check_actions(a).tolist()
    for bad in (
        np.zeros((2, 3)),
        [[0.0] * 4] * 3,
        np.array([[0.0, np.nan, 0.0, 0.0], [0.0] * 4]),
        np.array([[0.0] * 4, [np.inf, 0.0, 0.0, 0.0]], np.float32),
    ):
        with pytest.raises(UserError) as fast:
            env._action_rows(bad)
        with pytest.raises(UserError) as ref:
            env.check_actions(bad)
        assert str(fast.value) == str(ref.value)
    env.close()


def test_world_state_arrays_are_made_from_the_pybullet_state():
    env = _env(act="pid", agents=3)
    env.reset(0)
    env.step(np.random.default_rng(6).uniform(-1, 1, (3, 3)))
    w = env.world
    for i, body in enumerate(w.ids):
        pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=w.cid)
        vel, ang = p.getBaseVelocity(body, physicsClientId=w.cid)
        row = [*pos, *p.getEulerFromQuaternion(quat), *vel, *ang, *quat]
        assert w.state[i].tolist() == row and w.kin_list[12 * i : 12 * i + 12] == row[:12]
        assert w.quat[i].tolist() == list(quat)
        assert w.rot[i].reshape(-1).tolist() == list(p.getMatrixFromQuaternion(quat))
    np.testing.assert_array_equal(w.pos, w.state[:, 0:3])
    np.testing.assert_array_equal(w.ang_vel, w.state[:, 9:12])
    env.close()
