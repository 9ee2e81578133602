"""Job configurations: one typed dataclass per job, parsed from the command line with tyro.

Why tyro: it turns a dataclass with field docstrings into a command line where every option has
a help line and shows its default, booleans come in explicit pairs (``--flag`` / ``--no-flag``),
nested dataclasses and ``Literal`` choices are validated, and the same dataclass is what Python
callers construct. A saved ``config.json`` (every run directory has one) is loaded with
``--config PATH``; flags given after it override its values.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from ma2cl.core.errors import UserError
from ma2cl.core.jsonio import write_json

T = TypeVar("T")

CONFIG_FLAG = "--config"


def to_dict(cfg: Any) -> Any:
    """A dataclass (possibly nested) as plain JSON-able values."""
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v) for v in cfg]
    if isinstance(cfg, dict):
        return {str(k): to_dict(v) for k, v in cfg.items()}
    if isinstance(cfg, Path):
        return str(cfg)
    return cfg


def save_json(cfg: Any, path: Path) -> None:
    """Write a config dataclass to ``path`` as JSON (atomically)."""
    write_json(path, to_dict(cfg))


def from_dict(cls: type[T], data: dict, source: str = "config", missing: Any = dataclasses.MISSING) -> T:
    """Build ``cls`` from a JSON dict, checking field names and nested dataclasses.

    A config whose field types depend on one of its values (the pretraining objective's options)
    has a classmethod ``resolve_config(data, source) -> (cls, data)``: the class to build and the
    data in the current layout (configs saved by older versions). A required field absent from
    ``data`` is a UserError, or set to ``missing`` where given (``tyro.MISSING``: the command line
    must supply it)."""
    if not isinstance(data, dict):
        raise UserError(f"{source}: expected a JSON object for {cls.__name__}, got {type(data).__name__}")
    resolve = getattr(cls, "resolve_config", None)
    if resolve is not None:
        cls, data = resolve(data, source)
    hints = typing.get_type_hints(cls)
    fields = dataclasses.fields(typing.cast(Any, cls))
    names = {f.name for f in fields}
    unknown = sorted(set(data) - names)
    if unknown:
        raise UserError(f"{source}: unknown field(s) {unknown} for {cls.__name__}; expected some of {sorted(names)}")
    kwargs = {}
    for f in fields:
        if f.name not in data:
            continue
        kwargs[f.name] = _convert(hints[f.name], data[f.name], f"{source}: field '{f.name}'")
    absent = [
        f.name
        for f in fields
        if f.name not in kwargs and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    if absent and missing is dataclasses.MISSING:
        raise UserError(f"{source}: missing field(s) {absent} for {cls.__name__}")
    return cls(**kwargs, **{name: missing for name in absent})


def _convert(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        return _convert(typing.get_args(tp)[0], value, where)
    if dataclasses.is_dataclass(tp):
        return from_dict(typing.cast(Any, tp), value, where)
    if origin in (typing.Union, types.UnionType):
        if value is None:
            return None
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _convert(args[0], value, where) if len(args) == 1 else value
    if tp is Path:
        return Path(_checked(value, str, where))
    if origin is tuple:
        return tuple(_checked(value, (list, tuple), where))
    return _checked(value, tp, where) if tp in _TYPE_NAMES else value


_TYPE_NAMES: dict[Any, str] = {
    bool: "true or false",
    int: "an integer",
    float: "a number",
    str: "a string",
    (list, tuple): "a list",
}


def _checked(value: Any, tp: Any, where: str) -> Any:
    """``value`` if it has JSON type ``tp`` (a bool is not a number; an integer is a float), else a UserError."""
    ok = isinstance(value, (int, float) if tp is float else tp) and not (tp in (int, float) and isinstance(value, bool))
    if not ok:
        shown = repr(value) if len(repr(value)) <= 40 else repr(value)[:37] + "..."
        raise UserError(f"{where}: expected {_TYPE_NAMES[tp]}, got {shown} ({type(value).__name__})")
    return value


def load_json(cls: type[T], path: Path, missing: Any = dataclasses.MISSING) -> T:
    """The config ``cls`` saved as JSON in ``path`` (see ``from_dict`` for ``missing``)."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{CONFIG_FLAG} {path}: file not found (expected a config.json written by a ma2cl job)")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{CONFIG_FLAG} {path}: not valid JSON ({e})") from None
    return from_dict(cls, data, str(path), missing)


def parse(cls: type[T], args: list[str], prog: str, description: str | None = None) -> T:
    """Parse ``args`` into ``cls``; ``--config PATH`` anywhere loads defaults from a saved JSON.

    A field whose dataclass type has a ``for_command_line(args, current, job_flags)`` class method
    (the environment options, ``ma2cl.collect.options.EnvOptions``) is polymorphic: that method
    picks the instance (and so the class, e.g. the options of the family of the environment id in
    ``args``) that tyro parses the field into, so ``--help`` shows that class's options. A config
    class with a class method ``resolve_cli(args, default) -> (cls, default)`` picks the whole class
    to parse into (``ma2cl pretrain``: ``--objective`` types ``loss`` as that objective's options)."""
    import tyro

    args = list(args)
    default = None
    if CONFIG_FLAG in args:
        i = args.index(CONFIG_FLAG)
        if i + 1 >= len(args):
            raise UserError(f"{CONFIG_FLAG} needs a path to a config.json")
        default = load_json(cls, Path(args[i + 1]), missing=tyro.MISSING)  # flags may supply the rest
        del args[i : i + 2]
    resolve = getattr(cls, "resolve_cli", None)
    if resolve is not None:  # the class depends on a flag (ma2cl pretrain: --objective picks the --loss.* options)
        cls, default = resolve(args, default)
    doc = (description or (cls.__doc__ or "")).strip()
    doc += f"\n\nLoad every value from a saved run with {CONFIG_FLAG} RUN/config.json; flags override it."
    name = _polymorphic_field(cls)
    if name is not None:
        current = getattr(default, name) if default is not None else _field_default(cls, name)
        chosen = type(current).for_command_line(args, current, command_line_flags(cls))
        if default is None:  # required fields stay required
            default = cls(
                **{
                    f.name: tyro.MISSING
                    for f in dataclasses.fields(typing.cast(Any, cls))
                    if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
                }
            )
        default = dataclasses.replace(typing.cast(Any, default), **{name: chosen})
        doc += f"\nThe environment options shown are those of ENV's family ('{prog} ENV --help' for another's)."
    cfg = typing.cast(T, tyro.cli(cls, args=args, prog=prog, description=doc, default=default))
    check_finite(cfg)
    return cfg


def check_finite(cfg: Any, prefix: str = "--") -> None:
    """UserError naming the flag of the first float field of ``cfg`` (nested too) holding NaN or inf
    (``--lr nan``), unless its default is itself not finite."""
    import math

    import tyro

    hints = typing.get_type_hints(type(cfg), include_extras=True)
    for f in dataclasses.fields(cfg):
        value, tp = getattr(cfg, f.name), hints[f.name]
        marks = tp.__metadata__ if typing.get_origin(tp) is typing.Annotated else ()
        flag = prefix + f.name.replace("_", "-")
        if dataclasses.is_dataclass(value):
            check_finite(value, prefix if tyro.conf.OmitArgPrefixes in marks else flag + ".")
        elif (
            isinstance(value, float)
            and not math.isfinite(value)
            and not (isinstance(f.default, float) and not math.isfinite(f.default))
        ):
            raise UserError(f"{flag} {value}: expected a finite number")


def _polymorphic_field(cls: type) -> str | None:
    """The name of the field of ``cls`` whose type chooses its class from the command line, if any."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]) and hasattr(hints[f.name], "for_command_line"):
            return f.name
    return None


def _field_default(cls: type, name: str) -> Any:
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default


def command_line_flags(cls: type) -> dict[str, tuple[str, bool]]:
    """The command-line flags of a dataclass's own plain fields, without prefix (positional fields
    have none): ``--flag`` name -> (field name, whether the flag takes a value)."""
    import tyro

    hints = typing.get_type_hints(cls, include_extras=True)
    out: dict[str, tuple[str, bool]] = {}
    for f in dataclasses.fields(cls):
        tp, marks = hints[f.name], typing.cast(tuple[Any, ...], ())
        if typing.get_origin(tp) is typing.Annotated:
            tp, marks = typing.get_args(tp)[0], tp.__metadata__
        name = f.name.replace("_", "-")
        if any(m is tyro.conf.Positional for m in marks):
            continue
        if tp is bool:
            out[name] = out["no-" + name] = (f.name, False)
        elif not dataclasses.is_dataclass(tp):
            out[name] = (f.name, True)
    return out
