"""The scripted drone policy and episode videos."""

import dataclasses

import numpy as np
import pytest

from ma2cl.collect.drones import tasks
from ma2cl.collect.drones.policy import ScriptedPolicy, desaturate
from ma2cl.collect.registry import EnvConfig, make_env
from ma2cl.core.errors import UserError


def _fly(env_id, act, noise, seed=0, agents=4, policy=True):
    env = make_env(EnvConfig(env_id, act=act, agents=agents))
    step = env.reset(seed)
    pol = ScriptedPolicy(env.spec, noise, seed)
    pol.reset(step)
    ret, positions, tilt = 0.0, [], 0.0
    for _ in range(env.spec.max_steps):
        a = pol.act(step) if policy else np.zeros((agents, env.spec.act_size), np.float32)
        assert a.shape == (agents, env.spec.act_size) and a.dtype == np.float32 and np.abs(a).max() <= 1
        step = env.step(a)
        ret += step.reward
        positions.append(step.labels["position"])
        tilt = max(tilt, float(np.abs(step.labels["attitude"][:, :2]).max()))
    env.close()
    return ret, np.stack(positions), tilt


@pytest.mark.parametrize("act", ["pid", "rpm"])
def test_clean_formation_flight_solves_flock(act):
    ret, pos, tilt = _fly("drones/flock", act, noise=0.0)
    final = pos[-1]
    assert np.linalg.norm(final[0] - tasks.TARGET["flock"]) < 0.05
    assert np.abs(np.diff(final[:, 1])).max() < 0.05 and np.abs(np.diff(final[:, 2])).max() < 0.05
    assert tilt < 0.3
    zero_ret, _, _ = _fly("drones/flock", act, noise=0.0, policy=False)
    assert ret > zero_ret + 50


def test_leader_follower_keeps_the_ring_around_the_leader():
    _, pos, _ = _fly("drones/leader_follower", "pid", noise=0.0)
    final = pos[-1]
    assert np.linalg.norm(final[0] - tasks.TARGET["leader_follower"]) < 0.05
    dist = np.linalg.norm(final[1:] - final[0], axis=1)
    assert (dist > 0.15).all() and (dist < 0.45).all()
    assert np.abs(final[1:, 2] - final[0, 2]).max() < 0.05


@pytest.mark.parametrize("act", ["rpm", "vel"])
def test_noisy_policy_is_seeded_diverse_and_stays_airborne(act):
    ret_a, pos_a, tilt = _fly("drones/leader_follower", act, noise=0.3, seed=1, agents=3)
    _, pos_b, _ = _fly("drones/leader_follower", act, noise=0.3, seed=1, agents=3)
    _, pos_c, _ = _fly("drones/leader_follower", act, noise=0.3, seed=2, agents=3)
    np.testing.assert_array_equal(pos_a, pos_b)
    assert np.abs(pos_a - pos_c).max() > 0.05
    assert tilt < 0.6 and pos_a[60:, :, 2].min() > 0.15


def test_desaturate_keeps_motor_differences_and_gives_up_collective():
    a = np.array([[1.5, 1.2, 1.8, 1.1], [-0.3, 0.1, 0.0, 0.2], [3.0, -3.0, 0.0, 0.0]])
    out = desaturate(a)
    assert np.abs(out).max() <= 1 + 1e-12
    np.testing.assert_allclose(np.diff(out[0]), np.diff(a[0]))  # span 0.7 fits: only shifted
    np.testing.assert_allclose(out[1], a[1])  # already inside: unchanged
    np.testing.assert_allclose(out[2], [1, -1, 0, 0])  # span too wide: scaled


def test_policy_rejects_other_environments_and_bad_noise():
    spec = make_env(EnvConfig("drones/flock", agents=2)).spec
    with pytest.raises(UserError, match="not a drones task"):
        ScriptedPolicy(dataclasses.replace(spec, env_id="mamujoco/Ant-2x4"), 0.1, 0)
    with pytest.raises(UserError, match="noise -1"):
        ScriptedPolicy(spec, -1.0, 0)


def test_record_episode_writes_a_gif_with_chase_and_onboard_views(tmp_path):
    import imageio.v2 as imageio

    from ma2cl.collect.drones.video import record_episode

    path = tmp_path / "ep.gif"
    n = record_episode(EnvConfig("drones/flock", agents=2), path, seed=0, every=2, max_steps=4)
    frames = imageio.mimread(path)
    assert n == len(frames) == 3
    h, w = frames[0].shape[:2]
    assert w == 2 * 64 * 3 and h > 48 * 3
    with pytest.raises(UserError, match="gif or .mp4"):
        record_episode(EnvConfig("drones/flock", agents=2), tmp_path / "ep.avi")
