"""Environment families: the one table a simulator registers in, and ``make_env``.

A family is an id prefix (``drones``, ``mamujoco``) with its own options dataclass (a subclass of
``ma2cl.collect.options.EnvOptions``, declared next to the family's code), a builder and its ids::

    register_family("toy", ToyOptions, make=ToyEnv, ids=lambda: ["toy/line"])
    env = make_env("toy/line", length=5)       # keyword options checked as on the command line
    env = make_env(ToyOptions("toy/line", length=5))

An option of another family is an error (``--agents is an option of drones/... environments, not
of mamujoco/HalfCheetah-2x3``): on the command line (``options_for_command_line``), in Python
(``env_options``, ``make_env``) and in saved files (``options_from_json``). Built in:
``drones/flock``, ``drones/leader_follower`` (our PyBullet MAQC simulator) and
``mamujoco/<Scenario>-<layout>`` (Gymnasium-Robotics Multi-Agent MuJoCo).
"""

from __future__ import annotations

import dataclasses
import importlib
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

from ma2cl.collect.drones import options as drones_options
from ma2cl.collect.drones.options import DronesOptions
from ma2cl.collect.mamujoco.options import MamujocoOptions
from ma2cl.collect.options import EnvOptions
from ma2cl.core.config import command_line_flags, from_dict
from ma2cl.core.env import TeamEnv
from ma2cl.core.errors import UserError

__all__ = [
    "EnvFamily",
    "EnvOptions",
    "FAMILIES",
    "register_family",
    "family_of",
    "env_ids",
    "env_options",
    "options_from_json",
    "resolve_options",
    "options_for_command_line",
    "make_env",
    "EnvConfig",
    "DronesOptions",
    "MamujocoOptions",
]


@dataclass(frozen=True)
class EnvFamily:
    """One simulator family: the prefix of its ids, its options class, its builder and ids."""

    prefix: str
    options: type[EnvOptions]
    make: Callable[[Any], TeamEnv]
    """options -> TeamEnv (the options are an instance of ``options``, already checked)."""
    ids: Callable[[], list[str]]
    module: str | None = None
    """The module implementing the family, where it has one (tools look up extras there)."""

    def load_module(self):
        """The implementing module, imported (UserError if this installation lacks it)."""
        return _import_family_module(self.prefix, self.module)


def _import_family_module(prefix: str, module: str | None):
    if module is None:
        raise UserError(f"environment family '{prefix}' has no implementing module")
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name and e.name.startswith("ma2cl."):
            raise UserError(f"environment family '{prefix}' is not available in this version") from None
        raise


FAMILIES: dict[str, EnvFamily] = {}
"""id prefix -> family (``register_family`` adds to it)."""


def register_family(
    prefix: str,
    options: type[EnvOptions],
    make: Callable[[Any], TeamEnv] | None = None,
    ids: Callable[[], list[str]] | None = None,
    module: str | None = None,
) -> EnvFamily:
    """Register the environment family ``prefix/...``. ``make`` and ``ids`` default to the functions
    of that name in ``module`` (imported on first use, so a heavy simulator loads only when needed)."""
    if not prefix or "/" in prefix:
        raise ValueError(f"family prefix {prefix!r}: expected a non-empty name without '/'")
    if not (isinstance(options, type) and issubclass(options, EnvOptions) and dataclasses.is_dataclass(options)):
        raise TypeError(f"options of family '{prefix}': expected a dataclass subclassing EnvOptions, got {options!r}")
    if (make is None or ids is None) and module is None:
        raise ValueError(f"family '{prefix}': pass make and ids, or the module that defines them")
    family = EnvFamily(
        prefix,
        options,
        make or _from_module(module, "make", prefix),
        ids or _from_module(module, "ids", prefix),
        module,
    )
    FAMILIES[prefix] = family
    return family


def _from_module(module: str | None, name: str, prefix: str) -> Callable:
    def call(*args):
        return getattr(_import_family_module(prefix, module), name)(*args)

    call.__name__ = name
    return call


def family_of(env_id: str) -> EnvFamily:
    """The family of an environment id (UserError naming the known families if there is none)."""
    prefix = env_id.split("/", 1)[0] if isinstance(env_id, str) else ""
    if not isinstance(env_id, str) or "/" not in env_id or prefix not in FAMILIES:
        raise UserError(
            f"unknown environment id '{env_id}': expected one of "
            f"{', '.join(f + '/...' for f in FAMILIES)} (e.g. drones/flock, mamujoco/HalfCheetah-6x1)"
        )
    return FAMILIES[prefix]


def env_ids() -> list[str]:
    """Every environment id of every registered family (families that cannot load are skipped)."""
    out: list[str] = []
    for family in FAMILIES.values():
        try:
            out += family.ids()
        except UserError:
            pass
    return out


def option_names(options: type[EnvOptions]) -> list[str]:
    """The options of a family (its fields except the id)."""
    return [f.name for f in dataclasses.fields(options) if f.name != "env"]


def not_an_option(name: str, env_id: str, shown: str | None = None) -> UserError:
    """The error for option ``name`` that ``env_id``'s family lacks (``shown``: as the user spelled it)."""
    shown = shown or name
    owners = [f.prefix + "/..." for f in FAMILIES.values() if name in option_names(f.options)]
    if owners:
        return UserError(f"{shown} is an option of {' and '.join(owners)} environments, not of {env_id}")
    known = option_names(family_of(env_id).options)
    return UserError(f"{shown}: unknown option for {env_id}; its options are {', '.join(known)}")


def check_options(options: EnvOptions) -> None:
    """An options object must be its id's family's class, and each option of the declared type and
    among its Literal choices (what the command line checks): a UserError naming it otherwise."""
    family = family_of(options.env)
    if not isinstance(options, family.options):
        raise UserError(
            f"{options.env}: expected {family.options.__name__} (the options of {family.prefix}/...), "
            f"got {type(options).__name__}"
        )
    hints = typing.get_type_hints(type(options))
    for f in dataclasses.fields(options):
        tp, value = _unwrap(hints[f.name]), getattr(options, f.name)
        shown = "--" + f.name.replace("_", "-")
        if typing.get_origin(tp) is Literal:
            allowed = typing.get_args(tp)
            if value not in allowed:
                raise UserError(f"{shown} {value!r}: expected one of {', '.join(map(str, allowed))} ({options.env})")
        elif not _has_type(value, tp):
            raise UserError(f"{shown} {value!r}: expected {_TYPE_NAMES[tp]} ({options.env})")


_TYPE_NAMES = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}


def _has_type(value: Any, tp: Any) -> bool:
    """isinstance for the plain option types (a bool is not an int here; an int is a float)."""
    if tp in (int, float) and isinstance(value, bool):
        return False
    if tp is float:
        return isinstance(value, (int, float))
    return isinstance(value, tp) if tp in _TYPE_NAMES else True


def _unwrap(tp: Any) -> Any:
    return typing.get_args(tp)[0] if typing.get_origin(tp) is typing.Annotated else tp


def env_options(env: str = "drones/flock", **options: Any) -> EnvOptions:
    """The options of ``env``'s family with ``options`` set, checked as on the command line: an
    option of another family, an unknown one, a wrong type or a value outside its choices is a
    UserError naming it."""
    family = family_of(env)
    known = option_names(family.options)
    for name in options:
        if name not in known:
            raise not_an_option(name, env)
    return family.options(env=env, **options)


def EnvConfig(env: str = "drones/flock", **options: Any) -> EnvOptions:  # (named as the former class)
    """For code written when one flat options class served every family: the options of ``env``'s
    family, where options of other families are accepted at their defaults (as files saved then
    hold them) and are an error otherwise. New code: :func:`env_options` or the family's class."""
    return options_from_json({"env": env, **options}, "EnvConfig")


def options_from_json(data: Any, source: str = "options") -> EnvOptions:
    """Options saved as JSON (a config.json's ``env``, a dataset's ``env_options``, ``TeamSpec.options``)
    -> the options of the family of their ``env`` id (see :func:`resolve_options`)."""
    return from_dict(EnvOptions, data, source)


def resolve_options(data: dict, source: str) -> tuple[type[EnvOptions], dict]:
    """The options class of saved options ``data`` (from their ``env`` id) and the fields to build it
    from. Files written when options were shared by all families hold every family's fields: those
    of other families are dropped where they carry their defaults (a UserError otherwise)."""
    if not isinstance(data.get("env"), str):
        raise UserError(f"{source}: expected an environment id in field 'env'")
    family = family_of(data["env"])
    own = {f.name for f in dataclasses.fields(family.options)}
    for name, value in data.items():
        if name not in own and not _is_default_elsewhere(name, value):
            raise UserError(f"{source}: field '{name}': {not_an_option(name, data['env'])}")
    return family.options, {k: v for k, v in data.items() if k in own}


def _is_default_elsewhere(name: str, value: Any) -> bool:
    """Whether ``name`` is an option of some other family with default ``value``."""
    for family in FAMILIES.values():
        for f in dataclasses.fields(family.options):
            if f.name == name and f.default is not dataclasses.MISSING and f.default == value:
                return True
    return False


def make_env(env: EnvOptions | str, **options: Any) -> TeamEnv:
    """Build an environment: ``make_env(DronesOptions("drones/flock", agents=4))`` or
    ``make_env("drones/flock", agents=4)`` (keywords checked as by :func:`env_options`)."""
    if isinstance(env, str):
        env = env_options(env, **options)
    elif options:
        raise TypeError("make_env: pass keyword options with an id, not with an options object")
    check_options(env)
    return family_of(env.env).make(env)


def options_for_command_line(args: list[str], current: EnvOptions, job_flags: dict) -> EnvOptions:
    """The options a job's command line ``args`` are parsed into: those of the family of the first
    positional registered id in ``args`` (else ``current``'s family: the saved or default options,
    kept where the family is the same). A flag that is an option of another family, and not one
    of the job's (``job_flags``, from ``ma2cl.core.config.command_line_flags``), is a UserError."""
    family_flags = {prefix: command_line_flags(f.options) for prefix, f in FAMILIES.items()}
    env_id = _env_id_in_args(args, [job_flags, *family_flags.values()]) or current.env
    family = family_of(env_id)
    own = job_flags | family_flags[family.prefix]
    for token in args:
        if token == "--":
            break
        flag = token[2:].split("=", 1)[0] if token.startswith("--") else ""
        owners = [flags[flag][0] for flags in family_flags.values() if flag in flags]
        if owners and flag not in own:
            raise not_an_option(owners[0], env_id, shown="--" + flag)
    return current if type(current) is family.options else family.options(env=env_id)


def _env_id_in_args(args: list[str], flag_sets: list[dict]) -> str | None:
    """The first positional argument that is the id of a registered family (values of flags skipped)."""
    takes_value = {flag: value for flags in flag_sets for flag, (_, value) in flags.items()}
    skip = False
    for token in args:
        if token == "--":
            break
        if skip:
            skip = False
        elif token.startswith("-"):
            skip = "=" not in token and takes_value.get(token.lstrip("-"), False)
        elif "/" in token and token.split("/", 1)[0] in FAMILIES:
            return token
    return None


register_family("drones", DronesOptions, ids=drones_options.ids, module="ma2cl.collect.drones.env")
register_family("mamujoco", MamujocoOptions, module="ma2cl.collect.mamujoco.env")
