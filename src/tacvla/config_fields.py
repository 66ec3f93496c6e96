"""Rebuilding frozen config dataclasses from JSON, checked field by field.

A config read from a checkpoint's `config.json` is untrusted input: `"cameras": "front"`
would otherwise become five cameras named f, r, o, n, t, and `action_horizon: -5` a server
whose every request fails. `config_from_dict` checks each value against the field's type
hint before the dataclass sees it and names the file, the field, what was expected and what
came. The rules, from the hints:

- `Literal[...]`: one of the listed values; `bool`, `str`: that type;
- `int`: an integer (not a bool) >= 1, since every integer of a config is a size or a count;
  a field that may be 0 says so with `field(metadata={"min": 0})`;
- `float`: a finite number (an int is accepted), >= `metadata["min"]` where given;
- `tuple[X, ...]`: a non-empty list of X; `tuple[X, Y]`: a list of exactly that length;
- a nested config dataclass: a JSON object, checked the same way.
Unknown fields are refused; missing fields take their default where the dataclass has one.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

Config = TypeVar("Config")
NON_NEGATIVE = {"min": 0}  # `field(metadata=NON_NEGATIVE)`: an int or float that may be 0


class ConfigError(ValueError):
    """A config value of the wrong type, range or choice; the message is one line."""


def config_from_dict(cls: type[Config], values: Any, source: str = "config") -> Config:
    """`cls` rebuilt from `dataclasses.asdict` output that went through JSON (lists back to
    tuples, objects back to nested dataclasses), every field checked. `source` (a file
    name) starts every error message."""
    return _build(cls, values, source, "")


def _build(cls: type[Config], values: Any, source: str, path: str) -> Config:
    if not isinstance(values, Mapping):
        raise _error(source, path or "(top level)", f"a JSON object for {cls.__name__}", values)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ConfigError(f"{source}: {cls.__name__} has no fields {unknown}")
    kwargs: dict[str, Any] = {}
    for name, field in fields.items():
        where = f"{path}{name}"
        if name not in values:
            no_default = dataclasses.MISSING
            if field.default is no_default and field.default_factory is no_default:
                raise ConfigError(f"{source}: field {where} is missing")
            continue
        kwargs[name] = _check(hints[name], values[name], field.metadata, source, where)
    try:
        return cls(**kwargs)
    except ValueError as exc:  # the dataclass's own cross-field checks
        raise ConfigError(f"{source}: {exc}") from exc


def _check(hint: Any, value: Any, metadata: Mapping[str, Any], source: str, where: str) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if dataclasses.is_dataclass(hint):
        return _build(hint, value, source, f"{where}.")  # type: ignore[arg-type]
    if origin is typing.Literal:
        if value not in args:
            raise _error(source, where, f"one of {list(args)}", value)
        return value
    if origin is tuple:
        fixed = not (len(args) == 2 and args[1] is Ellipsis)
        if not isinstance(value, list | tuple) or (fixed and len(value) != len(args)):
            count = f"{len(args)}" if fixed else "a non-empty list of"
            raise _error(source, where, f"{count} {_name(args[0])}", value)
        if not value:
            raise _error(source, where, f"a non-empty list of {_name(args[0])}", value)
        items = args if fixed else (args[0],) * len(value)
        return tuple(
            _check(h, v, metadata, source, f"{where}[{i}]")
            for i, (h, v) in enumerate(zip(items, value, strict=True))
        )
    if hint is bool or hint is str:
        if not isinstance(value, hint):
            raise _error(source, where, _name(hint), value)
        return value
    if hint is int:
        low = metadata.get("min", 1)
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise _error(source, where, f"an int >= {low}", value)
        return value
    if hint is float:
        low = metadata.get("min", -math.inf)
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if not number or not math.isfinite(value) or value < low:
            bound = "" if low == -math.inf else f" >= {low}"
            raise _error(source, where, f"a finite number{bound}", value)
        return float(value)
    raise TypeError(f"config_fields cannot check {where} of type {hint}")  # a new field kind


def _name(hint: Any) -> str:
    return getattr(hint, "__name__", str(hint))


def _error(source: str, where: str, expected: str, value: Any) -> ConfigError:
    shown = repr(value)
    shown = shown if len(shown) <= 80 else f"{shown[:77]}..."
    return ConfigError(f"{source}: field {where}: expected {expected}, got {shown}")
