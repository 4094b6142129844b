"""The one config loader: YAML -> typed, frozen dataclasses, with errors that name file, field and reason.

A config section is a frozen dataclass whose fields carry type hints (``float``, ``int``, ``bool``, ``str``,
``Literal[...]``, ``tuple[...]``, nested dataclasses, ``X | None``). ``load_config(cls, path)`` reads a YAML
file and builds ``cls`` from it; unknown keys, missing keys, wrong types and values that a section's
``__post_init__`` rejects (via :func:`require`) all raise :class:`ConfigError`, whose message reads
``<file>: <field>: <reason>``. Command-line tools turn a ``ConfigError`` into exit code 2.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A config file (or mapping) that cannot be used: which file, which field, why."""

    def __init__(self, file: str, field: str, reason: str):
        self.file = file
        self.field = field
        self.reason = reason
        super().__init__(f"{file}: {field}: {reason}" if field else f"{file}: {reason}")


class FieldError(ValueError):
    """Raised inside ``__post_init__`` by :func:`require`; the loader adds the file and the field's path."""

    def __init__(self, field: str, reason: str):
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}")


def require(condition: bool, field: str, reason: str) -> None:
    """Validation helper for ``__post_init__``: raise :class:`FieldError` unless ``condition`` holds."""
    if not condition:
        raise FieldError(field, reason)


def read_yaml(path: str | Path) -> Any:
    """Parse a YAML file; a syntax error or unreadable file becomes a :class:`ConfigError`."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(str(path), "", f"cannot read file ({exc.strerror or exc})") from exc
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        raise ConfigError(str(path), "", f"invalid YAML ({where}{getattr(exc, 'problem', exc)})") from exc


def load_config(cls: type[T], path: str | Path, section: str | None = None) -> T:
    """Load ``cls`` from the YAML file ``path`` (optionally from its top-level key ``section``)."""
    data = read_yaml(path)
    if section is not None:
        if not isinstance(data, Mapping) or section not in data:
            raise ConfigError(str(path), section, "missing section")
        data = data[section]
    return from_mapping(cls, data, file=str(path), prefix=section or "")


def from_mapping(cls: type[T], data: Any, *, file: str = "<mapping>", prefix: str = "") -> T:
    """Build the dataclass ``cls`` from plain data (as parsed from YAML), validating everything."""
    try:
        return _build(cls, data, prefix)
    except FieldError as exc:
        raise ConfigError(file, exc.field, exc.reason) from None


def to_mapping(obj: Any) -> Any:
    """Plain-data form of a config dataclass (tuples become lists), suitable for YAML or JSON."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_mapping(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_mapping(v) for v in obj]
    return obj


def _join(prefix: str, name: str | int) -> str:
    if isinstance(name, int):
        return f"{prefix}[{name}]"
    return f"{prefix}.{name}" if prefix else name


def _build(cls: type, data: Any, prefix: str) -> Any:
    if not isinstance(data, Mapping):
        raise FieldError(prefix or "<top>", f"expected a mapping, got {_describe(data)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(map(str, data)) - set(fields))
    if unknown:
        raise FieldError(_join(prefix, unknown[0]), f"unknown key (allowed: {', '.join(fields)})")
    kwargs = {}
    for name, field in fields.items():
        path = _join(prefix, name)
        if name in data:
            kwargs[name] = _coerce(hints[name], data[name], path)
        elif field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
            raise FieldError(path, "missing required key")
    try:
        return cls(**kwargs)
    except FieldError as exc:
        # __post_init__ names fields relative to its own section.
        raise FieldError(_join(prefix, exc.field), exc.reason) from None


def _coerce(tp: Any, value: Any, path: str) -> Any:
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        options = get_args(tp)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _coerce(option, value, path)
            except FieldError as exc:
                errors.append(exc.reason)
        raise FieldError(path, " or ".join(errors))
    if origin is Literal:
        allowed = get_args(tp)
        if value not in allowed:
            raise FieldError(path, f"must be one of {', '.join(map(repr, allowed))}, got {value!r}")
        return value
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, list | tuple):
            raise FieldError(path, f"expected a list, got {_describe(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, _join(path, i)) for i, v in enumerate(value))
        if len(value) != len(args):
            raise FieldError(path, f"expected a list of {len(args)} values, got {len(value)}")
        return tuple(_coerce(a, v, _join(path, i)) for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, path)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise FieldError(path, f"expected a number, got {_describe(value)}")
        if not math.isfinite(value):
            raise FieldError(path, f"must be finite, got {value}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise FieldError(path, f"expected an integer, got {_describe(value)}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise FieldError(path, f"expected true or false, got {_describe(value)}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise FieldError(path, f"expected a string, got {_describe(value)}")
        return value
    if tp is Any:
        return value
    raise TypeError(f"config field {path}: unsupported annotation {tp!r}")


def _describe(value: Any) -> str:
    if value is None:
        return "nothing (null)"
    if isinstance(value, Mapping):
        return "a mapping"
    if isinstance(value, list | tuple):
        return "a list"
    return f"{type(value).__name__} {value!r}"
