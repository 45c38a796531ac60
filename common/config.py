"""Typed configuration: frozen dataclasses built from plain mappings, with errors that name the field.

Every process receives its slice of the scenario as a plain mapping (TOML on disk, msgpack on the wire) and
turns it into frozen dataclasses here, so a bad value fails at the edge with the dotted field name, the value
and what is allowed, never deep inside a loop.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from typing import Any, Literal, TypeVar, get_args, get_origin, get_type_hints

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type, or out of range (exit code 2 at the edge)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}" if field else message)
        self.field = field


def check(condition: bool, field: str, message: str) -> None:
    """Raise :class:`ConfigError` for ``field`` unless ``condition`` holds."""
    if not condition:
        raise ConfigError(field, message)


def parse_toml(text: str, field: str, where: str) -> dict[str, Any]:
    """The mapping of TOML ``text``; raises :class:`ConfigError` naming ``field`` if ``where`` is not valid TOML."""
    try:
        return tomllib.loads(text)
    except (tomllib.TOMLDecodeError, RecursionError) as exc:  # tomllib recurses into nested arrays and tables
        raise ConfigError(field, f"{where} is not valid TOML: {exc}") from None


def _join(path: str, name: str | int) -> str:
    return f"{path}.{name}" if path else str(name)


def _convert(tp: Any, value: Any, path: str) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin is Literal:
        allowed = get_args(tp)
        check(value in allowed, path, f"{value!r} is not allowed (expected one of {', '.join(map(repr, allowed))})")
        return value
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        present = [a for a in args if a is not type(None)]
        if len(present) == 1:  # an optional value: its own error names the field inside it
            return _convert(present[0], value, path)
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(arg, value, path)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(path, f"{value!r} does not fit {tp}: " + "; ".join(errors))
    if origin is tuple:
        args = get_args(tp)
        check(isinstance(value, (list, tuple)), path, f"expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, _join(path, i)) for i, v in enumerate(value))
        check(len(value) == len(args), path, f"expected {len(args)} elements, got {len(value)}")
        return tuple(_convert(a, v, _join(path, i)) for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if origin in (dict, Mapping) or tp is dict:
        check(isinstance(value, Mapping), path, f"expected a table, got {value!r}")
        kt, vt = get_args(tp) or (Any, Any)
        return {_convert(kt, k, path): _convert(vt, v, _join(path, k)) for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        check(isinstance(value, Mapping), path, f"expected a table, got {value!r}")
        return build(tp, value, path)
    if tp is bool:
        check(isinstance(value, bool), path, f"expected true or false, got {value!r}")
        return value
    if tp is int:
        check(isinstance(value, int) and not isinstance(value, bool), path, f"expected an integer, got {value!r}")
        return value
    if tp is float:
        check(
            isinstance(value, (int, float)) and not isinstance(value, bool), path, f"expected a number, got {value!r}"
        )
        try:
            number = float(value)
        except OverflowError:  # an integer past the largest float (TOML integers have no bound in tomllib)
            number = math.inf
        check(math.isfinite(number), path, f"expected a finite number, got {value!r}")
        return number
    if tp is str:
        check(isinstance(value, str), path, f"expected a string, got {value!r}")
        return value
    raise ConfigError(path, f"unsupported field type {tp}")  # a programming error, named like the others


def build(cls: type[T], data: Mapping[str, Any], path: str = "") -> T:
    """Build the frozen dataclass ``cls`` from ``data``; unknown keys and bad values raise :class:`ConfigError`.

    Fields with defaults may be omitted. Dataclasses may validate further in ``__post_init__`` by raising
    :class:`ConfigError` with a field name relative to themselves; it is re-raised with the full dotted path.
    """
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(_join(path, unknown[0]), f"unknown key (allowed: {', '.join(sorted(fields))})")
    kwargs = {}
    for name, field in fields.items():
        if name in data:
            kwargs[name] = _convert(hints[name], data[name], _join(path, name))
        elif field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
            raise ConfigError(_join(path, name), "missing")
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        if path and exc.field:
            raise ConfigError(_join(path, exc.field), str(exc).split(": ", 1)[-1]) from None
        raise


def to_mapping(obj: Any) -> Any:
    """The plain (TOML/msgpack-ready) form of a configuration dataclass: the inverse of :func:`build`."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_mapping(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
    if isinstance(obj, (tuple, list)):
        return [to_mapping(v) for v in obj]
    if isinstance(obj, Mapping):
        return {str(k): to_mapping(v) for k, v in obj.items()}
    return obj
