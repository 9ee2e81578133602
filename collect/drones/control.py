"""Rotations and the cascaded PID controller, vectorised over drones with NumPy.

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
_GRAVITY = np.array([0.0, 0.0, v.WEIGHT])
_NORM_EPS = 1e-24
"""Squared norms are clipped to this before dividing (a zero thrust vector gives zero axes)."""

# The target attitude from the thrust vector u, in the frame turned by the target yaw (where the target
# heading is e_x): z_t = u / |u|, y_t = y_raw / |y_raw| with y_raw = u x e_x = (0, u_z, -u_y), and
# x_t = x_raw / (|u| |y_raw|) with x_raw = y_raw x u = (u_y^2 + u_z^2, -u_x u_y, -u_x u_z). All the
# quadratic terms are sums of squares of w = (u_x, u_y, u_z, u_x + u_y, u_x + u_z) (u_x u_y =
# ((u_x + u_y)^2 - u_x^2 - u_y^2) / 2), so one square and one matmul give them.
# [3, 5]: u -> w
_W_FROM_THRUST = np.array([[1.0, 0.0, 0.0, 1.0, 1.0], [0.0, 1.0, 0.0, 1.0, 0.0], [0.0, 0.0, 1.0, 0.0, 1.0]])
# [3, 9]: u -> [y_raw | u | u / (4 kf)], the rows of the target matrix linear in u
_LINEAR_FROM_THRUST = np.zeros((3, 9))
_LINEAR_FROM_THRUST[2, 1], _LINEAR_FROM_THRUST[1, 2] = 1.0, -1.0
_LINEAR_FROM_THRUST[:, 3:6] = np.eye(3)
_LINEAR_FROM_THRUST[:, 6:9] = _RPM_FROM_THRUST * np.eye(3)
# [5, 12]: w^2 -> [x_raw | 0 (9)]
_QUADRATIC_FROM_W2 = np.zeros((5, 12))
_QUADRATIC_FROM_W2[[1, 2], 0] = 1.0  # u_y^2 + u_z^2
_QUADRATIC_FROM_W2[[3, 0, 1], 1] = -0.5, 0.5, 0.5  # -u_x u_y
_QUADRATIC_FROM_W2[[4, 0, 2], 2] = -0.5, 0.5, 0.5  # -u_x u_z
# [5, 2]: w^2 -> (|y_raw|^2, |u|^2)
_NORMS_FROM_W2 = np.zeros((5, 2))
_NORMS_FROM_W2[[1, 2], 0] = 1.0
_NORMS_FROM_W2[0:3, 1] = 1.0
# [2, 14]: log(|y_raw|^2, |u|^2) -> log of the scales of [_, _ | x_raw | y_raw | u | u / (4 kf)]:
# 1 / (|u| |y_raw|), 1 / |y_raw|, 1 / |u|, 1 (the first two columns, the norms, are not used afterwards)
_LOG_SCALE = np.zeros((2, 14))
_LOG_SCALE[:, 2:5] = -0.5
_LOG_SCALE[0, 5:8] = -0.5
_LOG_SCALE[1, 8:11] = -0.5
# rows of the [N, 4, 3] matrix A = [x_t; y_t; z_t; u / (4 kf)] @ R (x_t, y_t, z_t: the target axes as
# rows, so the first three rows are Rt^T R); flattened index of A[i, j]
_A = lambda i, j: 3 * i + j
# [12, 3]: rot_err = vee(Rt^T R - R^T Rt) = (A21 - A12, A02 - A20, A10 - A01) = A.reshape(N, 12) @ this
_VEE = np.zeros((12, 3))
for _axis, (_plus, _minus) in enumerate((((2, 1), (1, 2)), ((0, 2), (2, 0)), ((1, 0), (0, 1)))):
    _VEE[_A(*_plus), _axis], _VEE[_A(*_minus), _axis] = 1.0, -1.0
# [4, 4]: [torques | sqrt(collective)] -> rpm: the mixer's rpm offsets and the collective rpm
_MIX = np.vstack([(PWM2RPM_SCALE * MIXER).T, np.ones((1, 4))])


SCALAR_MAX_DRONES = 16
"""Up to this many drones ``CascadedPID`` runs the same formulas on plain Python floats. The NumPy
path costs ~30 calls whatever N is (about 30 us at 2 drones in a microbenchmark), the float path
~7 us per drone; but inside the environment step, between PyBullet calls, the NumPy calls cost
about twice their microbenchmark time and the vectorised path also needs the state as arrays, so
measured in place (whole environment steps, 2-16 drones) the float path is faster at every team
size up to 16 (environment steps/s +8-34%). The vectorised path is the definition and runs for
larger teams; a test checks that both give the same rpm (within 1e-9) on random states."""


def _heading(yaw: float) -> np.ndarray:
    """[3, 3] Rz(yaw): with it, u_row @ Rz(yaw) is the vector in the frame turned by the target yaw."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class CascadedPID:
    """Position loop -> desired thrust and attitude; attitude loop -> torques; mixer -> rpm.

    One controller holds the integral and rate state of all N drones. ``dt`` is the control period.
    Every operation works on all drones at once ([N, ...] arrays), about 30 NumPy calls whatever N
    is. At a few drones each call's fixed cost (~0.5-1 us, more on strided or broadcast operands) is
    the whole cost, so the loops are few fused calls on contiguous arrays: gravity, the gain signs,
    dt and the -pi of the rate wrap are folded into the gain matrices, whose input rows are filled
    in place; the target attitude is built unnormalised from the thrust vector (its quadratic terms
    from one square and one matmul) and its rows are scaled by exp(log |.|^2 @ L), one matmul for
    three norms; one batched matmul gives Rt^T R (the rotation error) together with the collective
    thrust along body z. ``attitude_gain_scale`` (scalar or per axis) multiplies the attitude P, I
    and D gains; see ATTITUDE_GAIN_SCALE.
    """

    def __init__(self, n_drones: int, dt: float, attitude_gain_scale: np.ndarray | float = ATTITUDE_GAIN_SCALE,
                 scalar: bool | None = None):
        n = self.n = n_drones
        self.dt = float(dt)
        self.scalar = n <= SCALAR_MAX_DRONES if scalar is None else bool(scalar)
        """Run the plain-float path (see SCALAR_MAX_DRONES); default: for up to that many drones."""
        scale = np.broadcast_to(np.asarray(attitude_gain_scale, dtype=np.float64), (3,))
        self._scalar_gains = (POS_P.tolist(), POS_I.tolist(), POS_D.tolist(), POS_I_LIMIT.tolist(),
                              (ATT_P * scale).tolist(), (ATT_I * scale).tolist(), (ATT_D * scale / self.dt).tolist(),
                              ATT_I_LIMIT.tolist(), (PWM2RPM_SCALE * MIXER).tolist())
        # position loop: u = [pos_err | pos_integral | vel - target_vel | 1] @ pos_gain: P, I, -D, m g
        self.pos_gain = np.vstack([np.diag(POS_P), np.diag(POS_I), np.diag(-POS_D), _GRAVITY[None]])
        # [position-loop row | w^2]: times the target gains gives [x_raw | y_raw | u | u / (4 kf)] and
        # the squared norms (|y_raw|^2, |u|^2) + _NORM_EPS (through the row's constant 1)
        self._target_in = np.zeros((n, 15))
        self._target_in[:, 9] = 1.0
        self._pos_in = self._target_in[:, 0:10]
        self._gain_yaw, self._gains, self._heading_t = None, None, None
        # attitude loop: torques = [att_integral | A (12) | rpy change + pi | 1] @ att_gain with the
        # gains I, -P (through vee), -D / dt and the -pi of the wrap folded into the constant row;
        # [att_integral | A] @ _att_step = [att_integral - rot_err dt | collective thrust term]
        d_rate = np.diag(-ATT_D * scale / self.dt)
        self.att_gain = np.vstack([np.diag(ATT_I * scale), _VEE @ np.diag(-ATT_P * scale), d_rate,
                                   -np.pi * d_rate.sum(axis=0, keepdims=True)])
        self._att_step = np.zeros((15, 4))
        self._att_step[:, 0:3] = np.vstack([np.eye(3), -self.dt * _VEE])
        self._att_step[3 + _A(3, 2), 3] = 1.0
        self._att_in = np.ones((n, 19))
        self._rot_prod4 = self._att_in[:, 3:15].reshape(n, 4, 3)
        self._mix_in = np.zeros((n, 4))  # [torques | sqrt(collective)] @ _MIX = rpm
        for view in (self._rot_prod4,):
            assert view.base is not None  # views into the buffers, filled in place
        # constants at full [N, k] shape: NumPy is about twice as fast without broadcasting here
        full = lambda x, k=3: np.ascontiguousarray(np.broadcast_to(x, (n, k)), dtype=np.float64)
        self._dt = full(self.dt)
        self._pos_i_lo, self._pos_i_hi = full(-POS_I_LIMIT), full(POS_I_LIMIT)
        # attitude integral limits, and the collective thrust term (u . body z) / (4 kf) kept >= 0
        self._att_step_lo = full(np.append(-ATT_I_LIMIT, 0.0), 4)
        self._att_step_hi = full(np.append(ATT_I_LIMIT, np.inf), 4)
        self._torque_lo, self._torque_hi = full(-TORQUE_LIMIT), full(TORQUE_LIMIT)
        self._pi, self._two_pi = full(np.pi), full(2 * np.pi)
        self._rpm_lo, self._rpm_hi = full(MIN_RPM, 4), full(MAX_RPM, 4)
        self._yaw_rot = np.zeros((n, 3, 3))  # per-drone Rz(yaw) for array target yaws
        self._yaw_rot[:, 2, 2] = 1.0
        self.reset()

    def reset(self) -> None:
        self._pos_integral = np.zeros((self.n, 3))
        self._att_integral = np.zeros((self.n, 3))
        self._pos_in[:, 3:6] = 0.0
        self._att_in[:, 0:3] = 0.0
        self._shifted: np.ndarray | None = None
        # the plain-float path's state: integrals per drone, last rpy (None before the first call)
        # (flat states and their stride, see rpm_flat)
        self._lists = ([[0.0] * 3 for _ in range(self.n)], [[0.0] * 3 for _ in range(self.n)], None, 0)

    @property
    def pos_integral(self) -> np.ndarray:
        """[N, 3]: the position-loop integral."""
        return np.array(self._lists[0]) if self.scalar else self._pos_integral

    @property
    def att_integral(self) -> np.ndarray:
        """[N, 3]: the attitude-loop integral."""
        return np.array(self._lists[1]) if self.scalar else self._att_integral

    @property
    def last_rpy_shifted(self) -> np.ndarray | None:
        """[N, 3]: the previous call's rpy minus pi (None before the first call)."""
        if self.scalar:
            last, stride = self._lists[2:]
            return None if last is None else np.array(last).reshape(self.n, stride)[:, 3:6] - np.pi
        return self._shifted

    def rpm(self, pos: np.ndarray, rot: np.ndarray, rpy: np.ndarray, vel: np.ndarray,
            target_pos: np.ndarray, target_vel: np.ndarray | None = None,
            target_yaw: np.ndarray | float = 0.0) -> np.ndarray:
        """Motor speeds that track ``target_pos`` (and ``target_vel``).

        pos, rpy, vel, target_pos, target_vel: [N, 3] (world frame); rot: [N, 3, 3] body-to-world;
        target_yaw: [N] or scalar (radians). Returns rpm: [N, 4] (a new array).
        """
        if self.scalar:
            return np.array(self._rpm_scalar(pos, rot, rpy, vel, target_pos, target_vel, target_yaw))
        # position loop: u = [pos_err | pos_integral | vel - target_vel | 1] @ pos_gain
        loop_in = self._pos_in
        pos_err = target_pos - pos
        integral = self._pos_integral + pos_err * self._dt
        np.maximum(integral, self._pos_i_lo, out=integral)
        np.minimum(integral, self._pos_i_hi, out=integral)
        self._pos_integral = integral
        loop_in[:, 0:3] = pos_err
        loop_in[:, 3:6] = integral
        loop_in[:, 6:9] = vel if target_vel is None else vel - target_vel
        # desired attitude in the frame turned by the target yaw (see _W_FROM_THRUST); the rotation
        # error and the collective thrust are the same in it once R is turned with it
        target_in = self._target_in
        if isinstance(target_yaw, (float, int)):
            w_gain, target_gain = self._gains_for(float(target_yaw))
            w = loop_in @ w_gain
            if self._heading_t is not None:
                rot = np.matmul(self._heading_t, rot)
        else:
            rz = self._yaw_rot  # Rz(yaw) per drone
            np.cos(target_yaw, out=rz[:, 0, 0])
            np.sin(target_yaw, out=rz[:, 1, 0])
            rz[:, 1, 1] = rz[:, 0, 0]
            np.negative(rz[:, 1, 0], out=rz[:, 0, 1])
            u = np.matmul((loop_in @ self.pos_gain)[:, None, :], rz)[:, 0, :]
            w = u @ _W_FROM_THRUST
            target_in[:, 0:3] = u  # in place of the position-loop row, with the gain of u itself
            target_in[:, 3:9] = 0.0  # (refilled by the next call)
            target_gain = self._u_target_gain
            rot = np.matmul(rz.transpose(0, 2, 1), rot)
        np.square(w, out=target_in[:, 10:15])
        target = target_in @ target_gain  # [|y_raw|^2, |u|^2 (+ eps) | x_raw | y_raw | u | u / (4 kf)]
        target *= np.exp(np.log(target[:, 0:2]) @ _LOG_SCALE)
        # attitude loop: A = [x_t; y_t; z_t; u / (4 kf)] @ R; rot_err = vee(A - A^T) (first 3 rows);
        # rate error from finite differences of rpy wrapped to [-pi, pi)
        att_in = self._att_in
        np.matmul(target[:, 2:14].reshape(self.n, 4, 3), rot, out=self._rot_prod4)
        step = att_in[:, 0:15] @ self._att_step  # [att_integral - rot_err dt | collective], clipped
        np.maximum(step, self._att_step_lo, out=step)
        np.minimum(step, self._att_step_hi, out=step)
        self._att_integral = step[:, 0:3]
        att_in[:, 0:3] = self._att_integral
        # shifted = last rpy - pi, so that rpy - it = change + pi
        shifted = rpy - self._pi if self._shifted is None else self._shifted
        att_in[:, 15:18] = np.remainder(rpy - shifted, self._two_pi)
        self._shifted = rpy - self._pi
        torques = att_in @ self.att_gain
        np.maximum(torques, self._torque_lo, out=torques)
        np.minimum(torques, self._torque_hi, out=torques)
        # mixer; thrust and torque PWM are affine in rpm, so it is done in rpm directly; the
        # collective thrust is the thrust vector's body-z component
        mix_in = self._mix_in
        mix_in[:, 0:3] = torques
        np.sqrt(step[:, 3:4], out=mix_in[:, 3:4])
        rpm = mix_in @ _MIX
        np.maximum(rpm, self._rpm_lo, out=rpm)
        return np.minimum(rpm, self._rpm_hi, out=rpm)

    def rpm_rows(self, pos: np.ndarray, rot: np.ndarray, rpy: np.ndarray, vel: np.ndarray,
                 target_pos: np.ndarray, target_vel: np.ndarray | None = None,
                 target_yaw: np.ndarray | float = 0.0) -> list[list[float]]:
        """``rpm`` as N lists of 4 floats (what DroneWorld.step takes without converting)."""
        if self.scalar:
            return self._rpm_scalar(pos, rot, rpy, vel, target_pos, target_vel, target_yaw)
        return self.rpm(pos, rot, rpy, vel, target_pos, target_vel, target_yaw).tolist()

    def _rpm_scalar(self, pos, rot, rpy, vel, target_pos, target_vel, target_yaw) -> list[list[float]]:
        """The plain-float path from arrays (see rpm_flat)."""
        n = self.n
        flat = np.concatenate([pos, rpy, vel], axis=1).reshape(-1).tolist()
        yaws = [float(target_yaw)] * n if isinstance(target_yaw, (float, int)) else np.asarray(target_yaw).tolist()
        return self.rpm_flat(flat, 9, rot.reshape(n, 9).tolist(), target_pos.tolist(),
                             None if target_vel is None else target_vel.tolist(), yaws)

    def rpm_flat(self, state: list[float], stride: int, rot: list, target_pos: list[list[float]],
                 target_vel: list[list[float]] | None = None, target_yaw: list[float] | None = None) -> list[list[float]]:
        """The same controller on plain Python floats, drone by drone (see SCALAR_MAX_DRONES): the
        published formulas written out (target axes z_t = u / |u|, y_t ~ z_t x x_c, x_t = y_t x z_t;
        rot_err = vee(Rt^T R - R^T Rt) from the six dot products it needs). Same rpm as the
        vectorised path to rounding (tested).

        state: flat, drone i's pos, rpy, vel at state[i * stride:][0:3], [3:6], [6:9] (the world's
        ``kin_list`` with stride 12); rot: per drone the 9 entries of R row-major; target_pos and
        target_vel (or None): per drone 3; target_yaw: per drone (None: all zero). Returns N lists
        of 4 rpm. Updates the plain-float path's integrals and last attitude."""
        n, dt = self.n, self.dt
        pos_p, pos_i, pos_d, pos_lim, att_p, att_i, att_d, att_lim, mixer = self._scalar_gains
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
            e, l = o + 3, i * last_stride + 3
            x0, x1, x2 = att_integral[0] - err0 * dt, att_integral[1] - err1 * dt, att_integral[2] - err2 * dt
            x0 = -al0 if x0 < -al0 else (al0 if x0 > al0 else x0)
            x1 = -al1 if x1 < -al1 else (al1 if x1 > al1 else x1)
            x2 = -al2 if x2 < -al2 else (al2 if x2 > al2 else x2)
            att_integral[0], att_integral[1], att_integral[2] = x0, x1, x2
            c0 = (state[e] - last[l] + pi) % two_pi - pi
            c1 = (state[e + 1] - last[l + 1] + pi) % two_pi - pi
            c2 = (state[e + 2] - last[l + 2] + pi) % two_pi - pi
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

    @property
    def _u_target_gain(self) -> np.ndarray:
        """The target gains when rows 0:3 of the target input hold u itself (row 9 the constant 1)."""
        if getattr(self, "_u_gain", None) is None:
            self._u_gain = self._target_gain(np.vstack([np.eye(3), np.zeros((7, 3))]))
        return self._u_gain

    @staticmethod
    def _target_gain(thrust_gain: np.ndarray) -> np.ndarray:
        """[15, 14]: [row (10) | w^2 (5)] -> [|y_raw|^2, |u|^2 (+ _NORM_EPS) | x_raw | y_raw | u |
        u / (4 kf)], for u = row @ thrust_gain and row[9] = 1."""
        gain = np.zeros((15, 14))
        gain[9, 0:2] = _NORM_EPS
        gain[10:15, 0:2] = _NORMS_FROM_W2
        gain[0:10, 5:14] = thrust_gain @ _LINEAR_FROM_THRUST
        gain[10:15, 2:14] = _QUADRATIC_FROM_W2
        return gain

    def _gains_for(self, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """([10, 5] position-loop row -> w, the target gains) for a scalar target yaw, with u in
        the frame turned by it (also sets the [3, 3] turn of R); cached for the last yaw."""
        if self._gain_yaw != yaw:
            thrust_gain = self.pos_gain @ _heading(yaw) if yaw != 0.0 else self.pos_gain
            self._gains = (thrust_gain @ _W_FROM_THRUST, self._target_gain(thrust_gain))
            self._heading_t = _heading(yaw).T.copy() if yaw != 0.0 else None
            self._gain_yaw = yaw
        return self._gains
