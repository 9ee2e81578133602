"""The Crazyflie 2.x quadcopter in "X" configuration (cf2x): published constants and its URDF.

The URDF is generated from these constants (one source of truth) into a temporary file. Our
physics model loads it with ``URDF_USE_INERTIA_FROM_FILE``, so Bullet uses the published inertia;
the original model (``physics_model="original"``) loads it without, as the original simulator did,
and Bullet recomputes the inertia from the collision cylinder (BULLET_CYLINDER_INERTIA).

Motor layout (body frame: x forward, y left, z up), fixed by the mixer rows of the published
controller (columns roll, pitch, yaw torque). A thrust f at (x, y, 0) gives the body torque
(y f, -x f, 0), so "+roll" needs y > 0 and "+pitch" needs x < 0:

    motor 0 (+x, +y)   mixer ( 0.5, -0.5, -1)
    motor 1 (-x, +y)   mixer ( 0.5,  0.5,  1)
    motor 2 (-x, -y)   mixer (-0.5,  0.5, -1)
    motor 3 (+x, -y)   mixer (-0.5, -0.5,  1)

and the yaw torque is KM * (-rpm0^2 + rpm1^2 - rpm2^2 + rpm3^2).
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile

import numpy as np

G = 9.8
"""Gravity, m/s^2."""
MASS = 0.027
"""kg."""
ARM = 0.0397
"""Arm length L, m."""
KF = 3.16e-10
"""Thrust coefficient, N / rpm^2."""
KM = 7.94e-12
"""Yaw-torque coefficient, N m / rpm^2."""
THRUST2WEIGHT = 2.25
MAX_SPEED_KMH = 30.0
IXX, IYY, IZZ = 1.4e-5, 1.4e-5, 2.17e-5
"""Inertia about the body axes, kg m^2."""
BULLET_CYLINDER_INERTIA = (3.788324848467e-05, 3.788324848467e-05, 7.144199714232e-05)
"""What Bullet computes from the collision cylinder when the URDF inertia is not used (the
original environment's dynamics, on which the published attitude gains were tuned)."""
PROP_RADIUS = 2.31348e-2
"""m."""
GND_EFF_COEFF = 11.36859
GND_EFF_H_CLIP = 0.0378
"""Propeller heights below this are clipped in the ground-effect formula, m."""
DRAG_COEFF = np.array([9.1785e-7, 9.1785e-7, 10.311e-7])
"""Rotor drag coefficients (x, y, z in the body frame)."""
DW_COEFF_1, DW_COEFF_2, DW_COEFF_3 = 2267.18, 0.16, -0.11
"""Downwash: a = c1 (R / (4 dz))^2, b = c2 dz + c3."""
DOWNWASH_MAX_XY = 10.0
"""Downwash acts only between drones closer than this horizontally, m."""

COLLISION_RADIUS = 0.06
COLLISION_HEIGHT = 0.025

WEIGHT = MASS * G
HOVER_RPM = math.sqrt(WEIGHT / (4 * KF))
MAX_RPM = math.sqrt(THRUST2WEIGHT * WEIGHT / (4 * KF))
MAX_THRUST = 4 * KF * MAX_RPM**2
MAX_XY_TORQUE = 2 * ARM * KF * MAX_RPM**2 / math.sqrt(2)
MAX_Z_TORQUE = 2 * KM * MAX_RPM**2

PROP_XY = np.array([[0.028, 0.028], [-0.028, 0.028], [-0.028, -0.028], [0.028, -0.028]])
"""[4, 2] propeller positions in the body frame, m (motor order of the mixer)."""
YAW_SIGN = np.array([-1.0, 1.0, -1.0, 1.0])
"""Yaw torque about body z is KM * sum(YAW_SIGN * rpm^2)."""
PROP_LINKS = (0, 1, 2, 3)
"""PyBullet link indices of prop0_link .. prop3_link (their joints come first in the URDF, in motor
order): where the original model applies each propeller's thrust."""
COM_LINK = 4
"""PyBullet link index of center_of_mass_link (the URDF's fifth joint): where the original model
applies the yaw torque."""

START_Z = COLLISION_HEIGHT / 2 + 0.1
"""Published start height (0.1125 m)."""


def start_positions(n_drones: int) -> np.ndarray:
    """[N, 3] published start positions: drone i at (4 L i, 4 L i, 0.1125)."""
    i = np.arange(n_drones, dtype=np.float64)
    return np.stack([4 * ARM * i, 4 * ARM * i, np.full(n_drones, START_Z)], axis=1)


def _massless_inertial(xyz: str) -> str:
    return (
        f'<inertial><origin xyz="{xyz}"/><mass value="0"/>'
        '<inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial>'
    )


def _fixed_joint(name: str, child: str) -> str:
    return (
        f'<joint name="{name}" type="fixed"><parent link="base_link"/><child link="{child}"/>'
        '<origin xyz="0 0 0"/></joint>'
    )


def urdf_text() -> str:
    """The cf2x URDF: base link (mass, inertia, collision cylinder, a box visual), four zero-mass
    propeller links with small cylinder visuals, and a zero-mass centre-of-mass link."""
    props = ""
    for j, (x, y) in enumerate(PROP_XY):
        props += f"""
  <link name="prop{j}_link">
    {_massless_inertial(f"{x} {y} 0")}
    <visual><origin xyz="{x} {y} 0.004"/><geometry><cylinder radius="0.022" length="0.002"/></geometry>
      <material name="rotor"><color rgba="0.15 0.15 0.15 1"/></material></visual>
  </link>
  {_fixed_joint(f"prop{j}_joint", f"prop{j}_link")}"""
    collision = f'<cylinder radius="{COLLISION_RADIUS}" length="{COLLISION_HEIGHT}"/>'
    return f"""<?xml version="1.0"?>
<robot name="cf2x">
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0"/>
      <mass value="{MASS}"/>
      <inertia ixx="{IXX}" ixy="0" ixz="0" iyy="{IYY}" iyz="0" izz="{IZZ}"/>
    </inertial>
    <visual><origin xyz="0 0 0"/><geometry><box size="0.03 0.03 0.012"/></geometry>
      <material name="body"><color rgba="0.8 0.8 0.8 1"/></material></visual>
    <visual><origin xyz="0 0 0"/><geometry><box size="0.08 0.006 0.004"/></geometry>
      <material name="arm"><color rgba="0.3 0.3 0.3 1"/></material></visual>
    <visual><origin xyz="0 0 0"/><geometry><box size="0.006 0.08 0.004"/></geometry>
      <material name="arm"><color rgba="0.3 0.3 0.3 1"/></material></visual>
    <collision><origin xyz="0 0 0"/><geometry>{collision}</geometry></collision>
  </link>{props}
  <link name="center_of_mass_link">
    {_massless_inertial("0 0 0")}
  </link>
  {_fixed_joint("center_of_mass_joint", "center_of_mass_link")}
</robot>
"""


def urdf_path() -> str:
    """Path of the generated URDF: a file named by the hash of its text in the temporary directory,
    written once (atomically) and shared by all processes, so worker processes do not pile up copies."""
    text = urdf_text()
    digest = hashlib.sha1(text.encode()).hexdigest()[:12]
    path = os.path.join(tempfile.gettempdir(), f"ma2cl-cf2x-{digest}.urdf")
    if not os.path.isfile(path):
        fd, tmp = tempfile.mkstemp(prefix="ma2cl-cf2x-", suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    return path
