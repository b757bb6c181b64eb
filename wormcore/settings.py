"""Settings types declared once as frozen dataclasses, loaded from YAML, every error a key path.

A component declares its settings as a frozen dataclass deriving from :class:`Section`, with
:func:`spec` as each field's ``metadata`` (help, ``low``/``high`` and whether they are open,
``unit``, ``choices``, ``expected``, ``octal``, ``nonempty``). A generic loader walks the type
hints (int, float, bool, str, ``Literal``, ``X | None``, tuples, ``dict[int, ...]``, nested
dataclasses), so a section is checked everywhere the same way:

- every error is one line naming the key path and what was expected
  (``config key loop.period_s: expected a positive number of seconds, got 'fast'``); with the
  YAML text at hand :func:`located` adds the file and line;
- unknown keys are errors with the closest known key:
  ``unknown key grip.treshold_ma (did you mean grip.current_threshold_ma?)``;
- ints are accepted for floats, bools never for numbers, non-finite numbers never;
- duplicate keys in one mapping are errors (plain YAML silently keeps the last one), and
  ``1e-4`` is a number, as in YAML 1.2 (YAML 1.1 reads it as a string): :class:`YamlLoader`.

A section checks its own ranges on construction from the metadata, then its own cross-field
rules (:meth:`Section._check`), raising :class:`KeyPathError` with the key relative to the
section; the loader prefixes the section's own path. Only the standard library and PyYAML.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import os
import re
import types
import typing
from collections.abc import Hashable, Iterable, Mapping
from pathlib import Path
from typing import Any, Final, Literal

import yaml

from wormcore.errors import ConfigError

__all__ = [
    "KeyPathError",
    "Part",
    "Parts",
    "Section",
    "YamlLoader",
    "as_plain",
    "dotted",
    "known_keys",
    "line_of",
    "load_dataclass",
    "load_value",
    "located",
    "read_yaml_file",
    "replaced",
    "show",
    "spec",
    "yaml_fields",
]

Part = str | int
Parts = tuple[Part, ...]


# ---------------------------------------------------------------------------------------------
# Errors with a key path


class KeyPathError(ValueError):
    """A value a section cannot take, with its key path relative to where it was raised."""

    def __init__(self, parts: Parts, message: str, *, unknown: bool = False) -> None:
        self.parts = parts
        self.message = message
        self.unknown = unknown
        super().__init__(self.render())

    def under(self, *prefix: Part) -> KeyPathError:
        return KeyPathError((*prefix, *self.parts), self.message, unknown=self.unknown)

    def render(self) -> str:
        if not self.parts:
            return self.message
        key = dotted(self.parts)
        if self.unknown:
            return f"unknown key {key} ({self.message})"
        return f"config key {key}: {self.message}"


def dotted(parts: Iterable[Part]) -> str:
    """A key path as written in messages: ``robot.servo_ids[2][3]``."""
    out = ""
    for part in parts:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else part
    return out


def show(value: object, limit: int = 60) -> str:
    """A value as a user wrote it (YAML spelling for null and booleans), kept short."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int) and value.bit_length() > 64:
        return f"an integer of {value.bit_length()} bits"
    if isinstance(value, list | tuple):
        items = ", ".join(show(v, 20) for v in value[:6])
        text = f"[{items}{', ...' if len(value) > 6 else ''}]"
    elif isinstance(value, Mapping):
        keys = ", ".join(show(k, 20) for k in list(value)[:6])
        text = f"a mapping ({keys}{', ...' if len(value) > 6 else ''})"
    else:
        text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ---------------------------------------------------------------------------------------------
# Field metadata: ranges, units and help, the one description of each key


def spec(
    help_text: str,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    unit: str | None = None,
    choices: tuple[object, ...] | None = None,
    expected: str | None = None,
    octal: bool = False,
    nonempty: bool = False,
) -> dict[str, Any]:
    """The ``metadata`` of a settings field (see the module docstring)."""
    meta: dict[str, Any] = {"help": help_text}
    if low is not None:
        meta["min"] = low
        meta["exclusive_min"] = low_open
    if high is not None:
        meta["max"] = high
        meta["exclusive_max"] = high_open
    for key, value in (("unit", unit), ("choices", choices), ("expected", expected)):
        if value is not None:
            meta[key] = value
    if octal:
        meta["octal"] = True
    if nonempty:
        meta["nonempty"] = True
    return meta


_UNIT_WORDS: Final[Mapping[str, str]] = {
    "s": "seconds",
    "mA": "mA",
    "mm": "mm",
    "deg": "degrees",
    "deg/s": "degrees per second",
    "Hz": "Hz",
    "N": "newtons",
}
#: Units read off a field name's suffix when its metadata gives none (names carry their units).
_UNIT_SUFFIXES: Final = (
    ("_deg_per_s", "deg/s"),
    ("_s", "s"),
    ("_ma", "mA"),
    ("_mm", "mm"),
    ("_deg", "deg"),
    ("_hz", "Hz"),
    ("_n", "N"),
)


def _unit_of(name: str, meta: Mapping[str, Any]) -> str | None:
    unit = meta.get("unit")
    if unit is None:
        unit = next((u for suffix, u in _UNIT_SUFFIXES if name.endswith(suffix)), None)
    return None if unit is None else _UNIT_WORDS.get(unit, unit)


def _strip_optional(tp: Any) -> Any:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(inner) == 1:
            return inner[0]
    return tp


def _describe(tp: Any, meta: Mapping[str, Any], name: str) -> str:
    """What a key expects, e.g. "a positive number of seconds" or "one of 'hold', 'relax'"."""
    if "expected" in meta:
        return str(meta["expected"])
    tp = _strip_optional(tp)
    if "choices" in meta:
        return "one of " + ", ".join(show(c) for c in meta["choices"])
    if tp is bool:
        return "true or false"
    if tp is int or tp is float:
        return _describe_number(tp, meta, name)
    if tp is str:
        return "a non-empty string" if meta.get("nonempty") else "a string"
    origin = typing.get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(show(c) for c in typing.get_args(tp))
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return "a list"
        return f"a list of {len(args)} values"
    if origin is dict or (isinstance(tp, type) and dataclasses.is_dataclass(tp)):
        return "a mapping"
    return repr(tp)


def _describe_number(tp: type, meta: Mapping[str, Any], name: str) -> str:
    unit = _unit_of(name, meta) if tp is float else None
    low, high = meta.get("min"), meta.get("max")
    low_open, high_open = meta.get("exclusive_min", False), meta.get("exclusive_max", False)
    noun = "integer" if tp is int else "number"
    positive = high is None and (
        (low == 0 and low_open) or (tp is int and low == 1 and not low_open)
    )
    text = f"a positive {noun}" if positive else ("an integer" if tp is int else "a number")
    if unit:
        text += f" of {unit}"
    if positive:
        return text
    if low is not None and high is not None:
        if not low_open and not high_open:
            return f"{text} in {low:g}..{high:g}"
        return (
            f"{text} {'>' if low_open else '>='} {low:g} and {'<' if high_open else '<='} {high:g}"
        )
    if low is not None:
        return f"{text} {'>' if low_open else '>='} {low:g}"
    if high is not None:
        return f"{text} {'<' if high_open else '<='} {high:g}"
    return text


def _acceptable(value: object, meta: Mapping[str, Any]) -> bool:
    """Whether a value of the right type is within its field's range (``metadata``)."""
    if "choices" in meta and not any(
        type(value) is type(c) and value == c for c in meta["choices"]
    ):
        return False
    if "min" in meta or "max" in meta:
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or (isinstance(value, float) and math.isnan(value))
        ):
            return False
        if "min" in meta and not (
            value > meta["min"] if meta["exclusive_min"] else value >= meta["min"]
        ):
            return False
        if "max" in meta and not (
            value < meta["max"] if meta["exclusive_max"] else value <= meta["max"]
        ):
            return False
    nonempty = isinstance(value, str) and value and "\0" not in value
    return bool(nonempty) or not meta.get("nonempty")


_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    hints = _HINTS.get(cls)
    if hints is None:
        hints = _HINTS[cls] = typing.get_type_hints(cls)
    return hints


def yaml_fields(cls: type) -> tuple[dataclasses.Field[Any], ...]:
    """The fields of a section that are YAML keys (not those marked ``internal``)."""
    return tuple(
        f for f in dataclasses.fields(cls) if f.init and not f.metadata.get("internal", False)
    )


class Section:
    """Base of the settings sections: range checks from the metadata, then the section's own."""

    def __post_init__(self) -> None:
        hints = _hints(type(self))
        for f in yaml_fields(type(self)):
            value = getattr(self, f.name)
            if value is not None and not _acceptable(value, f.metadata):
                expected = _describe(hints[f.name], f.metadata, f.name)
                raise KeyPathError((f.name,), f"expected {expected}, got {show(value)}")
        self._check()

    def _check(self) -> None:
        """Cross-field rules of the section; raise :class:`KeyPathError` naming the key."""


# ---------------------------------------------------------------------------------------------
# The generic loader


def load_value(tp: Any, value: object, parts: Parts, meta: Mapping[str, Any], root: type) -> Any:
    """``value`` (parsed YAML) as type ``tp``, or a :class:`KeyPathError` naming ``parts``.

    ``root`` is the settings type ``parts`` start from: an unknown key's hint searches it.
    """
    name = next((p for p in reversed(parts) if isinstance(p, str)), "")
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)

    def wrong() -> KeyPathError:
        return KeyPathError(parts, f"expected {_describe(tp, meta, name)}, got {show(value)}")

    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = _strip_optional(tp)
        if inner is tp:
            raise TypeError(f"config schema: unsupported union {tp!r} at {dotted(parts)}")
        return load_value(inner, value, parts, meta, root)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return load_dataclass(tp, value, parts, root=root)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise wrong()
    if tp is int:
        if meta.get("octal") and isinstance(value, str):
            digits = value.strip().lower().removeprefix("0o")
            if digits and all(c in "01234567" for c in digits):
                return int(digits, 8)
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise wrong()
    if tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            try:
                number = float(value)
            except OverflowError:
                raise wrong() from None
            if math.isfinite(number):
                return number
        raise wrong()
    if tp is str:
        if isinstance(value, str):
            return value
        raise wrong()
    if origin is Literal:
        for choice in args:
            if type(value) is type(choice) and value == choice:
                return choice
        problem = wrong()
        if isinstance(value, str):
            words = {str(c).lower(): str(c) for c in args}
            close = difflib.get_close_matches(value.lower(), list(words), n=1)
            if close:
                problem = KeyPathError(
                    parts, f"{problem.message} (did you mean {words[close[0]]!r}?)"
                )
        raise problem
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise wrong()
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(
                load_value(args[0], item, (*parts, i), {}, root) for i, item in enumerate(value)
            )
        if len(value) != len(args):
            raise KeyPathError(
                parts, f"expected a list of {len(args)} values, got {len(value)}: {show(value)}"
            )
        return tuple(
            load_value(a, item, (*parts, i), {}, root)
            for i, (a, item) in enumerate(zip(args, value, strict=True))
        )
    if origin is dict:
        return _load_dict(args[0], args[1], value, parts, root)
    raise TypeError(f"config schema: unsupported type {tp!r} at {dotted(parts)}")


def _load_dict(
    key_tp: Any, value_tp: Any, value: object, parts: Parts, root: type
) -> dict[Any, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise KeyPathError(parts, f"expected a mapping, got {show(value)}")
    if key_tp is not int:
        raise TypeError(f"config schema: unsupported key type {key_tp!r} at {dotted(parts)}")
    out: dict[Any, Any] = {}
    for raw_key, item in value.items():
        key_parts = (*parts, raw_key if isinstance(raw_key, str) else show(raw_key))
        if isinstance(raw_key, str) and re.fullmatch(r"\s*[+-]?[0-9]{1,18}\s*", raw_key):
            key = int(raw_key)  # JSON (and as_plain) spell integer keys as strings
        elif isinstance(raw_key, int) and not isinstance(raw_key, bool):
            key = raw_key
        else:
            raise KeyPathError(key_parts, f"expected an integer key, got {show(raw_key)}")
        key_parts = (*parts, str(key))
        if key in out:
            raise KeyPathError(key_parts, f"given twice (once as {show(raw_key)})")
        out[key] = load_value(value_tp, item, key_parts, {}, root)
    return out


def load_dataclass(cls: type, value: object, parts: Parts = (), *, root: type | None = None) -> Any:
    """A settings dataclass from parsed YAML at key path ``parts`` (``None``: its defaults).

    ``root`` is the type ``parts`` start from (``cls`` itself when not given).
    """
    root = cls if root is None else root
    if value is None:
        value = {}  # a section with every key commented out
    if not isinstance(value, Mapping):
        keys = ", ".join(f.name for f in yaml_fields(cls))
        raise KeyPathError(parts, f"expected a mapping with keys such as {keys}, got {show(value)}")
    by_name = {f.name: f for f in yaml_fields(cls)}
    hints = _hints(cls)
    kwargs: dict[str, Any] = {}
    for key, item in value.items():
        known = by_name.get(key) if isinstance(key, str) else None
        if known is None:
            raise _unknown_key(cls, parts, key, root)
        kwargs[known.name] = load_value(
            hints[known.name], item, (*parts, known.name), known.metadata, root
        )
    try:
        return cls(**kwargs)
    except KeyPathError as exc:
        raise exc.under(*parts) from None
    except ValueError as exc:  # e.g. wormcore.params dataclasses check themselves
        raise KeyPathError(parts, str(exc)) from None


def _unknown_key(cls: type, parts: Parts, key: object, root: type) -> KeyPathError:
    name = key if isinstance(key, str) else show(key)
    siblings = [f.name for f in yaml_fields(cls)]
    close = difflib.get_close_matches(name, siblings, n=1, cutoff=0.6)
    if close:
        hint = f"did you mean {dotted((*parts, close[0]))}?"
    else:
        elsewhere = [k for k in known_keys(root) if k.rsplit(".", 1)[-1] == name]
        if elsewhere:
            hint = f"did you mean {elsewhere[0]}?"
        else:
            where = f" of {dotted(parts)}" if parts else ""
            hint = f"known keys{where}: {', '.join(siblings)}"
    return KeyPathError((*parts, name), hint, unknown=True)


@functools.cache
def known_keys(root: type) -> tuple[str, ...]:
    """Every key path of a settings type, e.g. ``grip.current_threshold_ma``, in schema order.

    Mappings keyed by the user (``robot.calibration``) appear as one key.
    """

    def walk(cls: type, parts: Parts) -> Iterable[str]:
        hints = _hints(cls)
        for f in yaml_fields(cls):
            tp = _strip_optional(hints[f.name])
            if isinstance(tp, type) and dataclasses.is_dataclass(tp):
                yield from walk(tp, (*parts, f.name))
            else:
                yield dotted((*parts, f.name))

    return tuple(walk(root, ()))


def replaced(section: Any, name: str, **changes: Any) -> Any:
    """``dataclasses.replace`` on the section at key ``name``, its errors under that key."""
    try:
        return dataclasses.replace(section, **changes)
    except KeyPathError as exc:
        raise exc.under(name) from None


def as_plain(value: object, meta: Mapping[str, Any] | None = None) -> Any:
    """Settings as plain JSON-able data (string keys, lists, octal fields as "0660")."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {
            f.name: as_plain(getattr(value, f.name), f.metadata) for f in yaml_fields(type(value))
        }
    if isinstance(value, tuple | list):
        return [as_plain(item) for item in value]
    if isinstance(value, Mapping):
        return {str(key): as_plain(item) for key, item in value.items()}
    if meta is not None and meta.get("octal") and isinstance(value, int):
        return f"{value:04o}"
    return value


# ---------------------------------------------------------------------------------------------
# Reading YAML files


class YamlLoader(yaml.SafeLoader):
    """SafeLoader that refuses duplicate keys and reads ``1e-4`` as a number (as YAML 1.2)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Hashable, Any]:
        seen: set[tuple[str, str]] = set()
        for key_node, _ in node.value:
            if not isinstance(key_node, yaml.ScalarNode) or key_node.tag.endswith(":merge"):
                continue
            ident = (key_node.tag, key_node.value)
            if ident in seen:
                raise yaml.constructor.ConstructorError(
                    "while constructing a mapping",
                    node.start_mark,
                    f"found duplicate key {key_node.value!r}",
                    key_node.start_mark,
                )
            seen.add(ident)
        return super().construct_mapping(node, deep)


YamlLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?[0-9][0-9_]*(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def line_of(text: str, parts: Parts) -> int | None:
    """Line (1-based) of the deepest key of ``parts`` found in the YAML text."""
    try:
        node = yaml.compose(text, Loader=YamlLoader)
    except (yaml.YAMLError, ValueError, RecursionError):
        return None
    line: int | None = None
    for part in parts:
        if isinstance(node, yaml.MappingNode):
            for key_node, value_node in node.value:
                if isinstance(key_node, yaml.ScalarNode) and key_node.value == str(part):
                    line, node = key_node.start_mark.line + 1, value_node
                    break
            else:
                break
        elif isinstance(node, yaml.SequenceNode) and isinstance(part, int):
            if part >= len(node.value):
                break
            node = node.value[part]
            line = node.start_mark.line + 1
        else:
            break
    return line


def located(exc: KeyPathError, source: str | None, text: str | None) -> ConfigError:
    """The one-line ConfigError of ``exc``: ``FILE:LINE: ...`` (or ``FILE: ...``) when known."""
    line = line_of(text, exc.parts) if text is not None and exc.parts else None
    where = f"{source}:{line}: " if line is not None else (f"{source}: " if source else "")
    return ConfigError(f"{where}{exc.render()}")


def _yaml_error(name: str, exc: yaml.YAMLError) -> ConfigError:
    if isinstance(exc, yaml.MarkedYAMLError):
        mark = exc.problem_mark or exc.context_mark
        where = f"{name}:{mark.line + 1}:{mark.column + 1}" if mark is not None else name
        problem = exc.problem or exc.context or "unreadable"
        context = ""
        if exc.context and exc.problem and exc.context_mark is not None:
            context = f" ({exc.context} at line {exc.context_mark.line + 1})"
        return ConfigError(f"{where}: invalid YAML: {problem}{context}")
    return ConfigError(f"{name}: invalid YAML: {' '.join(str(exc).split())}")


def read_yaml_file(path: str | os.PathLike[str]) -> tuple[object, str]:
    """The parsed YAML of a file and its text; every problem one :class:`ConfigError` line.

    The line starts with the file name (and line and column where they are known).
    """
    name = os.fspath(path)
    try:
        raw = Path(name).read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"config file {name} not found") from None
    except IsADirectoryError:
        raise ConfigError(f"config file {name} is a directory, not a file") from None
    except OSError as exc:
        raise ConfigError(f"cannot read config file {name}: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{name}: not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    try:
        data = yaml.load(text, Loader=YamlLoader)
    except yaml.YAMLError as exc:
        raise _yaml_error(name, exc) from None
    except RecursionError:
        raise ConfigError(f"{name}: invalid YAML: nested too deeply") from None
    except ValueError as exc:  # e.g. an integer beyond Python's digit limit
        raise ConfigError(f"{name}: invalid YAML: {exc}") from None
    return data, text
