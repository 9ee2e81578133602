"""Rotations and the cascaded PID controller, vectorised over drones with NumPy.

Conventions: quaternions are (x, y, z, w) as in PyBullet; roll-pitch-yaw (rpy) are the angles of
R = Rz(yaw) Ry(pitch) Rx(roll) (PyBullet's ``getEulerFromQuaternion``); a rotation matrix R maps
body to world coordinates, so its columns are the body axes in the world frame.
"""

from __future__ import annotations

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


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of [N, 3] arrays."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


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


_VEE_I = np.array([2, 0, 1])
_VEE_J = np.array([1, 2, 0])
_PWM_FROM_THRUST = 1.0 / (4 * v.KF)


class CascadedPID:
    """Position loop -> desired thrust and attitude; attitude loop -> torques; mixer -> rpm.

    One controller holds the integral and rate state of all N drones. ``dt`` is the control period.
    Every operation works on all drones at once ([N, ...] arrays). ``attitude_gain_scale`` (scalar
    or per axis) multiplies the attitude P, I and D gains; see ATTITUDE_GAIN_SCALE.
    """

    def __init__(self, n_drones: int, dt: float, attitude_gain_scale: np.ndarray | float = ATTITUDE_GAIN_SCALE):
        self.n, self.dt = n_drones, float(dt)
        scale = np.broadcast_to(np.asarray(attitude_gain_scale, dtype=np.float64), (3,))
        self.att_p, self.att_i, self.att_d_over_dt = ATT_P * scale, ATT_I * scale, ATT_D * scale / self.dt
        self.reset()

    def reset(self) -> None:
        self.pos_integral = np.zeros((self.n, 3))
        self.att_integral = np.zeros((self.n, 3))
        self.last_rpy: np.ndarray | None = None

    def rpm(self, pos: np.ndarray, rot: np.ndarray, rpy: np.ndarray, vel: np.ndarray,
            target_pos: np.ndarray, target_vel: np.ndarray | None = None,
            target_yaw: np.ndarray | float = 0.0) -> np.ndarray:
        """Motor speeds that track ``target_pos`` (and ``target_vel``).

        pos, rpy, vel, target_pos, target_vel: [N, 3] (world frame); rot: [N, 3, 3] body-to-world;
        target_yaw: [N] or scalar (radians). Returns rpm: [N, 4].
        """
        dt = self.dt
        # position loop: desired thrust vector, its projection on body z, and the thrust PWM
        pos_err = target_pos - pos
        vel_err = -vel if target_vel is None else target_vel - vel
        self.pos_integral = np.minimum(np.maximum(self.pos_integral + pos_err * dt, -POS_I_LIMIT), POS_I_LIMIT)
        thrust_vec = POS_P * pos_err + POS_I * self.pos_integral + POS_D * vel_err
        thrust_vec[:, 2] += v.WEIGHT
        scalar_thrust = np.maximum((thrust_vec * rot[:, :, 2]).sum(axis=1), 0.0)
        thrust_pwm = (np.sqrt(scalar_thrust * _PWM_FROM_THRUST) - PWM2RPM_CONST) * (1.0 / PWM2RPM_SCALE)
        # desired attitude: body z along the thrust vector, body x as close to the target yaw as possible
        z_t = thrust_vec / np.maximum(np.sqrt((thrust_vec * thrust_vec).sum(axis=1)), 1e-12)[:, None]
        c, s = np.cos(target_yaw), np.sin(target_yaw)  # scalars or [N]
        y_t = np.empty_like(z_t)  # z_t x (c, s, 0)
        y_t[:, 0] = -z_t[:, 2] * s
        y_t[:, 1] = z_t[:, 2] * c
        y_t[:, 2] = z_t[:, 0] * s - z_t[:, 1] * c
        y_t /= np.maximum(np.sqrt((y_t * y_t).sum(axis=1)), 1e-12)[:, None]
        target_axes = np.stack([_cross(y_t, z_t), y_t, z_t], axis=1)  # [N, 3, 3], rows x_t, y_t, z_t
        # attitude loop: rotation error vee(Rt^T R - R^T Rt), rate error from finite differences of rpy
        a = np.matmul(target_axes, rot)  # a[n, i, j] = target axis i . body axis j
        rot_err = (a - a.transpose(0, 2, 1))[:, _VEE_I, _VEE_J]
        d_rpy = rpy - (rpy if self.last_rpy is None else self.last_rpy)
        d_rpy[:, 2] = (d_rpy[:, 2] + np.pi) % (2 * np.pi) - np.pi  # yaw wraps at +-pi
        self.last_rpy = rpy.copy()
        self.att_integral = np.minimum(np.maximum(self.att_integral - rot_err * dt, -ATT_I_LIMIT), ATT_I_LIMIT)
        torques = self.att_i * self.att_integral - self.att_p * rot_err - self.att_d_over_dt * d_rpy
        torques = np.minimum(np.maximum(torques, -TORQUE_LIMIT), TORQUE_LIMIT)
        pwm = np.minimum(np.maximum(thrust_pwm[:, None] + torques @ MIXER.T, MIN_PWM), MAX_PWM)
        return PWM2RPM_SCALE * pwm + PWM2RPM_CONST
