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


# rot_err = vee(A - A^T) for A = Rt^T R, read from the flattened A: (a21 - a12, a02 - a20, a10 - a01)
_VEE = np.zeros((9, 3))
"""[9, 3]: rot_err = A.reshape(N, 9) @ _VEE."""
for _axis, (_plus, _minus) in enumerate(((7, 5), (2, 6), (3, 1))):
    _VEE[_plus, _axis], _VEE[_minus, _axis] = 1.0, -1.0
_RPM_FROM_THRUST = 1.0 / (4 * v.KF)
"""Collective rpm = sqrt(thrust * this); the PWM map is affine, so clipping PWM to [MIN, MAX] is
clipping rpm to [SCALE MIN + CONST, SCALE MAX + CONST]."""
MIN_RPM = PWM2RPM_SCALE * MIN_PWM + PWM2RPM_CONST
MAX_RPM = PWM2RPM_SCALE * MAX_PWM + PWM2RPM_CONST
_GRAVITY = np.array([0.0, 0.0, v.WEIGHT])


def _skew(x: np.ndarray) -> np.ndarray:
    """[3] -> [3, 3] K with z @ K = z x x for row vectors z."""
    return np.array([[0.0, -x[2], x[1]], [x[2], 0.0, -x[0]], [-x[1], x[0], 0.0]])


class CascadedPID:
    """Position loop -> desired thrust and attitude; attitude loop -> torques; mixer -> rpm.

    One controller holds the integral and rate state of all N drones. ``dt`` is the control period.
    Every operation works on all drones at once ([N, ...] arrays); the gains are applied as small
    matrices so that each loop is a few NumPy calls whatever N is. ``attitude_gain_scale`` (scalar
    or per axis) multiplies the attitude P, I and D gains; see ATTITUDE_GAIN_SCALE.
    """

    def __init__(self, n_drones: int, dt: float, attitude_gain_scale: np.ndarray | float = ATTITUDE_GAIN_SCALE):
        self.n, self.dt = n_drones, float(dt)
        scale = np.broadcast_to(np.asarray(attitude_gain_scale, dtype=np.float64), (3,))
        # thrust vector = [pos_err | pos_integral | vel - target_vel | 1] @ pos_gain: P, I, -D, m g
        self.pos_gain = np.vstack([np.diag(POS_P), np.diag(POS_I), np.diag(-POS_D), _GRAVITY[None]])
        # torques = [att_integral | rot_err | rpy change] @ att_gain (I, -P, -D / dt)
        self.att_gain = np.vstack([np.diag(ATT_I * scale), np.diag(-ATT_P * scale), np.diag(-ATT_D * scale / self.dt)])
        self.mixer_rpm = (PWM2RPM_SCALE * MIXER).T  # [3, 4]: torques -> rpm offsets
        self._heading_yaw, self._heading = None, None
        # constants at full [N, k] shape: NumPy is about twice as fast without broadcasting here
        full = lambda x, k=3: np.ascontiguousarray(np.broadcast_to(x, (n_drones, k)), dtype=np.float64)
        self._dt = full(self.dt)
        self._pos_i_lo, self._pos_i_hi = full(-POS_I_LIMIT), full(POS_I_LIMIT)
        self._att_i_lo, self._att_i_hi = full(-ATT_I_LIMIT), full(ATT_I_LIMIT)
        self._torque_lo, self._torque_hi = full(-TORQUE_LIMIT), full(TORQUE_LIMIT)
        self._pi, self._two_pi = full(np.pi), full(2 * np.pi)
        self._rpm_lo, self._rpm_hi = full(MIN_RPM, 4), full(MAX_RPM, 4)
        self._ones = np.ones(3)
        # input rows of the two loops' gain matrices and the target axes, filled in place
        self._pos_in = np.ones((n_drones, 10))
        self._att_in = np.zeros((n_drones, 9))
        self._axes = np.zeros((n_drones, 9))
        self.reset()

    def reset(self) -> None:
        self.pos_integral = np.zeros((self.n, 3))
        self.att_integral = np.zeros((self.n, 3))
        self.last_rpy_shifted: np.ndarray | None = None
        """[N, 3]: the previous call's rpy minus pi (None before the first call)."""

    def rpm(self, pos: np.ndarray, rot: np.ndarray, rpy: np.ndarray, vel: np.ndarray,
            target_pos: np.ndarray, target_vel: np.ndarray | None = None,
            target_yaw: np.ndarray | float = 0.0) -> np.ndarray:
        """Motor speeds that track ``target_pos`` (and ``target_vel``).

        pos, rpy, vel, target_pos, target_vel: [N, 3] (world frame); rot: [N, 3, 3] body-to-world;
        target_yaw: [N] or scalar (radians). Returns rpm: [N, 4].

        About 40 NumPy calls whatever N is (each costs ~1-2 us on these tiny arrays, which is what
        this function's time is); constants are folded into the gain matrices where possible.
        """
        n, dt, ones = self.n, self.dt, self._ones
        # position loop: thrust vector = [pos_err | pos_integral | vel - target_vel | 1] @ pos_gain
        pos_err = target_pos - pos
        integral = self.pos_integral + pos_err * dt
        np.maximum(integral, self._pos_i_lo, out=integral)
        np.minimum(integral, self._pos_i_hi, out=integral)
        self.pos_integral = integral
        loop_in = self._pos_in
        loop_in[:, 0:3] = pos_err
        loop_in[:, 3:6] = integral
        loop_in[:, 6:9] = vel if target_vel is None else vel - target_vel
        thrust_vec = loop_in @ self.pos_gain
        # desired attitude: body z along the thrust vector, body x as close to the target heading
        # x_c = (cos yaw, sin yaw, 0) as possible: y_t ~ z_t x x_c, x_t ~ x_c - (x_c . z_t) z_t;
        # |x_t| = |y_t| before normalising, so one norm serves both
        z_t = thrust_vec / np.sqrt(np.maximum((thrust_vec * thrust_vec) @ ones, 1e-24))[:, None]
        axes = self._axes  # [N, 9]: rows x_t, y_t, z_t of the target rotation (transposed)
        if isinstance(target_yaw, (float, int)):
            x_c, heading = self._heading_for(float(target_yaw))
            proj = z_t @ heading  # [N, 4]: z_t x x_c, z_t . x_c
            axes[:, 3:6] = proj[:, :3]
            np.multiply(proj[:, 3:], z_t, out=axes[:, 0:3])
        else:
            x_c = np.stack([np.cos(target_yaw), np.sin(target_yaw), np.zeros(n)], axis=1)
            axes[:, 3:6] = _cross(z_t, x_c)
            np.multiply(((z_t * x_c) @ ones)[:, None], z_t, out=axes[:, 0:3])
        np.subtract(x_c, axes[:, 0:3], out=axes[:, 0:3])
        y_raw = axes[:, 3:6]
        axes[:, 0:6] *= (1.0 / np.sqrt(np.maximum((y_raw * y_raw) @ ones, 1e-24)))[:, None]
        axes[:, 6:9] = z_t
        # attitude loop: rotation error vee(Rt^T R - R^T Rt), rate error from finite differences of
        # rpy (wrapped to [-pi, pi)); torques = [att_integral | rot_err | rpy change] @ att_gain
        att_in = self._att_in
        rot_err = np.matmul(axes.reshape(n, 3, 3), rot).reshape(n, 9) @ _VEE  # [N, 3]
        att_in[:, 3:6] = rot_err
        # last_rpy_shifted = last rpy - pi, so that rpy - it = change + pi
        shifted = rpy - self._pi if self.last_rpy_shifted is None else self.last_rpy_shifted
        np.subtract(np.remainder(rpy - shifted, self._two_pi), self._pi, out=att_in[:, 6:9])
        self.last_rpy_shifted = rpy - self._pi
        integral = self.att_integral - rot_err * dt
        np.maximum(integral, self._att_i_lo, out=integral)
        np.minimum(integral, self._att_i_hi, out=integral)
        self.att_integral = integral
        att_in[:, 0:3] = integral
        torques = att_in @ self.att_gain
        np.maximum(torques, self._torque_lo, out=torques)
        np.minimum(torques, self._torque_hi, out=torques)
        # mixer; thrust and torque PWM are affine in rpm, so it is done in rpm directly; the
        # collective thrust is the thrust vector's body-z component
        scalar_thrust = np.matmul(rot.transpose(0, 2, 1)[:, 2:3, :], thrust_vec[:, :, None]).reshape(n, 1)
        rpm = torques @ self.mixer_rpm
        rpm += np.sqrt(np.maximum(scalar_thrust, 0.0) * _RPM_FROM_THRUST)
        np.maximum(rpm, self._rpm_lo, out=rpm)
        return np.minimum(rpm, self._rpm_hi, out=rpm)

    def _heading_for(self, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """(x_c [N, 3], H [3, 4]) for a scalar target yaw, with z @ H = (z x x_c, z . x_c); cached
        for the last yaw."""
        if self._heading_yaw != yaw:
            x_c = np.array([np.cos(yaw), np.sin(yaw), 0.0])
            heading = np.concatenate([_skew(x_c), x_c[:, None]], axis=1)
            self._heading_yaw, self._heading = yaw, (np.tile(x_c, (self.n, 1)), heading)
        return self._heading
