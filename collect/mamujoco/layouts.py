"""Which MaMuJoCo scenarios and agent layouts exist, and how the custom layouts group joints.

A layout either names a Gymnasium-Robotics ``agent_conf`` (its own partition is used) or lists the
joints of every agent by their Gymnasium-Robotics node labels (a custom partition over the same
joint graph). ``"Nx1"`` custom layouts give one joint to each agent, in actuator order.
"""

from __future__ import annotations

from dataclasses import dataclass

from ma2cl.core.errors import UserError

EACH_JOINT = "each_joint"
"""Marker for a custom layout with one joint per agent, agents in actuator order."""


@dataclass(frozen=True)
class Layout:
    scenario: str
    """Gymnasium-Robotics scenario name, e.g. ``HalfCheetah``."""
    name: str
    """Layout part of the id, e.g. ``6x1`` or ``9|8``."""
    groups: tuple[tuple[str, ...], ...] | str | None = None
    """None = Gymnasium-Robotics' own partition for ``name``; EACH_JOINT; or joint labels per agent."""

    @property
    def env_id(self) -> str:
        return f"mamujoco/{self.scenario}-{self.name}"

    @property
    def custom(self) -> bool:
        return self.groups is not None


_ALL = [
    Layout("HalfCheetah", "2x3"),
    Layout("HalfCheetah", "6x1"),
    # the MA2CL authors' grouping
    Layout("HalfCheetah", "3x2", (("bfoot", "bshin"), ("bthigh", "ffoot"), ("fshin", "fthigh"))),
    Layout("Ant", "2x4"),
    Layout("Ant", "4x2"),
    Layout("Ant", "8x1", EACH_JOINT),
    Layout("Walker2d", "2x3"),
    Layout("Walker2d", "6x1", EACH_JOINT),
    # hips, knees, ankles: each agent drives the mirrored pair of one joint type
    Layout(
        "Walker2d",
        "3x2",
        (("thigh_joint", "thigh_left_joint"), ("leg_joint", "leg_left_joint"), ("foot_joint", "foot_left_joint")),
    ),
    Layout("Hopper", "3x1"),
    Layout("Humanoid", "9|8"),
    Layout("Humanoid", "17x1", EACH_JOINT),
    Layout("Swimmer", "2x1"),
    Layout("ManySegmentSwimmer", "10x2"),
]

LAYOUTS: dict[str, Layout] = {layout.env_id: layout for layout in _ALL}


def parse_id(env_id: str) -> Layout:
    """``mamujoco/<Scenario>-<layout>`` -> Layout; a UserError lists the valid choices."""
    if env_id in LAYOUTS:
        return LAYOUTS[env_id]
    name = env_id.split("/", 1)[1] if "/" in env_id else env_id
    scenario, _, layout = name.partition("-")
    scenarios = sorted({la.scenario for la in _ALL})
    if scenario not in scenarios:
        raise UserError(
            f"unknown MaMuJoCo scenario '{scenario}' in environment id '{env_id}': expected "
            f"mamujoco/<Scenario>-<layout> with Scenario one of {', '.join(scenarios)}"
        )
    valid = [la.name for la in _ALL if la.scenario == scenario]
    raise UserError(
        f"unknown layout '{layout}' for {scenario} in environment id '{env_id}': expected one of "
        + ", ".join(f"mamujoco/{scenario}-{v}" for v in valid)
    )
