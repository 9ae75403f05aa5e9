"""Parsed JSON -> typed values, strictly: the one walker behind the manifest and the wire protocol.

``decode(tp, value, where, fail)`` checks ``value`` against the annotation ``tp`` and returns it
converted: dataclasses (unknown keys and missing required keys refused), ``list``, ``tuple``
(fixed or ``...``), ``dict``, ``Optional``/unions, ``Any``, ``float`` (ints accepted, bools not),
``int``/``str``/``bool`` (exact types). A mismatch raises ``fail(message)``, the caller's own error
type; an annotation the walker does not know is our bug and raises TypeError. Standard library only,
so both the runtime and the wire protocol (which imports nothing of the runtime) use it.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any, Callable, Union

__all__ = ["decode"]

Fail = Callable[[str], Exception]


def decode(tp: Any, value: Any, where: str, fail: Fail, *, finite: bool = True) -> Any:
    """``value`` as ``tp`` (see the module docstring); ``finite``: floats must be finite."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return _dataclass(tp, value, where, fail, finite)
    if origin in (Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        for arg in (a for a in args if a is not type(None)):
            try:
                return decode(arg, value, where, fail, finite=finite)
            except TypeError:
                raise
            except Exception:  # noqa: BLE001 - the caller's error type: try the next member
                continue
        raise fail(f"{where}: {value!r} has the wrong type")
    if origin is list:
        (arg,) = typing.get_args(tp)
        if not isinstance(value, list):
            raise fail(f"{where}: expected a list")
        return [decode(arg, v, f"{where}[{i}]", fail, finite=finite) for i, v in enumerate(value)]
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise fail(f"{where}: expected a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(decode(args[0], v, f"{where}[{i}]", fail, finite=finite) for i, v in enumerate(value))
        if len(args) != len(value):
            raise fail(f"{where}: expected {len(args)} items, got {len(value)}")
        return tuple(decode(a, v, f"{where}[{i}]", fail, finite=finite) for i, (a, v) in enumerate(zip(args, value)))
    if origin is dict:
        kt, vt = typing.get_args(tp)
        if not isinstance(value, dict):
            raise fail(f"{where}: expected an object")
        return {decode(kt, k, where, fail, finite=finite): decode(vt, v, f"{where}.{k}", fail, finite=finite)
                for k, v in value.items()}
    if tp is Any:
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (finite and not math.isfinite(value)):
            raise fail(f"{where}: expected a {'finite ' if finite else ''}number, got {value!r}")
        return float(value)
    if tp in (int, str, bool):
        if type(value) is not tp:
            raise fail(f"{where}: expected {tp.__name__}, got {value!r}")
        return value
    raise TypeError(f"{where}: unsupported annotation {tp}")


def _dataclass(tp: type, value: Any, where: str, fail: Fail, finite: bool) -> Any:
    if not isinstance(value, dict):
        raise fail(f"{where}: expected an object, got {type(value).__name__}")
    hints = typing.get_type_hints(tp)
    fields = {f.name: f for f in dataclasses.fields(tp)}
    unknown = sorted(set(value) - set(fields))
    if unknown:
        raise fail(f"{where}: unknown keys {unknown}")
    kwargs = {}
    for name, f in fields.items():
        if name not in value:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise fail(f"{where}: missing key {name!r}")
            continue
        kwargs[name] = decode(hints[name], value[name], f"{where}.{name}", fail, finite=finite)
    try:
        return tp(**kwargs)
    except (TypeError, ValueError) as exc:
        raise fail(f"{where}: {exc}") from exc
