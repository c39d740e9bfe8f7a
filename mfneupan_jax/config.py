"""Strict conversion of plain mappings (e.g. a resolved hydra config) into frozen dataclasses.

The library never imports hydra or omegaconf: entry points call ``OmegaConf.to_container`` and
pass the resulting ``dict`` here. Unknown keys raise, so a misspelled option fails loudly instead
of silently falling back to a default.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, Mapping, TypeVar

T = TypeVar("T")

__all__ = ["from_dict", "to_dict", "ConfigError"]


class ConfigError(ValueError):
    """A configuration mapping does not match its dataclass."""


def _convert(tp, value, where: str):
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp) and isinstance(value, Mapping):
        return from_dict(tp, value, _where=where)
    if origin is tuple and isinstance(value, (list, tuple)):
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if args and len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if origin is typing.Union or (origin is not None and str(origin) == "<class 'types.UnionType'>"):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        if len(args) == 1:
            return _convert(args[0], value, where)
        return _freeze(value)
    if tp is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)  # hydra sweeps deliver ``rho_1=1`` as int
    if tp is int and isinstance(value, float) and value.is_integer():
        return int(value)
    _check_type(tp, value, where)
    return _freeze(value)


_SCALARS = {float: "a number", int: "an integer", bool: "true or false", str: "a string"}


def _check_type(tp, value, where: str) -> None:
    """A scalar field given a value of another kind (``length=abc``) fails here, naming the key."""
    if tp not in _SCALARS:
        return
    ok = isinstance(value, tp) and not (tp is not bool and isinstance(value, bool))
    if tp is float:
        ok = ok or (isinstance(value, int) and not isinstance(value, bool))
    if not ok:
        raise ConfigError(f"{where}: expected {_SCALARS[tp]}, got {value!r}")


def _freeze(value):
    if isinstance(value, list):
        return tuple(_freeze(v) for v in value)
    return value


def from_dict(cls: type[T], data: Mapping[str, Any] | None, _where: str | None = None) -> T:
    """Builds dataclass ``cls`` from ``data``, recursing into nested dataclass fields.

    Lists become tuples (so the result stays hashable), ints are accepted for float fields.

    Raises:
      ConfigError: ``data`` has keys that ``cls`` does not define, or is not a mapping.
    """
    where = _where or cls.__name__
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {unknown}; valid keys are {sorted(fields)}"
        )
    hints = typing.get_type_hints(cls)
    kwargs = {k: _convert(hints.get(k, Any), v, f"{where}.{k}") for k, v in data.items()}
    try:
        return cls(**kwargs)
    except TypeError as e:  # missing required fields
        raise ConfigError(f"{where}: {e}") from e


def to_dict(obj) -> dict:
    """A JSON-friendly ``dict`` of a (nested) dataclass, tuples as lists."""

    def conv(x):
        if dataclasses.is_dataclass(x) and not isinstance(x, type):
            return {f.name: conv(getattr(x, f.name)) for f in dataclasses.fields(x)}
        if isinstance(x, (tuple, list)):
            return [conv(v) for v in x]
        if hasattr(x, "tolist"):
            return x.tolist()
        return x

    return conv(obj)
