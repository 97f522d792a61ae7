"""Typed, validated configuration records built from plain mappings (parsed YAML, JSON, CLI overrides).

A configuration record is a frozen dataclass. Each field may carry bounds with :func:`setting`; types come from
the annotations. :func:`from_mapping` builds a record from a mapping, recursing into nested records, and fails on
the first problem with a :class:`ConfigError` whose message names the full key path::

    config: planner.mcts.simulations must be ≥ 1, got 0
    config: planner.mcts.simulation is not a known key; accepted: c_uct, horizon, simulations, ...

Construction in code goes through the same checks (``__post_init__`` calls :func:`check_fields`), so a record
is valid however it was made. Records of other packages (``mapping.Grid``, ``mapping.CameraModel``, ...) may
be nested too: their own ``ValueError`` becomes a ``ConfigError`` naming the key.

Supported annotations: ``bool``, ``int``, ``float``, ``str``, ``Literal[...]``, ``X | None``,
``tuple[X, ...]``, ``tuple[X, Y, Z]`` and nested dataclasses. Integers are accepted where floats are expected,
never booleans where numbers are.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from typing import Any, Literal, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A bad configuration value; ``str()`` is the one-line message for the user."""

    def __init__(self, key: str, problem: str) -> None:
        super().__init__(key, problem)
        self.key = key
        self.problem = problem

    def within(self, prefix: str) -> ConfigError:
        """The same error seen from the record that holds this one under ``prefix``."""
        return ConfigError(f"{prefix}.{self.key}" if prefix and self.key else prefix or self.key, self.problem)

    def __str__(self) -> str:
        return f"config: {self.key} {self.problem}" if self.key else f"config: {self.problem}"


def setting(
    default: Any = dataclasses.MISSING,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    min_len: int | None = None,
) -> Any:
    """A dataclass field with bounds checked by :func:`check_fields` (on numbers, or on each tuple element).

    Mutable defaults are not needed: records hold tuples and frozen records only.
    """
    metadata = {"ge": ge, "gt": gt, "le": le, "lt": lt, "min_len": min_len}
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata=metadata)
    if dataclasses.is_dataclass(default):
        return dataclasses.field(default_factory=lambda: default, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    return repr(value) if isinstance(value, str) else str(value)


def _check_bounds(key: str, value: Any, meta: Mapping[str, Any]) -> None:
    if isinstance(value, tuple):
        if meta.get("min_len") is not None and len(value) < meta["min_len"]:
            raise ConfigError(key, f"needs at least {meta['min_len']} value(s), got {len(value)}")
        for v in value:
            _check_bounds(key, v, {k: m for k, m in meta.items() if k != "min_len"})
        return
    if not isinstance(value, int | float) or isinstance(value, bool):
        return
    if isinstance(value, float) and math.isnan(value):
        raise ConfigError(key, "must be a number, got nan")
    for name, op, ok in (("ge", "≥", value.__ge__), ("gt", ">", value.__gt__),
                         ("le", "≤", value.__le__), ("lt", "<", value.__lt__)):
        bound = meta.get(name)
        if bound is not None and not ok(bound):
            raise ConfigError(key, f"must be {op} {_fmt(bound)}, got {_fmt(value)}")


def check_fields(record: Any) -> None:
    """Check every field of a record against the bounds given with :func:`setting`."""
    for f in dataclasses.fields(record):
        _check_bounds(f.name, getattr(record, f.name), f.metadata)


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(_fmt(a) for a in typing.get_args(tp))
    if origin in (types.UnionType, typing.Union):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin is tuple:
        return "a list"
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string",
            type(None): "null"}.get(tp, getattr(tp, "__name__", str(tp)))


def _convert(key: str, value: Any, tp: Any, default: Any = None) -> Any:
    origin = typing.get_origin(tp)
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(key, f"must be {_type_name(tp)}, got {_fmt(value)}")
        return value
    if origin in (types.UnionType, typing.Union):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        records = [a for a in args if isinstance(a, type) and dataclasses.is_dataclass(a)]
        if isinstance(value, Mapping) and len(records) == 1:
            return _convert(key, value, records[0])  # its own errors name the key inside the record
        for arg in (a for a in args if a is not type(None)):
            try:
                return _convert(key, value, arg)
            except ConfigError:
                continue
        raise ConfigError(key, f"must be {_type_name(tp)}, got {_fmt(value)}")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(key, f"must be a list, got {_fmt(value)}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(f"{key}[{i}]", v, args[0]) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(key, f"must be a list of {len(args)} values, got {len(value)}")
        return tuple(_convert(f"{key}[{i}]", v, a) for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(key, f"must be a mapping, got {_fmt(value)}")
        if dataclasses.is_dataclass(default) and isinstance(default, tp):
            # A partial mapping changes only the keys it names.
            value = _merge(to_mapping(default), value)
        try:
            return from_mapping(tp, value)
        except ConfigError as exc:
            raise exc.within(key) from None
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, f"must be true or false, got {_fmt(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not (isinstance(value, int) or (isinstance(value, float)
                                                                       and value.is_integer())):
            raise ConfigError(key, f"must be an integer, got {_fmt(value)}")
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(key, f"must be a number, got {_fmt(value)}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"must be a string, got {_fmt(value)}")
        return value
    if tp is Any:
        return value
    raise TypeError(f"config: unsupported annotation {tp!r} for {key}")


def from_mapping(cls: type[T], data: Mapping[str, Any] | None, path: str = "") -> T:
    """Build the record ``cls`` from ``data``; missing keys keep their defaults, unknown keys are errors.

    ``path`` prefixes every key in error messages (``"planner.mcts"``).
    """
    data = {} if data is None else data
    try:
        if not isinstance(data, Mapping):
            raise ConfigError("", f"must be a mapping, got {_fmt(data)}")
        hints = typing.get_type_hints(cls)
        fields = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            if key not in fields:
                accepted = ", ".join(sorted(fields)) or "none"
                raise ConfigError(str(key), f"is not a known key; accepted: {accepted}")
            kwargs[key] = _convert(key, value, hints[key], _default(fields[key]))
            _check_bounds(key, kwargs[key], fields[key].metadata)
        missing = [n for n, f in fields.items() if n not in kwargs and f.default is dataclasses.MISSING
                   and f.default_factory is dataclasses.MISSING]
        if missing:
            raise ConfigError(missing[0], "is required")
        try:
            return cls(**kwargs)
        except ConfigError:
            raise
        except (ValueError, TypeError) as exc:
            raise ConfigError("", f"is invalid: {exc}") from None
    except ConfigError as exc:
        raise exc.within(path) from None


def _default(f: dataclasses.Field[Any]) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def to_mapping(record: Any) -> Any:
    """The plain-data form of a record (nested dicts, lists, numbers): what :func:`from_mapping` reads back."""
    if dataclasses.is_dataclass(record) and not isinstance(record, type):
        return {f.name: to_mapping(getattr(record, f.name)) for f in dataclasses.fields(record) if f.init}
    if isinstance(record, tuple | list):
        return [to_mapping(v) for v in record]
    if isinstance(record, Mapping):
        return {str(k): to_mapping(v) for k, v in record.items()}
    return record


def replace_from_mapping(record: T, overrides: Mapping[str, Any] | None, path: str = "") -> T:
    """``record`` with the keys in ``overrides`` changed (nested mappings merge into nested records)."""
    merged = _merge(to_mapping(record), overrides or {})
    return from_mapping(type(record), merged, path)


def _merge(base: dict[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in overrides.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out
