"""Rotations and the cascaded PID controller (plain Python floats, drone by drone).

Conventions: quaternions are (x, y, z, w) as in PyBullet; roll-pitch-yaw (rpy) are the angles of
R = Rz(yaw) Ry(pitch) Rx(roll) (PyBullet's ``getEulerFromQuaternion``); a rotation matrix R maps
body to world coordinates, so its columns are the body axes in the world frame.
"""

from __future__ import annotations

import math

import numpy as np

from ma2cl.collect.drones import vehicle as v


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """q: [N, 4] (x, y, z, w) unit quaternions -> [N, 3, 3] rotation matrices."""
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    m = np.empty((q.shape[0], 3, 3))
    m[:, 0, 0] = 1 - 2 * (yy + zz)
    m[:, 0, 1] = 2 * (xy - wz)
    m[:, 0, 2] = 2 * (xz + wy)
    m[:, 1, 0] = 2 * (xy + wz)
    m[:, 1, 1] = 1 - 2 * (xx + zz)
    m[:, 1, 2] = 2 * (yz - wx)
    m[:, 2, 0] = 2 * (xz - wy)
    m[:, 2, 1] = 2 * (yz + wx)
    m[:, 2, 2] = 1 - 2 * (xx + yy)
    return m


def matrix_to_rpy(m: np.ndarray) -> np.ndarray:
    """m: [N, 3, 3] rotation matrices -> [N, 3] roll, pitch, yaw (radians)."""
    rpy = np.empty((m.shape[0], 3))
    rpy[:, 0] = np.arctan2(m[:, 2, 1], m[:, 2, 2])
    rpy[:, 1] = np.arcsin(np.clip(-m[:, 2, 0], -1.0, 1.0))
    rpy[:, 2] = np.arctan2(m[:, 1, 0], m[:, 0, 0])
    return rpy


def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """rpy: [N, 3] -> [N, 3, 3], R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, cp, cy = np.cos(rpy[:, 0]), np.cos(rpy[:, 1]), np.cos(rpy[:, 2])
    sr, sp, sy = np.sin(rpy[:, 0]), np.sin(rpy[:, 1]), np.sin(rpy[:, 2])
    m = np.empty((rpy.shape[0], 3, 3))
    m[:, 0, 0] = cy * cp
    m[:, 0, 1] = cy * sp * sr - sy * cr
    m[:, 0, 2] = cy * sp * cr + sy * sr
    m[:, 1, 0] = sy * cp
    m[:, 1, 1] = sy * sp * sr + cy * cr
    m[:, 1, 2] = sy * sp * cr - cy * sr
    m[:, 2, 0] = -sp
    m[:, 2, 1] = cp * sr
    m[:, 2, 2] = cp * cr
    return m


# Published "DSL" gains of the Crazyflie cascaded PID, and its X mixer.
POS_P = np.array([0.4, 0.4, 1.25])
POS_I = np.array([0.05, 0.05, 0.05])
POS_D = np.array([0.2, 0.2, 0.5])
POS_I_LIMIT = np.array([2.0, 2.0, 0.15])
ATT_P = np.array([70000.0, 70000.0, 60000.0])
ATT_I = np.array([0.0, 0.0, 500.0])
ATT_D = np.array([20000.0, 20000.0, 12000.0])
ATT_I_LIMIT = np.array([1.0, 1.0, 1500.0])
TORQUE_LIMIT = 3200.0
PWM2RPM_SCALE = 0.2685
PWM2RPM_CONST = 4070.3
MIN_PWM, MAX_PWM = 20000.0, 65535.0
ATTITUDE_GAIN_SCALE = np.array([v.IXX, v.IYY, v.IZZ]) / np.array(v.BULLET_CYLINDER_INERTIA)
"""Default scale of the attitude gains (0.37, 0.37, 0.30): the published gains were tuned in the
original environment, whose drones had Bullet's cylinder inertia (2.7x / 3.3x the real one). With
the real inertia and a 48 Hz loop they are unstable (the roll/pitch derivative term overshoots:
angular acceleration per rate error ~196 1/s, times 1/48 s > 2). Scaling P, I and D by the inertia
ratio gives exactly the original closed loop. ``CascadedPID(..., attitude_gain_scale=1.0)`` uses the
published gains unscaled (stable when the controller runs at the 240 Hz physics rate)."""
MIXER = np.array([[0.5, -0.5, -1.0], [0.5, 0.5, 1.0], [-0.5, 0.5, -1.0], [-0.5, -0.5, 1.0]])
"""[4, 3]: motor PWM offsets from (roll, pitch, yaw) torque commands."""


_RPM_FROM_THRUST = 1.0 / (4 * v.KF)
"""Collective rpm = sqrt(thrust * this); the PWM map is affine, so clipping PWM to [MIN, MAX] is
clipping rpm to [SCALE MIN + CONST, SCALE MAX + CONST]."""
MIN_RPM = PWM2RPM_SCALE * MIN_PWM + PWM2RPM_CONST
MAX_RPM = PWM2RPM_SCALE * MAX_PWM + PWM2RPM_CONST
_NORM_EPS = 1e-24
"""Squared norms are clipped to this before dividing (a zero thrust vector gives zero axes)."""


class CascadedPID:
    """Position loop -> desired thrust and attitude; attitude loop -> torques; mixer -> rpm.

    One controller holds the integral and rate state of all N drones. ``dt`` is the control period.
    ``attitude_gain_scale`` (scalar or per axis) multiplies the attitude P, I and D gains; see
    ATTITUDE_GAIN_SCALE.

    It runs the formulas on plain Python floats, drone by drone, with the loops over axes and motors
    written out (``rpm_flat``), reading the simulator's state lists directly. Measured in place
    (whole environment steps, ``act=pid``, zero actions, CPU time, interleaved every 25 steps with
    the vectorised NumPy form this replaced: about 30 fused NumPy calls on [N, k] arrays whatever N
    is), steps/s plain / vectorised: 1.44 at 2 drones, 1.27 at 4, 1.16 at 8, 1.01 at 16, 0.95 at 32.
    So it is the faster one for teams of 2 to 16 drones (the paper's 4 included); at 32 a
    vectorised form would save about 5% of an environment step. Each NumPy call's fixed cost,
    about doubled between PyBullet calls, and the state's conversion to arrays cost more than the
    ~7 us of float work per drone until the team is that large.
    """

    def __init__(self, n_drones: int, dt: float, attitude_gain_scale: np.ndarray | float = ATTITUDE_GAIN_SCALE):
        self.n = n_drones
        self.dt = float(dt)
        scale = np.broadcast_to(np.asarray(attitude_gain_scale, dtype=np.float64), (3,))
        self._gains = (
            POS_P.tolist(),
            POS_I.tolist(),
            POS_D.tolist(),
            POS_I_LIMIT.tolist(),
            (ATT_P * scale).tolist(),
            (ATT_I * scale).tolist(),
            (ATT_D * scale / self.dt).tolist(),
            ATT_I_LIMIT.tolist(),
            (PWM2RPM_SCALE * MIXER).tolist(),
        )
        """Per axis: position P, I, D, integral limit; attitude P, I, D / dt, integral limit; the mixer
        in rpm per torque command (lists of floats)."""
        self.reset()

    def reset(self) -> None:
        """Clear the integrals and the rate memory (start of an episode)."""
        # integrals per drone, the last state list (None before the first call) and its stride
        self._lists: tuple[list[list[float]], list[list[float]], list[float] | None, int] = (
            [[0.0] * 3 for _ in range(self.n)],
            [[0.0] * 3 for _ in range(self.n)],
            None,
            0,
        )

    @property
    def pos_integral(self) -> np.ndarray:
        """[N, 3]: the position-loop integral."""
        return np.array(self._lists[0])

    @property
    def att_integral(self) -> np.ndarray:
        """[N, 3]: the attitude-loop integral."""
        return np.array(self._lists[1])

    def rpm(
        self,
        pos: np.ndarray,
        rot: np.ndarray,
        rpy: np.ndarray,
        vel: np.ndarray,
        target_pos: np.ndarray,
        target_vel: np.ndarray | None = None,
        target_yaw: np.ndarray | float = 0.0,
    ) -> np.ndarray:
        """Motor speeds that track ``target_pos`` (and ``target_vel``).

        pos, rpy, vel, target_pos, target_vel: [N, 3] (world frame); rot: [N, 3, 3] body-to-world;
        target_yaw: [N] or scalar (radians). Returns rpm: [N, 4] (a new array).
        """
        return np.array(self.rpm_rows(pos, rot, rpy, vel, target_pos, target_vel, target_yaw))

    def rpm_rows(
        self,
        pos: np.ndarray,
        rot: np.ndarray,
        rpy: np.ndarray,
        vel: np.ndarray,
        target_pos: np.ndarray,
        target_vel: np.ndarray | None = None,
        target_yaw: np.ndarray | float = 0.0,
    ) -> list[list[float]]:
        """``rpm`` as N lists of 4 floats (what DroneWorld.step takes without converting)."""
        n = self.n
        flat = np.concatenate([pos, rpy, vel], axis=1).reshape(-1).tolist()
        yaws = [float(target_yaw)] * n if isinstance(target_yaw, (float, int)) else np.asarray(target_yaw).tolist()
        return self.rpm_flat(
            flat,
            9,
            rot.reshape(n, 9).tolist(),
            target_pos.tolist(),
            None if target_vel is None else target_vel.tolist(),
            yaws,
        )

    # the controller on plain floats, laid out as its equations (kept compact: it is the hot path)
    # fmt: off
    def rpm_flat(self, state: list[float], stride: int, rot: list, target_pos: list[list[float]],
                 target_vel: list[list[float]] | None = None,
                 target_yaw: list[float] | None = None) -> list[list[float]]:
        """The controller on the simulator's flat state lists, without arrays: the published
        formulas written out (target axes z_t = u / |u|, y_t ~ z_t x x_c, x_t = y_t x z_t;
        rot_err = vee(Rt^T R - R^T Rt) from the six dot products it needs).

        state: flat, drone i's pos, rpy, vel at state[i * stride:][0:3], [3:6], [6:9] (the world's
        ``kin_list`` with stride 12); rot: per drone the 9 entries of R row-major; target_pos and
        target_vel (or None): per drone 3; target_yaw: per drone (None: all zero). Returns N lists
        of 4 rpm. Updates the integrals and the last attitude."""
        n, dt = self.n, self.dt
        pos_p, pos_i, pos_d, pos_lim, att_p, att_i, att_d, att_lim, mixer = self._gains
        # the loops over the three axes and four motors written out (same operations in the same order)
        (pp0, pp1, pp2), (pi0, pi1, pi2), (pd0, pd1, pd2), (pl0, pl1, pl2) = pos_p, pos_i, pos_d, pos_lim
        (ap0, ap1, ap2), (ai0, ai1, ai2), (ad0, ad1, ad2), (al0, al1, al2) = att_p, att_i, att_d, att_lim
        (m00, m01, m02), (m10, m11, m12), (m20, m21, m22), (m30, m31, m32) = mixer
        integrals, att_integrals, last, last_stride = self._lists
        if last is None:
            last, last_stride = state, stride
        TV = target_vel
        yaws = [0.0] * n if target_yaw is None else target_yaw
        weight, rpm_from_thrust, limit, lo, hi = v.WEIGHT, _RPM_FROM_THRUST, TORQUE_LIMIT, MIN_RPM, MAX_RPM
        pi, two_pi, sqrt, eps, cos, sin = math.pi, 2 * math.pi, math.sqrt, _NORM_EPS, math.cos, math.sin
        out = []
        for i in range(n):
            o, (t0, t1, t2), integral, att_integral = i * stride, target_pos[i], integrals[i], att_integrals[i]
            # thrust vector: P pos_err + I integral - D (vel - target_vel) + m g
            e0, e1, e2 = t0 - state[o], t1 - state[o + 1], t2 - state[o + 2]
            x0, x1, x2 = integral[0] + e0 * dt, integral[1] + e1 * dt, integral[2] + e2 * dt
            x0 = -pl0 if x0 < -pl0 else (pl0 if x0 > pl0 else x0)
            x1 = -pl1 if x1 < -pl1 else (pl1 if x1 > pl1 else x1)
            x2 = -pl2 if x2 < -pl2 else (pl2 if x2 > pl2 else x2)
            integral[0], integral[1], integral[2] = x0, x1, x2
            v0, v1, v2 = state[o + 6], state[o + 7], state[o + 8]
            if TV is not None:
                tv = TV[i]
                v0, v1, v2 = v0 - tv[0], v1 - tv[1], v2 - tv[2]
            ux = pp0 * e0 + pi0 * x0 - pd0 * v0
            uy = pp1 * e1 + pi1 * x1 - pd1 * v1
            uz = (pp2 * e2 + pi2 * x2 - pd2 * v2) + weight
            m = ux * ux + uy * uy + uz * uz
            m = sqrt(eps if eps > m else m)
            zx, zy, zz = ux / m, uy / m, uz / m
            cy, sy = cos(yaws[i]), sin(yaws[i])
            yx, yy, yz = -zz * sy, zz * cy, zx * sy - zy * cy  # z_t x (cos yaw, sin yaw, 0)
            ny = yx * yx + yy * yy + yz * yz
            ny = sqrt(eps if eps > ny else ny)
            yx, yy, yz = yx / ny, yy / ny, yz / ny
            xx, xy, xz = yy * zz - yz * zy, yz * zx - yx * zz, yx * zy - yy * zx
            r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot[i]  # columns: body axes in the world frame
            err0 = (zx * r01 + zy * r11 + zz * r21) - (yx * r02 + yy * r12 + yz * r22)
            err1 = (xx * r02 + xy * r12 + xz * r22) - (zx * r00 + zy * r10 + zz * r20)
            err2 = (yx * r00 + yy * r10 + yz * r20) - (xx * r01 + xy * r11 + xz * r21)
            c = ux * r02 + uy * r12 + uz * r22
            collective = sqrt((0.0 if 0.0 > c else c) * rpm_from_thrust)
            e, k = o + 3, i * last_stride + 3
            x0, x1, x2 = att_integral[0] - err0 * dt, att_integral[1] - err1 * dt, att_integral[2] - err2 * dt
            x0 = -al0 if x0 < -al0 else (al0 if x0 > al0 else x0)
            x1 = -al1 if x1 < -al1 else (al1 if x1 > al1 else x1)
            x2 = -al2 if x2 < -al2 else (al2 if x2 > al2 else x2)
            att_integral[0], att_integral[1], att_integral[2] = x0, x1, x2
            c0 = (state[e] - last[k] + pi) % two_pi - pi
            c1 = (state[e + 1] - last[k + 1] + pi) % two_pi - pi
            c2 = (state[e + 2] - last[k + 2] + pi) % two_pi - pi
            q0 = ai0 * x0 - ap0 * err0 - ad0 * c0
            q1 = ai1 * x1 - ap1 * err1 - ad1 * c1
            q2 = ai2 * x2 - ap2 * err2 - ad2 * c2
            q0 = -limit if q0 < -limit else (limit if q0 > limit else q0)
            q1 = -limit if q1 < -limit else (limit if q1 > limit else q1)
            q2 = -limit if q2 < -limit else (limit if q2 > limit else q2)
            r0 = collective + m00 * q0 + m01 * q1 + m02 * q2
            r1 = collective + m10 * q0 + m11 * q1 + m12 * q2
            r2 = collective + m20 * q0 + m21 * q1 + m22 * q2
            r3 = collective + m30 * q0 + m31 * q1 + m32 * q2
            out.append([lo if r0 < lo else (hi if r0 > hi else r0), lo if r1 < lo else (hi if r1 > hi else r1),
                        lo if r2 < lo else (hi if r2 > hi else r2), lo if r3 < lo else (hi if r3 > hi else r3)])
        self._lists = (integrals, att_integrals, state, stride)
        return out
    # fmt: on
