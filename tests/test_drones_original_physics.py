"""The original simulator's base physics (``--physics-model original``) next to ours, and the scene's landmarks."""

import numpy as np
import pybullet as p
import pytest

from ma2cl.collect.drones import control as C
from ma2cl.collect.drones import vehicle as v
from ma2cl.collect.drones.options import DronesOptions
from ma2cl.collect.drones.sim import BODY_TORQUE_FLAG, LANDMARKS, DroneWorld, _wrench_calls
from ma2cl.collect.registry import make_env
from ma2cl.core.errors import UserError


@pytest.fixture
def original():
    w = DroneWorld(2, physics_model="original")
    yield w
    w.close()


def _step_with_base_wrench(world: DroneWorld, rpm: np.ndarray) -> None:
    """One control step of the same bodies with our model's net wrench at the base."""
    c = world.cid
    for _ in range(world.substeps):
        for body, force, torque in _wrench_calls(world.ids, rpm.tolist()):
            p.applyExternalForce(body, -1, force, [0.0, 0.0, 0.0], p.LINK_FRAME, physicsClientId=c)
            p.applyExternalTorque(body, -1, torque, BODY_TORQUE_FLAG, physicsClientId=c)
        p.stepSimulation(physicsClientId=c)
    world.read_state()


def test_original_model_has_bullets_cylinder_inertia(original):
    mass, _, inertia = p.getDynamicsInfo(original.ids[0], -1, physicsClientId=original.cid)[:3]
    assert mass == pytest.approx(v.MASS)
    np.testing.assert_allclose(inertia, (3.788324848467e-05, 3.788324848467e-05, 7.144199714232e-05), rtol=1e-12)


def test_urdf_has_the_propeller_and_centre_of_mass_links_the_original_model_pushes(original):
    c, body = original.cid, original.ids[0]
    joints = range(p.getNumJoints(body, physicsClientId=c))
    names = [p.getJointInfo(body, j, physicsClientId=c)[12].decode() for j in joints]
    assert [names[j] for j in v.PROP_LINKS] == [f"prop{j}_link" for j in range(4)]
    assert names[v.COM_LINK] == "center_of_mass_link"
    # a LINK_FRAME force at [0, 0, 0] acts at the link's inertial origin: the propeller, the centre of mass
    for j, xy in zip(v.PROP_LINKS, v.PROP_XY):
        np.testing.assert_array_equal(p.getDynamicsInfo(body, j, physicsClientId=c)[3], [xy[0], xy[1], 0.0])
    assert p.getDynamicsInfo(body, v.COM_LINK, physicsClientId=c)[3] == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("model", ["ours", "original"])
def test_damping_is_bullets_default_in_the_original_only(model):
    # no gravity, no thrust: drone 0 moves along x, drone 1 spins about z; Bullet's damping takes
    # dv/dt = -(d + d |v|) v per physics step (the same for the angular velocity), d = 0.04
    w = DroneWorld(2, physics_model=model)
    try:
        p.setGravity(0, 0, 0, physicsClientId=w.cid)
        w.place(
            np.array([[0.0, 0.0, 1.0], [1.0, 1.0, 1.0]]),
            vel=np.array([[2.0, 0, 0], [0, 0, 0]]),
            ang_vel=np.array([[0, 0, 0], [0, 0, 3.0]]),
        )
        w.step(np.zeros((2, 4)))
        lin, ang = 2.0, 3.0
        if model == "original":
            for _ in range(w.substeps):
                lin, ang = lin * (1 - (0.04 + 0.04 * lin) / 240), ang * (1 - (0.04 + 0.04 * ang) / 240)
        assert w.vel[0, 0] == pytest.approx(lin, rel=1e-9, abs=0) and w.ang_vel[1, 2] == pytest.approx(ang, rel=1e-9)
        assert (w.vel[0, 0] < 2.0) == (model == "original")
    finally:
        w.close()


@pytest.mark.parametrize("model", ["ours", "original"])
def test_equal_rpm_keep_a_level_drone_level_and_a_tilted_one_tilted(model):
    w = DroneWorld(2, physics_model=model)
    try:
        tilt = p.getQuaternionFromEuler([0.2, -0.1, 0.3])
        w.place(np.array([[0.0, 0.0, 1.0], [1.0, 1.0, 1.0]]), quat=np.array([[0, 0, 0, 1.0], tilt]))
        for _ in range(48):
            w.step(np.full((2, 4), v.HOVER_RPM))
        assert np.abs(w.rpy[0]).max() < 1e-12 and np.abs(w.ang_vel).max() < 1e-12
        np.testing.assert_allclose(w.rpy[1], [0.2, -0.1, 0.3], atol=1e-12)
        assert np.abs(w.pos[0] - [0, 0, 1.0]).max() < 1e-9  # hover thrust = weight in both models
    finally:
        w.close()


def test_link_forces_lag_the_body_by_one_physics_step(original):
    # PyBullet turns a link's LINK_FRAME force with the link transform of the previous physics step.
    # Without rotation that is the current one: from a tilted start at rest with equal rpm the
    # per-link forces move the drone as the net wrench at the base does. From level rest with a
    # roll/pitch torque the thrust tilts one step late: after the first control step the lateral
    # velocity is half the base wrench's, the vertical and angular velocities are the same.
    other = DroneWorld(2, physics_model="original")
    try:
        start = np.array([[0.0, 0.0, 1.0], [1.0, 1.0, 1.0]])
        tilt = np.array([p.getQuaternionFromEuler([0.2, -0.1, 0.3])] * 2)
        for quat, rpm in (
            (tilt, np.full((2, 4), v.HOVER_RPM)),
            (None, v.HOVER_RPM * (1 + 0.05 * np.array([[1, 0.5, -1, -0.2], [0.3, 1, -0.4, -1]]))),
        ):
            original.place(start, quat)
            other.place(start, quat)
            original.step(rpm)
            _step_with_base_wrench(other, rpm)
            ratio = original.vel[:, :2] / other.vel[:, :2]
            np.testing.assert_allclose(ratio, 1.0 if quat is not None else 0.5, rtol=1e-3)
            np.testing.assert_allclose(original.vel[:, 2], other.vel[:, 2], rtol=1e-3)
            np.testing.assert_allclose(original.ang_vel, other.ang_vel, rtol=1e-3)
    finally:
        other.close()


def test_effects_add_their_wrench_to_the_original_models_link_forces():
    # drag on a drone moving along x at hover rpm: the same velocity change as without the effect
    # plus the drag force of our model (wrench) over the control period, to first order
    worlds = [DroneWorld(2, physics_model="original", drag=drag) for drag in (False, True)]
    try:
        rpm = np.full((2, 4), v.HOVER_RPM)
        for w in worlds:
            w.place(np.array([[0.0, 0.0, 1.0], [1.0, 1.0, 1.0]]), vel=np.array([[1.0, 0, 0], [0, 0, 0]]))
        drag_x = worlds[1].wrench(rpm)[0, 0]
        assert drag_x < 0
        for w in worlds:
            w.step(rpm)
        dv = worlds[1].vel[0, 0] - worlds[0].vel[0, 0]
        assert dv == pytest.approx(drag_x / v.MASS * worlds[1].substeps / 240, rel=1e-2)
        assert worlds[1].vel[1].tolist() == worlds[0].vel[1].tolist()  # at rest: no drag
    finally:
        for w in worlds:
            w.close()


def test_published_attitude_gains_are_stable_at_48hz_with_the_original_inertia(original):
    start = original.pos.copy() + [0, 0, 0.5]
    original.place(start, quat=np.array([p.getQuaternionFromEuler([0.01, 0, 0])] * 2))
    pid = C.CascadedPID(2, 1 / 48, attitude_gain_scale=1.0)
    for _ in range(96):
        original.step(pid.rpm(original.pos, original.rot, original.rpy, original.vel, start))
    assert np.abs(original.ang_vel).max() < 1e-3 and np.abs(original.pos - start).max() < 0.01


def test_environment_option_selects_the_physics_model_and_the_published_gains():
    for model, inertia in (("ours", (v.IXX, v.IYY, v.IZZ)), ("original", v.BULLET_CYLINDER_INERTIA)):
        env = make_env("drones/flock", act="pid", agents=2, physics_model=model)
        try:
            w = env.world
            np.testing.assert_allclose(p.getDynamicsInfo(w.ids[0], -1, physicsClientId=w.cid)[2], inertia, rtol=1e-9)
            start = env.reset(0).labels["position"].copy()
            for _ in range(48):
                step = env.step(np.zeros((2, 3)))
            assert np.abs(step.labels["position"] - start).max() < 1e-9
            assert env.pid._gains[4][0] == pytest.approx(
                C.ATT_P[0] * (1.0 if model == "original" else C.ATTITUDE_GAIN_SCALE[0])
            )
        finally:
            env.close()
    with pytest.raises(UserError, match="--physics-model"):
        make_env("drones/flock", physics_model="exact")


def test_landmarks_rest_on_the_ground_with_their_base_frame_at_the_intended_position():
    w = DroneWorld(2)
    try:
        for body, (filename, xy) in zip(w.landmarks, LANDMARKS):
            assert p.getAABB(body, -1, physicsClientId=w.cid)[0][2] == pytest.approx(0.0, abs=1e-9), filename
            com, orn = p.getBasePositionAndOrientation(body, physicsClientId=w.cid)
            inertial = p.getDynamicsInfo(body, -1, physicsClientId=w.cid)[3:5]
            base = p.multiplyTransforms(com, orn, *p.invertTransform(*inertial))[0]
            np.testing.assert_allclose(base[:2], xy, atol=1e-9, err_msg=filename)
    finally:
        w.close()


def test_bare_loop_steps_the_original_model_with_the_worlds_calls():
    # the benchmark's bare loop applies the same per-link calls as the world's step: the same rpm give
    # the same states to the bit (the loop's own rpm are the hover's; here a tilting set)
    from ma2cl.bench.env import DronesBareLoop
    from ma2cl.collect.drones.sim import _link_calls

    loop = DronesBareLoop(DronesOptions("drones/flock", act="rpm", agents=2, physics_model="original"))
    world = DroneWorld(2, physics_model="original")
    try:
        rpm = (v.HOVER_RPM * (1 + 0.05 * np.array([[1, 0.5, -1, -0.2], [0.3, 1, -0.4, -1]]))).tolist()
        loop.link_calls = _link_calls(loop.world.ids, rpm)
        loop.run(10)
        loop.world.read_state()
        for _ in range(10):
            world.step(rpm)
        assert loop.world.kin_list == world.kin_list and np.abs(world.rpy).max() > 0.01
    finally:
        loop.close()
        world.close()
