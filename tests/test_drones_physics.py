"""Drone simulator physics and the cascaded PID controller."""

import numpy as np
import pybullet as p
import pytest

from ma2cl.collect.drones import control as C
from ma2cl.collect.drones import vehicle as v
from ma2cl.collect.drones.sim import BODY_TORQUE_FLAG, DroneWorld
from ma2cl.collect.registry import EnvConfig, make_env


@pytest.fixture
def world():
    w = DroneWorld(2)
    yield w
    w.close()


def test_derived_constants_match_published_values():
    assert v.HOVER_RPM == pytest.approx(14468, abs=2)
    assert v.MAX_RPM == pytest.approx(21703, abs=2)
    assert v.MAX_THRUST == pytest.approx(0.595, abs=1e-3)
    assert v.MAX_XY_TORQUE == pytest.approx(8.36e-3, rel=2e-3)
    assert v.MAX_Z_TORQUE == pytest.approx(7.48e-3, rel=2e-3)
    np.testing.assert_allclose(v.start_positions(3)[2], [8 * v.ARM, 8 * v.ARM, 0.1125])


def test_urdf_inertia_is_used_and_bullet_would_recompute_it(world):
    mass, _, inertia = p.getDynamicsInfo(world.ids[0], -1, physicsClientId=world.cid)[:3]
    assert mass == pytest.approx(v.MASS)
    np.testing.assert_allclose(inertia, [v.IXX, v.IYY, v.IZZ], rtol=1e-9)
    other = p.loadURDF(v.urdf_path(), [5, 5, 1], physicsClientId=world.cid)  # without the flag
    np.testing.assert_allclose(
        p.getDynamicsInfo(other, -1, physicsClientId=world.cid)[2], v.BULLET_CYLINDER_INERTIA, rtol=1e-6
    )


def test_torque_flag_applies_body_frame_torques(world):
    c, body = world.cid, world.ids[0]
    p.setGravity(0, 0, 0, physicsClientId=c)
    quat = p.getQuaternionFromEuler([np.pi / 2, 0, 0])  # body z now points along world -y
    p.resetBasePositionAndOrientation(body, [0, 0, 2], quat, physicsClientId=c)
    p.applyExternalTorque(body, -1, [0, 0, 1e-6], BODY_TORQUE_FLAG, physicsClientId=c)
    p.stepSimulation(physicsClientId=c)
    w = np.array(p.getBaseVelocity(body, physicsClientId=c)[1])
    body_z = np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)[:, 2]
    np.testing.assert_allclose(w, body_z * 1e-6 / v.IZZ / 240, rtol=1e-6, atol=1e-12)


def test_free_fall_follows_the_integrator(world):
    z0, dt = 5.0, 1.0 / 240
    world.place(np.array([[0.0, 0.0, z0], [1.0, 1.0, z0]]))
    for k in range(1, 10):  # 9 control steps = 0.1875 s
        world.step(np.zeros((2, 4)))
        t = k * world.substeps * dt
        analytic = z0 - v.G * t * t / 2
        err = np.abs(world.pos[:, 2] - analytic)
        assert (err <= v.G * dt * t / 2 * 1.01 + 1e-9).all(), (t, err)
        assert err.max() > 0.5 * v.G * dt * t / 2  # semi-implicit Euler lags by about g dt t / 2


def test_hover_rpm_with_zero_rpm_actions_keeps_acceleration_below_one_percent_of_g():
    env = make_env(EnvConfig("drones/flock", act="rpm", agents=2, episode_steps=10))
    env.reset(0)
    step = env.step(np.zeros((2, 4)))
    accel = step.labels["velocity"][:, 2] / (1 / 48)
    assert np.abs(accel).max() < 0.01 * v.G
    env.close()


def test_wrench_equals_sum_of_per_propeller_forces(world):
    rng = np.random.default_rng(0)
    rpm = rng.uniform(10000, 20000, (2, 4))
    wrench = world.wrench(rpm)
    for i in range(2):
        f = v.KF * rpm[i] ** 2
        torque = sum(np.cross([x, y, 0.0], [0.0, 0.0, fj]) for (x, y), fj in zip(v.PROP_XY, f))
        torque[2] += v.KM * (-(rpm[i, 0] ** 2) + rpm[i, 1] ** 2 - rpm[i, 2] ** 2 + rpm[i, 3] ** 2)
        np.testing.assert_allclose(wrench[i], [0, 0, f.sum(), *torque], rtol=1e-12, atol=1e-15)


def test_wrench_is_exact_at_equal_rpm(world):
    # equal motor speeds: exactly zero torque and exactly the per-propeller thrust sum (what the bare
    # loop's hover wrench and the environment's zero rpm actions rely on)
    for rpm in (v.HOVER_RPM, 12345.678, 21000.5):
        row = world.wrench([[rpm] * 4, [rpm] * 4])[0].tolist()
        assert row[:2] == [0.0, 0.0] and row[3:] == [0.0, 0.0, 0.0]
        assert row[2] == sum([v.KF * (rpm * rpm)] * 4, 0.0)


def test_ground_effect_wrench_equals_the_per_propeller_formula():
    # tilted drones close to the ground: each propeller gets its own extra thrust at its own height
    w = DroneWorld(2, ground_effect=True)
    try:
        quat = np.array([p.getQuaternionFromEuler([0.3, -0.2, 0.5]), p.getQuaternionFromEuler([0.1, 0.4, 0.0])])
        w.place(np.array([[0.0, 0.0, 0.06], [1.0, 1.0, 0.1]]), quat=quat)
        rpm = np.random.default_rng(5).uniform(12000, 20000, (2, 4))
        for i in range(2):
            rot = np.array(p.getMatrixFromQuaternion(quat[i])).reshape(3, 3)
            f = v.KF * rpm[i] ** 2
            h = np.maximum(w.pos[i, 2] + np.array([rot[2, :2] @ xy for xy in v.PROP_XY]), v.GND_EFF_H_CLIP)
            f = f + f * v.GND_EFF_COEFF * (v.PROP_RADIUS / (4 * h)) ** 2
            torque = sum(np.cross([x, y, 0.0], [0.0, 0.0, fj]) for (x, y), fj in zip(v.PROP_XY, f))
            torque[2] += v.KM * (-(rpm[i, 0] ** 2) + rpm[i, 1] ** 2 - rpm[i, 2] ** 2 + rpm[i, 3] ** 2)
            np.testing.assert_allclose(w.wrench(rpm)[i], [0, 0, f.sum(), *torque], rtol=1e-12, atol=1e-15)
    finally:
        w.close()


def test_rpm_step_on_plain_floats_matches_action_to_rpm():
    # the rpm-mode step computes hover + scale a on floats; action_to_rpm is the NumPy form
    env = make_env(EnvConfig("drones/flock", act="rpm", agents=3, episode_steps=10))
    env.reset(0)
    a = env.check_actions(np.random.default_rng(2).uniform(-1.5, 1.5, (3, 4)))
    scale, hover = env._rpm_scale, v.HOVER_RPM
    np.testing.assert_array_equal([[x * scale + hover for x in row] for row in a.tolist()], env.action_to_rpm(a))
    env.close()


def test_mixer_rows_turn_torque_commands_into_matching_body_torques(world):
    # a positive roll/pitch/yaw command through the mixer must give a positive body torque
    for axis in range(3):
        command = np.zeros(3)
        command[axis] = 1000.0
        pwm = 40000.0 + C.MIXER @ command
        rpm = C.PWM2RPM_SCALE * pwm + C.PWM2RPM_CONST
        torque = world.wrench(rpm[None].repeat(2, 0))[0, 3:]
        assert torque[axis] > 0 and np.abs(np.delete(torque, axis)).max() < 1e-3 * torque[axis]


def _reference_pid(state, pos, rot, rpy, vel, target, dt, scale, target_vel=None, yaw=None):
    """Per-drone loop written directly from the published controller, for comparison (yaw: [N]
    target yaws, default 0)."""
    out = []
    for i in range(pos.shape[0]):
        pe, ve = target[i] - pos[i], -vel[i] if target_vel is None else target_vel[i] - vel[i]
        state["pi"][i] = np.clip(state["pi"][i] + pe * dt, -C.POS_I_LIMIT, C.POS_I_LIMIT)
        thrust = C.POS_P * pe + C.POS_I * state["pi"][i] + C.POS_D * ve + np.array([0, 0, v.WEIGHT])
        scalar = max(0.0, thrust @ rot[i][:, 2])
        thrust_pwm = (np.sqrt(scalar / (4 * v.KF)) - C.PWM2RPM_CONST) / C.PWM2RPM_SCALE
        z = thrust / np.linalg.norm(thrust)
        y = np.cross(z, [1.0, 0.0, 0.0] if yaw is None else [np.cos(yaw[i]), np.sin(yaw[i]), 0.0])
        y /= np.linalg.norm(y)
        rot_t = np.stack([np.cross(y, z), y, z], axis=1)
        e = rot_t.T @ rot[i] - rot[i].T @ rot_t
        rot_err = np.array([e[2, 1], e[0, 2], e[1, 0]])
        last = rpy[i] if state["last"] is None else state["last"][i]
        state["ai"][i] = np.clip(state["ai"][i] - rot_err * dt, -C.ATT_I_LIMIT, C.ATT_I_LIMIT)
        torques = np.clip(
            scale * (-C.ATT_P * rot_err - C.ATT_D * (rpy[i] - last) / dt + C.ATT_I * state["ai"][i]),
            -C.TORQUE_LIMIT,
            C.TORQUE_LIMIT,
        )
        pwm = np.clip(thrust_pwm + C.MIXER @ torques, C.MIN_PWM, C.MAX_PWM)
        out.append(C.PWM2RPM_SCALE * pwm + C.PWM2RPM_CONST)
    state["last"] = rpy.copy()
    return np.array(out)


@pytest.mark.parametrize("n", [2, 5, 17])
def test_pid_equals_per_drone_reference(n):
    rng = np.random.default_rng(3)
    dt = 1 / 48
    pid = C.CascadedPID(n, dt)
    state = {"pi": np.zeros((n, 3)), "ai": np.zeros((n, 3)), "last": None}
    for _ in range(4):
        rpy = rng.uniform(-0.5, 0.5, (n, 3))
        rot = C.rpy_to_matrix(rpy)
        pos, vel = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
        target = pos + rng.uniform(-0.1, 0.1, (n, 3))
        np.testing.assert_allclose(
            pid.rpm(pos, rot, rpy, vel, target),
            _reference_pid(state, pos, rot, rpy, vel, target, dt, C.ATTITUDE_GAIN_SCALE),
            rtol=1e-12,
        )
    np.testing.assert_allclose(pid.pos_integral, state["pi"], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(pid.att_integral, state["ai"], rtol=1e-12, atol=1e-15)


def test_pid_equals_per_drone_reference_with_target_yaw_and_velocity():
    # one target yaw for all drones, and per-drone yaws with a target velocity (vel mode)
    rng = np.random.default_rng(4)
    n, dt = 3, 1 / 48
    for scalar in (True, False):
        pid = C.CascadedPID(n, dt)
        state = {"pi": np.zeros((n, 3)), "ai": np.zeros((n, 3)), "last": None}
        for _ in range(4):
            rpy = rng.uniform(-0.5, 0.5, (n, 3))
            rot = C.rpy_to_matrix(rpy)
            pos, vel = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
            target, target_vel = pos + rng.uniform(-0.1, 0.1, (n, 3)), rng.uniform(-0.3, 0.3, (n, 3))
            yaw = 0.7 if scalar else rng.uniform(-3, 3, n)
            np.testing.assert_allclose(
                pid.rpm(pos, rot, rpy, vel, target, target_vel=target_vel, target_yaw=yaw),
                _reference_pid(
                    state,
                    pos,
                    rot,
                    rpy,
                    vel,
                    target,
                    dt,
                    C.ATTITUDE_GAIN_SCALE,
                    target_vel,
                    np.full(n, yaw) if scalar else yaw,
                ),
                rtol=1e-12,
            )


def test_pid_on_the_simulator_state_list_gives_the_array_rpm():
    # the environment's call (rpm_flat on the world's 12-float rows and matrix rows) against rpm on arrays
    rng = np.random.default_rng(6)
    n = 4
    flat_pid, array_pid = C.CascadedPID(n, 1 / 48), C.CascadedPID(n, 1 / 48)
    for _ in range(5):
        rpy = rng.uniform([-0.8, -0.8, -3.1], [0.8, 0.8, 3.1], (n, 3))
        rot = C.rpy_to_matrix(rpy)
        pos, vel, ang = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
        target = pos + rng.uniform(-1.0, 1.0, (n, 3))
        kin = np.concatenate([pos, rpy, vel, ang], axis=1).reshape(-1).tolist()
        rows = flat_pid.rpm_flat(kin, 12, rot.reshape(n, 9).tolist(), target.tolist())
        np.testing.assert_array_equal(rows, array_pid.rpm(pos, rot, rpy, vel, target))


def test_rotation_helpers_agree_with_pybullet():
    rng = np.random.default_rng(0)
    rpy = rng.uniform([-1.5, -1.5, -3.1], [1.5, 1.5, 3.1], (20, 3))
    quats = np.array([p.getQuaternionFromEuler(r) for r in rpy])
    mats = np.array([np.reshape(p.getMatrixFromQuaternion(q), (3, 3)) for q in quats])
    np.testing.assert_allclose(C.rpy_to_matrix(rpy), mats, atol=1e-12)
    np.testing.assert_allclose(C.quat_to_matrix(quats), mats, atol=1e-12)
    np.testing.assert_allclose(C.matrix_to_rpy(mats), rpy, atol=1e-9)


def _fly_to(world, pid, target, seconds):
    errors = []
    for _ in range(int(seconds * 48)):
        world.step(pid.rpm(world.pos, world.rot, world.rpy, world.vel, target))
        errors.append(np.linalg.norm(world.pos - target, axis=1).max())
    return np.array(errors)


def test_controller_reaches_a_point_one_metre_up_and_stays(world):
    pid = C.CascadedPID(2, 1 / 48)
    start = world.pos.copy()
    errors = _fly_to(world, pid, start + [0, 0, 1.0], 5.0)
    first_in = int(np.argmax(errors < 0.05))
    assert errors[first_in] < 0.05 and first_in / 48 < 3.0
    assert errors[first_in:].max() < 0.05  # no overshoot out of the band
    assert errors[3 * 48 :].max() < 0.02  # settled: within 2 cm from 3 s on


def test_published_attitude_gains_oscillate_at_48hz_with_the_real_inertia(world):
    start = world.pos.copy()
    world.place(start + [0, 0, 0.5], quat=np.array([p.getQuaternionFromEuler([0.01, 0, 0])] * 2))
    _fly_to(world, C.CascadedPID(2, 1 / 48, attitude_gain_scale=1.0), start + [0, 0, 0.5], 2.0)
    assert np.abs(world.ang_vel).max() > 0.2  # an attitude limit cycle
    world.place(start + [0, 0, 0.5], quat=np.array([p.getQuaternionFromEuler([0.01, 0, 0])] * 2))
    _fly_to(world, C.CascadedPID(2, 1 / 48), start + [0, 0, 0.5], 2.0)
    assert np.abs(world.ang_vel).max() < 1e-3


def test_pid_mode_with_zero_actions_holds_position():
    env = make_env(EnvConfig("drones/leader_follower", act="pid", agents=3))
    start = env.reset(0).labels["position"].copy()
    for _ in range(env.spec.max_steps):
        step = env.step(np.zeros((3, 3)))
    assert step.truncated
    assert np.linalg.norm(step.labels["position"] - start, axis=1).max() < 0.02
    env.close()


@pytest.mark.parametrize("effect", ["ground_effect", "drag", "downwash"])
def test_aerodynamic_effects_change_the_forces_as_expected(effect):
    w = DroneWorld(2, **{effect: True})
    try:
        rpm = np.full((2, 4), v.HOVER_RPM)
        if effect == "ground_effect":
            w.place(np.array([[0, 0, 0.05], [1, 1, 2.0]]))
            f = w.wrench(rpm)[:, 2]
            assert f[0] > v.WEIGHT * 1.05 and f[1] == pytest.approx(v.WEIGHT, rel=1e-3)
        elif effect == "drag":
            w.place(np.array([[0, 0, 1.0], [1, 1, 1.0]]), vel=np.array([[1.0, 0, 0], [0, 0, 0]]))
            f = w.wrench(rpm)
            expected = -v.DRAG_COEFF[0] * (2 * np.pi / 60) * 4 * v.HOVER_RPM * 1.0
            assert f[0, 0] == pytest.approx(expected) and f[1, 0] == 0
        else:
            w.place(np.array([[0, 0, 1.0], [0.05, 0, 1.3]]))
            f = w.wrench(rpm)[:, 2]
            alpha = v.DW_COEFF_1 * (v.PROP_RADIUS / (4 * 0.3)) ** 2
            beta = v.DW_COEFF_2 * 0.3 + v.DW_COEFF_3
            expected = -alpha * np.exp(-0.5 * (0.05 / beta) ** 2)
            assert f[0] - v.WEIGHT == pytest.approx(expected, rel=1e-6) and f[1] == pytest.approx(v.WEIGHT)
    finally:
        w.close()
