"""The onboard's own small config loader: YAML files -> typed, frozen dataclasses, errors naming file and field.

The drone computer installs with numpy, filterpy, eclipse-zenoh and pymavlink only, so this module reads
the subset of YAML our config files use without PyYAML: block mappings by indentation, ``key: value``
scalars (numbers, ``true``/``false``, ``null``, plain or quoted strings), flow lists ``[1, [2, 3]]``,
``- item`` block lists of scalars, and ``#`` comments. A file outside that subset fails with its line.
(tests/test_onboard_config.py checks that every config the onboard reads parses exactly as PyYAML parses it.)

The dataclass side mirrors ``planners.config`` (which onboard may not import): fields typed ``float``,
``int``, ``bool``, ``str``, ``tuple[...]``, nested dataclasses or ``X | None``; ``__post_init__`` validates
with :func:`require`; every failure is a :class:`ConfigError` reading ``<file>: <field>: <reason>``.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar, get_args, get_origin

T = TypeVar("T")


def config_dir() -> Path:
    """Where the onboard's own config files live (``onboard.yaml``, ``vehicles/*.yaml``, ``zenoh/peer.json5``).

    In a checkout of the repository that is its ``configs/`` (the one source of truth, next to ``onboard/``);
    in the drone computer's install (the wheel of ``python -m tools.build_onboard``, which holds ``onboard/``
    alone) it is the copy packaged with it, ``onboard/_configs/``. The copy exists only inside the wheel.
    """
    here = Path(__file__).resolve().parent
    repo = here.parent / "configs"
    return repo if (repo / "onboard.yaml").is_file() else here / "_configs"


CONFIG_DIR = config_dir()


class ConfigError(ValueError):
    """A config that cannot be used: which file, which field, why (command lines exit with code 2)."""

    def __init__(self, file: str, field: str, reason: str):
        self.file, self.field, self.reason = file, field, reason
        super().__init__(f"{file}: {field}: {reason}" if field else f"{file}: {reason}")


class FieldError(ValueError):
    """Raised by :func:`require` inside ``__post_init__``; the loader adds file and field path."""

    def __init__(self, field: str, reason: str):
        self.field, self.reason = field, reason
        super().__init__(f"{field}: {reason}")


def require(condition: bool, field: str, reason: str) -> None:
    if not condition:
        raise FieldError(field, reason)


# ----------------------------------------------------------------------------------------------- YAML subset
_NUMBER = re.compile(r"^[-+]?(\d+\.?\d*([eE][-+]?\d+)?|\.\d+([eE][-+]?\d+)?)$")


def _strip_comment(line: str) -> str:
    out, quote = [], None
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1] in " \t"):
            break
        out.append(ch)
    return "".join(out).rstrip()


def _scalar(text: str, where: str) -> Any:
    text = text.strip()
    if text in ("", "null", "~"):
        return None
    if text == "true":
        return True
    if text == "false":
        return False
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "\"'":
        return text[1:-1]
    if _NUMBER.match(text):
        value = float(text)
        return int(text) if re.match(r"^[-+]?\d+$", text) else value
    if text[0] in "[{":
        return _flow(text, where)
    return text


def _flow(text: str, where: str) -> Any:
    """A flow list ``[a, [b, c]]`` (flow mappings are outside the subset)."""
    pos = 0

    def parse() -> Any:
        nonlocal pos
        if text[pos] == "[":
            pos += 1
            items = []
            while True:
                while pos < len(text) and text[pos] == " ":
                    pos += 1
                if pos >= len(text):
                    raise ValueError(f"{where}: unterminated list")
                if text[pos] == "]":
                    pos += 1
                    return items
                items.append(parse())
                while pos < len(text) and text[pos] == " ":
                    pos += 1
                if pos < len(text) and text[pos] == ",":
                    pos += 1
        if text[pos] == "{":
            raise ValueError(f"{where}: flow mappings {{...}} are not supported here; use a block mapping")
        start = pos
        while pos < len(text) and text[pos] not in ",]":
            pos += 1
        return _scalar(text[start:pos], where)

    value = parse()
    if text[pos:].strip():
        raise ValueError(f"{where}: unexpected text after the list: {text[pos:]!r}")
    return value


def parse_yaml_subset(text: str, source: str = "<text>") -> Any:
    """Parse the YAML subset described in the module docstring; ``ValueError`` names the line."""
    lines = []
    for number, raw in enumerate(text.splitlines(), 1):
        if "\t" in raw[: len(raw) - len(raw.lstrip())]:
            raise ValueError(f"{source}: line {number}: tabs in indentation")
        line = _strip_comment(raw)
        if line.strip():
            lines.append((number, len(line) - len(line.lstrip()), line.strip()))
    if not lines:
        return None
    value, end = _block(lines, 0, lines[0][1], source)
    if end != len(lines):
        raise ValueError(f"{source}: line {lines[end][0]}: unexpected indentation")
    return value


def _block(lines, i: int, indent: int, source: str) -> tuple[Any, int]:
    if lines[i][2].startswith("- ") or lines[i][2] == "-":
        items = []
        while i < len(lines) and lines[i][1] == indent and (lines[i][2].startswith("- ") or lines[i][2] == "-"):
            items.append(_scalar(lines[i][2][1:], f"{source}: line {lines[i][0]}"))
            i += 1
        return items, i
    out: dict[str, Any] = {}
    while i < len(lines) and lines[i][1] == indent:
        number, _, content = lines[i]
        where = f"{source}: line {number}"
        key, sep, rest = content.partition(":")
        if not sep or (rest and not rest.startswith(" ")):
            raise ValueError(f"{where}: expected 'key: value'")
        key = key.strip().strip("\"'")
        if key in out:
            raise ValueError(f"{where}: duplicate key {key!r}")
        i += 1
        if rest.strip():
            out[key] = _scalar(rest, where)
        elif i < len(lines) and lines[i][1] > indent:
            out[key], i = _block(lines, i, lines[i][1], source)
        elif i < len(lines) and lines[i][1] == indent and lines[i][2].startswith("-"):
            out[key], i = _block(lines, i, indent, source)
        else:
            out[key] = None
    return out, i


def read_config_file(path: str | Path) -> Any:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(str(path), "", f"cannot read file ({exc.strerror or exc})") from exc
    try:
        return parse_yaml_subset(text, str(path))
    except ValueError as exc:
        raise ConfigError(str(path), "", str(exc).removeprefix(f"{path}: ")) from exc


# ----------------------------------------------------------------------------------------------- dataclasses
def load(cls: type[T], path: str | Path, section: str | None = None) -> T:
    """Load ``cls`` from the file ``path`` (optionally its top-level key ``section``)."""
    data = read_config_file(path)
    if section is not None:
        if not isinstance(data, Mapping) or section not in data:
            raise ConfigError(str(path), section, "missing section")
        data = data[section]
    return from_mapping(cls, data, file=str(path), prefix=section or "")


def from_mapping(cls: type[T], data: Any, *, file: str = "<mapping>", prefix: str = "") -> T:
    try:
        return _build(cls, data, prefix)
    except FieldError as exc:
        raise ConfigError(file, exc.field, exc.reason) from None


def resolve(kind: str, name_or_path: str | Path) -> Path:
    """A config file: an existing path, or a shipped name ``configs/<kind>/<name>.yaml``."""
    text = str(name_or_path)
    candidate = Path(text).expanduser()
    if candidate.is_file():
        return candidate.resolve()
    if candidate.suffix in (".yaml", ".yml") or "/" in text:
        raise FileNotFoundError(f"{kind} file not found: {text}")
    shipped = CONFIG_DIR / kind / f"{text}.yaml"
    if shipped.is_file():
        return shipped
    names = ", ".join(sorted(p.stem for p in (CONFIG_DIR / kind).glob("*.yaml"))) or "none"
    raise FileNotFoundError(f"no {kind} named {text!r} (shipped: {names}; or give a path to a .yaml file)")


def _join(prefix: str, name: str | int) -> str:
    if isinstance(name, int):
        return f"{prefix}[{name}]"
    return f"{prefix}.{name}" if prefix else name


def _build(cls: type, data: Any, prefix: str) -> Any:
    if not isinstance(data, Mapping):
        raise FieldError(prefix or "<top>", f"expected a mapping, got {type(data).__name__}")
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
        raise FieldError(_join(prefix, exc.field), exc.reason) from None


def _coerce(tp: Any, value: Any, path: str) -> Any:
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        options = get_args(tp)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is not type(None):
                try:
                    return _coerce(option, value, path)
                except FieldError as exc:
                    errors.append(exc.reason)
        raise FieldError(path, " or ".join(errors))
    if origin is typing.Literal:
        if value not in get_args(tp):
            raise FieldError(path, f"must be one of {', '.join(map(repr, get_args(tp)))}, got {value!r}")
        return value
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, list | tuple):
            raise FieldError(path, f"expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, _join(path, i)) for i, v in enumerate(value))
        if len(value) != len(args):
            raise FieldError(path, f"expected a list of {len(args)} values, got {len(value)}")
        return tuple(_coerce(a, v, _join(path, i)) for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, path)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise FieldError(path, f"expected a number, got {value!r}")
        if not math.isfinite(value):
            raise FieldError(path, f"must be finite, got {value}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise FieldError(path, f"expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise FieldError(path, f"expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise FieldError(path, f"expected a string, got {value!r}")
        return value
    raise TypeError(f"config field {path}: unsupported annotation {tp!r}")
