"""The PyBullet world of N quadcopters: bodies, propeller forces, optional aerodynamic effects,
stepping, state read-out and cameras. No task logic lives here (see ``env.py``).

Two physics models (``physics_model``, PHYSICS_MODELS):

- ``ours`` (default): the URDF inertia (``URDF_USE_INERTIA_FROM_FILE``), no numerical damping, and
  every physics step each drone gets its total propeller thrust along body z at its centre of mass
  and the resulting body torque (per-propeller thrusts at the propeller positions plus the motors'
  yaw reaction torque), i.e. exactly the net wrench of four per-propeller forces, in two PyBullet
  calls instead of five, in the body frame of the current step.
- ``original``: the original simulator's base physics: the inertia Bullet computes from the collision
  cylinder (the URDF loaded without the flag), Bullet's default damping (linear and angular 0.04),
  and every physics step the thrust kf rpm_j^2 of each propeller on its own link and the yaw torque
  on the centre-of-mass link, in LINK_FRAME, five calls per drone. PyBullet rotates a link's
  LINK_FRAME force with that link's transform from the previous step, so the thrust direction lags
  the body by one physics step (from rest with a torque, the first control step's lateral velocity
  is half the base wrench's).

The optional aerodynamic effects are the same in both: their wrench goes to the base in the current
body frame. External forces are cleared by Bullet after every step.
"""

from __future__ import annotations

import numpy as np
import pybullet as p
import pybullet_data

from ma2cl.collect.drones import vehicle as v
from ma2cl.collect.drones.control import quat_to_matrix

IMAGE_H, IMAGE_W = 48, 64
CAMERA_FOV = 60.0
CAMERA_FAR = 1000.0
DEPTH_MAX = 5.0
"""Depth channel: 255 * min(depth, DEPTH_MAX) / DEPTH_MAX, depth in metres along the view axis."""

LANDMARKS = (
    ("block.urdf", (1.0, 0.0)),
    ("cube_small.urdf", (0.0, 1.0)),
    ("duck_vhacd.urdf", (-1.0, 0.0)),
    ("teddy_vhacd.urdf", (0.0, -1.0)),
)
"""pybullet_data objects around the origin: fixed, URDF base frame at (x, y), lowest point on the ground."""

DRONE_COLOURS = (
    (0.9, 0.2, 0.2, 1),
    (0.2, 0.5, 0.9, 1),
    (0.2, 0.8, 0.3, 1),
    (0.95, 0.75, 0.1, 1),
    (0.7, 0.3, 0.8, 1),
    (0.1, 0.8, 0.8, 1),
    (0.95, 0.5, 0.1, 1),
    (0.5, 0.5, 0.5, 1),
)

PHYSICS_MODELS = ("ours", "original")
"""Base physics models (see the module docstring); ``ours`` is the default."""

# The flag under which applyExternalTorque on a base takes the torque in the body frame (some
# Bullet versions swapped the two frames); tests/test_drones_physics.py checks it.
BODY_TORQUE_FLAG = p.LINK_FRAME

# The net body wrench of thrusts f_j along body z at the four propellers (x_j, y_j, 0) of the X
# layout: force (0, 0, sum f_j), torque (sum y_j f_j, -sum x_j f_j, 0); with f_j = KF rpm_j^2 the
# motors add the yaw reaction torque KM sum(YAW_SIGN_j rpm_j^2). Every component is one magnitude
# times a signed sum over the propellers, computed so from pair sums (see _wrench_calls).
WRENCH_SIGNS = ((1, 1, 1, 1), (1, 1, -1, -1), (-1, 1, 1, -1), (-1, 1, -1, 1))
"""Signs of propellers 0-3 in force z and torque x, y, z (motor order and spin directions of the
cf2x); force x and y are zero."""
_ARM_Y, _ARM_X = float(abs(v.PROP_XY[0, 1])), float(abs(v.PROP_XY[0, 0]))
THRUST_WRENCH_SCALES = (1.0, _ARM_Y, _ARM_X, 0.0)
"""Magnitudes of force z and torque x, y, z per newton of thrust at a propeller (no yaw torque)."""
RPM_WRENCH_SCALES = (v.KF, v.KF * _ARM_Y, v.KF * _ARM_X, v.KM)
"""Magnitudes of force z and torque x, y, z per rpm^2 of a motor (thrust plus yaw reaction)."""
assert np.array_equal(np.sign(v.PROP_XY[:, 1]), WRENCH_SIGNS[1]) and np.array_equal(
    -np.sign(v.PROP_XY[:, 0]), WRENCH_SIGNS[2]
)
assert np.array_equal(v.YAW_SIGN, WRENCH_SIGNS[3]) and np.array_equal(np.abs(v.PROP_XY), np.full((4, 2), _ARM_X))


class DroneWorld:
    """N cf2x drones over a ground plane with four landmarks, in its own DIRECT client.
    ``physics_model``: ``ours`` or ``original`` (PHYSICS_MODELS, see the module docstring)."""

    _kin: np.ndarray | None
    _state: np.ndarray | None
    _rot: np.ndarray | None
    _quat: np.ndarray | None

    def __init__(
        self,
        n_drones: int,
        physics_hz: int = 240,
        control_hz: int = 48,
        ground_effect: bool = False,
        drag: bool = False,
        downwash: bool = False,
        physics_model: str = "ours",
    ):
        if physics_model not in PHYSICS_MODELS:
            raise ValueError(f"physics_model {physics_model!r}: expected one of {', '.join(PHYSICS_MODELS)}")
        self.n = n_drones
        self.physics_model = physics_model
        self.original = physics_model == "original"
        """Per-link forces, cylinder inertia and Bullet's damping (the original simulator's physics)."""
        self.physics_hz, self.control_hz = physics_hz, control_hz
        self.substeps = physics_hz // control_hz
        self.ground_effect, self.drag, self.downwash = ground_effect, drag, downwash
        self.effects = ground_effect or drag or downwash
        self.keep_rot = True
        """Read rotation matrices with every state (set False when only a few steps need them)."""
        self.cid = p.connect(p.DIRECT)
        c = self.cid
        p.setPhysicsEngineParameter(deterministicOverlappingPairs=1, physicsClientId=c)
        p.setGravity(0, 0, -v.G, physicsClientId=c)
        p.setTimeStep(1.0 / physics_hz, physicsClientId=c)
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        self.plane = p.loadURDF("plane.urdf", physicsClientId=c)
        self.landmarks = [self._load_landmark(f, xy) for f, xy in LANDMARKS]
        urdf = v.urdf_path()
        # the original: no flag, so Bullet computes the inertia from the collision cylinder
        flags = 0 if self.original else p.URDF_USE_INERTIA_FROM_FILE
        self.ids = []
        for i, pos in enumerate(v.start_positions(n_drones)):
            body = p.loadURDF(urdf, pos.tolist(), [0, 0, 0, 1], flags=flags, physicsClientId=c)
            p.changeVisualShape(body, -1, rgbaColor=DRONE_COLOURS[i % len(DRONE_COLOURS)], physicsClientId=c)
            if not self.original:
                # no numerical damping (Bullet's default 0.04): air drag is the optional `drag` effect
                p.changeDynamics(body, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=c)
            # a flying drone is never put to sleep: Bullet deactivates bodies that stay (near) still for
            # 2 s, which at an exact hover made stepping ~30% cheaper and benchmarks depend on it
            p.changeDynamics(body, -1, activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING, physicsClientId=c)
            self.ids.append(body)
        self._zero = [0.0, 0.0, 0.0]
        self._projection = p.computeProjectionMatrixFOV(CAMERA_FOV, IMAGE_W / IMAGE_H, v.ARM, CAMERA_FAR)
        self.read_state()

    def _load_landmark(self, filename: str, xy: tuple[float, float]) -> int:
        """Load a fixed landmark with its URDF base frame at (x, y) and its lowest point on the ground.
        ``loadURDF`` places the base frame, but PyBullet's base pose (get/reset) is the centre-of-mass
        frame, which some objects offset from the base frame (the duck by 2 cm, the teddy by
        (7, 5, 3) cm): the body is lifted by moving that frame straight up."""
        c = self.cid
        body = p.loadURDF(filename, [xy[0], xy[1], 0.0], useFixedBase=True, physicsClientId=c)
        com, orn = p.getBasePositionAndOrientation(body, physicsClientId=c)
        lowest = p.getAABB(body, -1, physicsClientId=c)[0][2]
        p.resetBasePositionAndOrientation(body, [com[0], com[1], com[2] - lowest], orn, physicsClientId=c)
        return body

    # state ---------------------------------------------------------------------------------
    def place(
        self,
        pos: np.ndarray,
        quat: np.ndarray | None = None,
        vel: np.ndarray | None = None,
        ang_vel: np.ndarray | None = None,
    ) -> None:
        """Set the drones' state: pos [N, 3]; quat [N, 4] (x, y, z, w; default level); vel and
        ang_vel [N, 3] in the world frame (default at rest)."""
        c = self.cid
        for i, body in enumerate(self.ids):
            q = [0.0, 0.0, 0.0, 1.0] if quat is None else quat[i].tolist()
            lin = self._zero if vel is None else vel[i].tolist()
            ang = self._zero if ang_vel is None else ang_vel[i].tolist()
            p.resetBasePositionAndOrientation(body, pos[i].tolist(), q, physicsClientId=c)
            p.resetBaseVelocity(body, lin, ang, physicsClientId=c)
        self.read_state()

    def read_state(self) -> None:
        """Refresh the drones' state from PyBullet: ``state`` [N, 16] = pos, rpy, vel, ang_vel (world
        frame), quat (x, y, z, w), with the views pos, rpy, vel, ang_vel [N, 3], quat [N, 4]; ``rot``
        [N, 3, 3] (body-to-world) comes from PyBullet too when ``keep_rot`` is set, else it is
        computed when first used.

        Two PyBullet getters per drone (what any loop needs) and the Euler angles (and matrix) from
        PyBullet's own conversions, kept as plain lists: ``kin_list`` (pos, rpy, vel, ang_vel: 12
        floats per drone, flat), ``quat_list`` (4 per drone, flat) and ``rot_rows`` (per drone the 9
        matrix entries, row-major, with ``keep_rot``). The arrays are made from them when first used
        (one ``np.array`` each): the environment's plain-float paths need none of them."""
        c, keep_rot = self.cid, self.keep_rot
        get_pose, get_vel, euler, matrix = (
            p.getBasePositionAndOrientation,
            p.getBaseVelocity,
            p.getEulerFromQuaternion,
            p.getMatrixFromQuaternion,
        )
        kin, quats, rots = [], [], []
        for b in self.ids:
            pos, quat = get_pose(b, physicsClientId=c)
            vel, ang = get_vel(b, physicsClientId=c)
            kin += pos + euler(quat) + vel + ang  # (one tuple, one extend)
            quats += quat
            if keep_rot:
                rots.append(matrix(quat))
        self.kin_list, self.quat_list, self.rot_rows = kin, quats, (rots if keep_rot else None)
        self._kin = self._state = self._rot = self._quat = None

    @property
    def kin(self) -> np.ndarray:
        """[N, 12] float64: pos, rpy, vel, ang_vel per drone (made from ``kin_list`` when first used)."""
        if self._kin is None:
            self._kin = np.array(self.kin_list).reshape(self.n, 12)
        return self._kin

    @property
    def state(self) -> np.ndarray:
        """[N, 16] float64: pos, rpy, vel, ang_vel, quat per drone (a new array per state)."""
        if self._state is None:
            self._state = np.concatenate([self.kin, self.quat], axis=1)
        return self._state

    @property
    def pos(self) -> np.ndarray:
        """[N, 3] world positions (a view of ``kin``)."""
        return self.kin[:, 0:3]

    @property
    def rpy(self) -> np.ndarray:
        """[N, 3] roll, pitch, yaw (a view of ``kin``)."""
        return self.kin[:, 3:6]

    @property
    def vel(self) -> np.ndarray:
        """[N, 3] world linear velocities (a view of ``kin``)."""
        return self.kin[:, 6:9]

    @property
    def ang_vel(self) -> np.ndarray:
        """[N, 3] world angular velocities (a view of ``kin``)."""
        return self.kin[:, 9:12]

    @property
    def quat(self) -> np.ndarray:
        """[N, 4] orientations (x, y, z, w)."""
        if self._quat is None:
            self._quat = np.array(self.quat_list).reshape(self.n, 4)
        return self._quat

    @property
    def rot(self) -> np.ndarray:
        """[N, 3, 3] body-to-world rotation matrices (columns: body axes in the world frame)."""
        if self._rot is None:
            self._rot = (
                quat_to_matrix(self.quat) if self.rot_rows is None else np.array(self.rot_rows).reshape(self.n, 3, 3)
            )
        return self._rot

    # forces and stepping ----------------------------------------------------------------------
    def wrench(self, rpm: np.ndarray | list[list[float]]) -> np.ndarray:
        """[N, 6] body-frame force (3) and torque (3) on each drone, from rpm [N, 4] (or N lists of 4)
        and the state: the base model's net wrench (as ``ours`` applies it; the ``original`` model
        applies the same forces and torque on the propeller and centre-of-mass links), plus the
        switched-on effects."""
        rows = rpm if isinstance(rpm, list) else rpm.tolist()
        out = np.array([force + torque for _, force, torque in _wrench_calls(range(self.n), rows)])
        if not self.effects:
            return out
        self._add_effects(out, np.asarray(rpm, dtype=np.float64))
        return out

    def _add_effects(self, out: np.ndarray, rpm: np.ndarray) -> None:
        """Add the switched-on effects' body-frame wrench [N, 6] to ``out``, from rpm [N, 4] and the state."""
        sq = rpm * rpm
        if self.ground_effect:  # extra thrust at each propeller, no extra yaw torque
            prop_z = self.pos[:, 2:3] + self.rot[:, 2, :2] @ v.PROP_XY.T  # [N, 4] propeller heights
            h = np.maximum(prop_z, v.GND_EFF_H_CLIP)
            level = (np.abs(self.rpy[:, 0]) < np.pi / 2) & (np.abs(self.rpy[:, 1]) < np.pi / 2)
            boost = (v.KF * v.GND_EFF_COEFF) * sq * np.square(v.PROP_RADIUS / (4 * h)) * level[:, None]
            out += [
                force + torque
                for _, force, torque in _wrench_calls(range(self.n), boost.tolist(), THRUST_WRENCH_SCALES, square=False)
            ]
        if self.drag:
            spin = (2 * np.pi / 60) * rpm.sum(axis=1, keepdims=True)
            body_vel = np.einsum("nji,nj->ni", self.rot, self.vel)
            out[:, :3] -= v.DRAG_COEFF * spin * body_vel
        if self.downwash:
            world = np.zeros((self.n, 3))
            world[:, 2] = self._downwash()
            out[:, :3] += np.einsum("nji,nj->ni", self.rot, world)

    def _downwash(self) -> np.ndarray:
        """[N] vertical (world) force on each drone from the drones above it."""
        dz = self.pos[None, :, 2] - self.pos[:, None, 2]  # [i, j]: height of j above i
        dxy = np.linalg.norm(self.pos[None, :, :2] - self.pos[:, None, :2], axis=2)
        above = (dz > 0) & (dxy < v.DOWNWASH_MAX_XY)
        dz_safe = np.where(above, dz, 1.0)
        alpha = v.DW_COEFF_1 * np.square(v.PROP_RADIUS / (4 * dz_safe))
        beta = v.DW_COEFF_2 * dz_safe + v.DW_COEFF_3
        beta = np.where(np.abs(beta) < 1e-6, 1e-6, beta)
        return -(above * alpha * np.exp(-0.5 * np.square(dxy / beta))).sum(axis=1)

    def step(self, rpm: np.ndarray | list[list[float]]) -> None:
        """One control period: ``substeps`` physics steps at constant rpm ([N, 4], or N lists of 4
        floats), then read state."""
        if self.original:
            self._step_original(rpm if isinstance(rpm, list) else rpm.tolist())
            return
        c, zero, frame = self.cid, self._zero, p.LINK_FRAME
        apply_force, apply_torque, step_simulation = p.applyExternalForce, p.applyExternalTorque, p.stepSimulation
        if not self.effects:  # one wrench for all substeps; the same loop as the bare benchmark loop
            calls = _wrench_calls(self.ids, rpm if isinstance(rpm, list) else rpm.tolist())
            for _ in range(self.substeps):
                for body, force, torque in calls:
                    apply_force(body, -1, force, zero, frame, physicsClientId=c)
                    apply_torque(body, -1, torque, BODY_TORQUE_FLAG, physicsClientId=c)
                step_simulation(physicsClientId=c)
            self.read_state()
            return
        if isinstance(rpm, list):
            rpm = np.array(rpm)
        for _ in range(self.substeps):  # effects depend on the state: wrench and state every substep
            calls = [(body, w[:3], w[3:]) for body, w in zip(self.ids, self.wrench(rpm).tolist())]
            for body, force, torque in calls:
                apply_force(body, -1, force, zero, frame, physicsClientId=c)
                apply_torque(body, -1, torque, BODY_TORQUE_FLAG, physicsClientId=c)
            step_simulation(physicsClientId=c)
            self.read_state()

    def _step_original(self, rpm: list[list[float]]) -> None:
        """``step`` of the original model: every physics step each propeller's thrust on its link and
        the yaw torque on the centre-of-mass link (LINK_FRAME), plus the effects' wrench at the base."""
        c, zero, frame = self.cid, self._zero, p.LINK_FRAME
        apply_force, apply_torque, step_simulation = p.applyExternalForce, p.applyExternalTorque, p.stepSimulation
        (l0, l1, l2, l3), com = v.PROP_LINKS, v.COM_LINK
        calls = _link_calls(self.ids, rpm)
        for _ in range(self.substeps):
            for body, f0, f1, f2, f3, torque in calls:
                apply_force(body, l0, f0, zero, frame, physicsClientId=c)
                apply_force(body, l1, f1, zero, frame, physicsClientId=c)
                apply_force(body, l2, f2, zero, frame, physicsClientId=c)
                apply_force(body, l3, f3, zero, frame, physicsClientId=c)
                apply_torque(body, com, torque, frame, physicsClientId=c)
            if self.effects:  # they depend on the state: computed and the state read every substep
                extra = np.zeros((self.n, 6))
                self._add_effects(extra, np.array(rpm))
                for body, w in zip(self.ids, extra.tolist()):
                    apply_force(body, -1, w[:3], zero, frame, physicsClientId=c)
                    apply_torque(body, -1, w[3:], BODY_TORQUE_FLAG, physicsClientId=c)
            step_simulation(physicsClientId=c)
            if self.effects:
                self.read_state()
        if not self.effects:
            self.read_state()

    # cameras -------------------------------------------------------------------------------------
    def onboard_images(self, out: np.ndarray, fourth: str = "depth") -> None:
        """Render each drone's camera into out: [N, 48, 64, 4] uint8 (RGB + depth or alpha).

        Camera at the centre + (0, 0, L), looking along the body x axis, world up, FOV 60 degrees
        (vertical), aspect 64/48, near L, far 1000 m; TinyRenderer, no shadows.
        """
        c = self.cid
        eyes = self.pos + np.array([0.0, 0.0, v.ARM])
        targets = self.pos + 1000.0 * self.rot[:, :, 0]
        for i in range(self.n):
            view = p.computeViewMatrix(eyes[i].tolist(), targets[i].tolist(), [0, 0, 1], physicsClientId=c)
            _, _, rgba, depth, _ = p.getCameraImage(
                IMAGE_W,
                IMAGE_H,
                view,
                self._projection,
                shadow=0,
                renderer=p.ER_TINY_RENDERER,
                flags=p.ER_NO_SEGMENTATION_MASK,
                physicsClientId=c,
            )
            rgba = np.asarray(rgba, dtype=np.uint8).reshape(IMAGE_H, IMAGE_W, 4)
            out[i, :, :, :3] = rgba[:, :, :3]
            if fourth == "depth":
                out[i, :, :, 3] = depth_to_uint8(np.asarray(depth, dtype=np.float64).reshape(IMAGE_H, IMAGE_W))
            else:
                out[i, :, :, 3] = rgba[:, :, 3]

    def chase_image(self, height: int = 240, width: int = 320) -> np.ndarray:
        """[H, W, 3] uint8: a view from behind and above the team, framing all drones."""
        c = self.cid
        centre = self.pos.mean(axis=0)
        spread = float(np.linalg.norm(self.pos - centre, axis=1).max())
        view = p.computeViewMatrixFromYawPitchRoll(
            centre.tolist(), 0.6 + 2.0 * spread, -60.0, -25.0, 0.0, 2, physicsClientId=c
        )
        proj = p.computeProjectionMatrixFOV(60.0, width / height, 0.01, 100.0)
        _, _, rgba, _, _ = p.getCameraImage(
            width,
            height,
            view,
            proj,
            shadow=0,
            renderer=p.ER_TINY_RENDERER,
            flags=p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=c,
        )
        return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3].copy()

    def close(self) -> None:
        if self.cid is not None and p.isConnected(self.cid):
            p.disconnect(self.cid)
        self.cid = None


def _wrench_calls(
    bodies,
    values: list[list[float]],
    scales: tuple[float, float, float, float] = RPM_WRENCH_SCALES,
    square: bool = True,
) -> list[tuple[int, list[float], list[float]]]:
    """The net body wrench per drone as (body, force, torque) lists (what DroneWorld.step passes to
    PyBullet), from per-propeller values: N rows of 4 rpm (``square``: the values are squared, and
    the default scales give thrust and yaw reaction torque) or of 4 thrusts (THRUST_WRENCH_SCALES,
    ``square=False``). Each component is its magnitude times a signed sum (WRENCH_SIGNS) from three
    pair sums: exactly zero torque at equal values, and at equal rpm the thrust exactly KF times
    the sum of the four squared rpm."""
    fz, cx, cy, cz = scales
    calls = []
    for body, (r0, r1, r2, r3) in zip(bodies, values):
        s0, s1, s2, s3 = (r0 * r0, r1 * r1, r2 * r2, r3 * r3) if square else (r0, r1, r2, r3)
        p01, p23 = s0 + s1, s2 + s3
        calls.append(
            (
                body,
                [0.0, 0.0, fz * (p01 + p23)],
                [cx * (p01 - p23), cy * ((s1 + s2) - (s0 + s3)), cz * ((s1 + s3) - (s0 + s2))],
            )
        )
    return calls


def _link_calls(
    bodies, rpm: list[list[float]]
) -> list[tuple[int, list[float], list[float], list[float], list[float], list[float]]]:
    """The original model's per-link calls per drone: (body, the thrusts [0, 0, KF rpm_j^2] of
    propellers 0-3, the yaw torque [0, 0, -t0 + t1 - t2 + t3] with t_j = KM rpm_j^2), in the order
    and with the operations of the original simulator."""
    kf, km = v.KF, v.KM
    calls = []
    for body, (r0, r1, r2, r3) in zip(bodies, rpm):
        s0, s1, s2, s3 = r0 * r0, r1 * r1, r2 * r2, r3 * r3
        calls.append(
            (
                body,
                [0.0, 0.0, s0 * kf],
                [0.0, 0.0, s1 * kf],
                [0.0, 0.0, s2 * kf],
                [0.0, 0.0, s3 * kf],
                [0.0, 0.0, -(s0 * km) + s1 * km - s2 * km + s3 * km],
            )
        )
    return calls


def depth_to_uint8(depth_buffer: np.ndarray) -> np.ndarray:
    """Bullet's non-linear depth buffer [H, W] in [0, 1] -> metric depth scaled to uint8 (5 m = 255)."""
    near, far = v.ARM, CAMERA_FAR
    metric = far * near / (far - (far - near) * depth_buffer)
    return np.rint(np.minimum(metric, DEPTH_MAX) * (255.0 / DEPTH_MAX)).astype(np.uint8)
