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
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(to_dict(cfg), indent=2, sort_keys=False) + "\n")
    tmp.replace(path)


def from_dict(cls: type[T], data: dict, source: str = "config") -> T:
    """Build ``cls`` from a JSON dict, checking field names and nested dataclasses."""
    if not isinstance(data, dict):
        raise UserError(f"{source}: expected a JSON object for {cls.__name__}, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise UserError(f"{source}: unknown field(s) {unknown} for {cls.__name__}; expected some of {sorted(names)}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        kwargs[f.name] = _convert(hints[f.name], data[f.name], f"{source}: field '{f.name}'")
    return cls(**kwargs)


def _convert(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        return _convert(typing.get_args(tp)[0], value, where)
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, where)
    if origin in (typing.Union, types.UnionType):
        if value is None:
            return None
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _convert(args[0], value, where) if len(args) == 1 else value
    if tp is Path:
        return Path(value)
    if origin is tuple:
        return tuple(value)
    return value


def load_json(cls: type[T], path: Path) -> T:
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{CONFIG_FLAG} {path}: file not found (expected a config.json written by a ma2cl job)")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise UserError(f"{CONFIG_FLAG} {path}: not valid JSON ({e})") from None
    return from_dict(cls, data, str(path))


def parse(cls: type[T], args: list[str], prog: str, description: str | None = None) -> T:
    """Parse ``args`` into ``cls``; ``--config PATH`` anywhere loads defaults from a saved JSON."""
    import tyro

    args = list(args)
    default = None
    if CONFIG_FLAG in args:
        i = args.index(CONFIG_FLAG)
        if i + 1 >= len(args):
            raise UserError(f"{CONFIG_FLAG} needs a path to a config.json")
        default = load_json(cls, Path(args[i + 1]))
        del args[i : i + 2]
    doc = (description or (cls.__doc__ or "")).strip()
    doc += f"\n\nLoad every value from a saved run with {CONFIG_FLAG} RUN/config.json; flags override it."
    return tyro.cli(cls, args=args, prog=prog, description=doc, default=default)
