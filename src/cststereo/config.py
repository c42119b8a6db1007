"""Typed, frozen dataclass configs: building from dicts with unknown keys rejected, and presets.

Every config in the package is a frozen dataclass; use :func:`from_dict` to build one from
user input (JSON, CLI ``--set key=value``) so that a typo is an error listing the allowed keys.
"""
from __future__ import annotations

import dataclasses
import json
import typing
from typing import Any, TypeVar

from cststereo.errors import ConfigError

T = TypeVar("T")


def _is_union(origin: Any) -> bool:
    """Whether ``typing.get_origin`` of a type is a union (``Optional[X]``, ``X | None``)."""
    return origin is typing.Union or (origin is not None and str(origin) == "<class 'types.UnionType'>")


def _coerce(value: Any, typ: Any, key: str) -> Any:
    origin = typing.get_origin(typ)
    args = typing.get_args(typ)
    if typ is Any:
        return value
    if _is_union(origin):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{key}: bad value {value!r}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{key}: {value!r} is not one of {', '.join(map(repr, args))}")
        return value
    if origin in (tuple, list):
        if isinstance(value, str):
            value = [v for v in value.replace("x", ",").split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{key}: expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(v, a, key) for v, a in zip(value, args))
        inner = args[0] if args else Any
        seq = [_coerce(v, inner, key) for v in value]
        return tuple(seq) if origin is tuple else seq
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping, got {value!r}")
        return dict(value)
    if dataclasses.is_dataclass(typ):
        if isinstance(value, typ):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping for {typ.__name__}, got {value!r}")
        return from_dict(typ, value, prefix=key + ".")
    if typ is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "1", "yes", "on", "false", "0", "no", "off"):
            return value.lower() in ("true", "1", "yes", "on")
        raise ConfigError(f"{key}: expected true/false, got {value!r}")
    if typ in (int, float):
        if isinstance(value, bool):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        try:
            out = typ(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{key}: expected {typ.__name__}, got {value!r}") from None
        if typ is int and isinstance(value, float) and value != int(value):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return out
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    return value


def from_dict(cls: type[T], data: dict[str, Any], prefix: str = "") -> T:
    """Build dataclass ``cls`` from ``data``; unknown keys and bad types raise ConfigError."""
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix or cls.__name__}: expected a mapping, got {type(data).__name__}")
    upgrade = getattr(cls, "upgrade_dict", None)  # a config class that renamed keys translates them
    if upgrade is not None:
        data = upgrade(data)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"unknown config key(s) {', '.join(prefix + u for u in unknown)} for {cls.__name__}; "
            f"allowed: {', '.join(sorted(fields))}"
        )
    kwargs = {k: _coerce(v, hints[k], prefix + k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"{cls.__name__}: {exc}") from None


def to_dict(cfg: Any) -> dict[str, Any]:
    """A JSON-friendly dict of a (nested) dataclass config."""
    out = dataclasses.asdict(cfg)
    return json.loads(json.dumps(out, default=str))


def _field_type(typ: Any, name: str) -> Any:
    """The declared type of field ``name`` of dataclass ``typ`` (Optional unwrapped; Any otherwise)."""
    if not dataclasses.is_dataclass(typ):
        return Any
    hint = typing.get_type_hints(typ).get(name, Any)
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    return args[0] if _is_union(typing.get_origin(hint)) and len(args) == 1 else hint


def replace(cfg: T, overrides: dict[str, Any]) -> T:
    """A copy of ``cfg`` with dotted-key ``overrides`` applied (validated like from_dict).

    Keys name existing fields (or an alias that the config class's ``translate_key`` maps to
    one), except below a free-form mapping field (``dict[...]``, such as
    ``model_kwargs``): ``model_kwargs.max_disp=192`` adds or replaces that entry."""
    data = dataclasses.asdict(cfg)
    translate = getattr(type(cfg), "translate_key", None)  # the aliases of a config class's renamed keys
    for key, value in overrides.items():
        if translate is not None:
            key = translate(key, value)
        parts = key.split(".")
        node, typ, free = data, type(cfg), False
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                raise ConfigError(f"unknown config key {key!r} for {type(cfg).__name__}")
            typ = _field_type(typ, p)
            free = free or typ is dict or typing.get_origin(typ) is dict
            node = node[p]
        if parts[-1] not in node and not free:
            allowed = ", ".join(sorted(node))
            raise ConfigError(f"unknown config key {key!r} for {type(cfg).__name__}; allowed: {allowed}")
        node[parts[-1]] = value
    return from_dict(type(cfg), data)


def parse_overrides(items: list[str] | None) -> dict[str, Any]:
    """Parse CLI ``--set key=value`` items; values are read as JSON when possible."""
    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"options --set/--data take key=value, got {item!r}")
        key, raw = item.split("=", 1)
        try:
            out[key.strip()] = json.loads(raw)
        except json.JSONDecodeError:
            out[key.strip()] = raw
    return out
