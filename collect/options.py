"""``EnvOptions``: the base of every environment family's options dataclass.

A family subclasses it next to its code (``DronesOptions`` in ``collect/drones/options.py``,
``MamujocoOptions`` in ``collect/mamujoco/options.py``) and registers the subclass in
``ma2cl.collect.registry``. A job config holds its environment as ``env: EnvOptions``; the
command line and saved configs pick the family's subclass from the environment id (the two
class methods below are what ``ma2cl.core.config.parse`` and ``from_dict`` call).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import tyro


@dataclass
class EnvOptions:
    """Which environment to build; each family's subclass adds that family's options."""

    env: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="ENV")] = "drones/flock"
    """Environment id: drones/flock, drones/leader_follower or mamujoco/<Scenario>-<layout> (the options
    below are those of its family; `ma2cl collect ENV --help` shows another family's)."""
    episode_steps: int = 0
    """Episode step limit; 0 = the family default (drones 240 = 5 s at 48 Hz, mamujoco 1000)."""

    def __post_init__(self) -> None:
        if type(self) is not EnvOptions:  # a family's options: its id, types and choices
            from ma2cl.collect.registry import check_options

            check_options(self)

    @classmethod
    def resolve_config(cls, data: dict, source: str) -> tuple[type[EnvOptions], dict]:
        """Saved options (JSON): the class of the family of their ``env`` id, and their fields."""
        from ma2cl.collect.registry import resolve_options

        return resolve_options(data, source)

    @classmethod
    def for_command_line(cls, args: list[str], current: EnvOptions, job_flags: dict) -> EnvOptions:
        """The options to parse ``args`` into: those of the family of the id in ``args`` (else of
        ``current``, the saved or default options); raises for an option of another family."""
        from ma2cl.collect.registry import options_for_command_line

        return options_for_command_line(args, current, job_flags)
