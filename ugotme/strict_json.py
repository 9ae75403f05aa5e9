"""Parsed JSON -> typed values, strictly: the one walker behind the manifest and the wire protocol.

``decode(tp, value, where, fail, rules)`` checks ``value`` against the annotation ``tp`` and returns
it converted: dataclasses (unknown keys and missing required keys refused), ``list``, ``tuple``
(fixed or ``...``), ``dict``, ``Optional``/unions, ``Any``, ``float`` (ints accepted, bools not),
``int``/``str``/``bool`` (exact types). ``Rules`` add what a peer's data needs beyond types (finite
floats, an integer range, a check of every string, short value descriptions). A mismatch raises
``fail(message)``, the caller's own error type; an annotation the walker does not know is our bug
and raises TypeError. Standard library only, so both the runtime and the wire protocol (which
imports nothing of the runtime) use it.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass
from typing import Any, Callable, Optional, Union

__all__ = ["decode", "Rules"]

Fail = Callable[[str], Exception]


@dataclass(frozen=True)
class Rules:
    """Checks beyond types. ``check_str(value, where)`` returns the string or raises (the caller's
    error); ``show`` describes a refused value in a message."""

    finite: bool = True  # floats must be finite
    int_range: Optional[tuple[int, int]] = None  # inclusive bounds of every integer
    check_str: Optional[Callable[[str, str], str]] = None
    show: Callable[[Any], str] = repr


DEFAULT_RULES = Rules()


def decode(tp: Any, value: Any, where: str, fail: Fail, rules: Rules = DEFAULT_RULES) -> Any:
    """``value`` as ``tp`` under ``rules`` (see the module docstring)."""
    origin = typing.get_origin(tp)
    show = rules.show
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return _dataclass(tp, value, where, fail, rules)
    if origin in (Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        for arg in (a for a in args if a is not type(None)):
            try:
                return decode(arg, value, where, fail, rules)
            except TypeError:
                raise
            except Exception:  # noqa: BLE001 - the caller's error type: try the next member
                continue
        raise fail(f"{where}: {show(value)} has the wrong type")
    if origin is list:
        (arg,) = typing.get_args(tp)
        if not isinstance(value, list):
            raise fail(f"{where}: expected a list, got {show(value)}")
        return [decode(arg, v, f"{where}[{i}]", fail, rules) for i, v in enumerate(value)]
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise fail(f"{where}: expected a list, got {show(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(decode(args[0], v, f"{where}[{i}]", fail, rules) for i, v in enumerate(value))
        if len(args) != len(value):
            raise fail(f"{where}: expected {len(args)} items, got {len(value)}")
        return tuple(decode(a, v, f"{where}[{i}]", fail, rules) for i, (a, v) in enumerate(zip(args, value)))
    if origin is dict:
        kt, vt = typing.get_args(tp)
        if not isinstance(value, dict):
            raise fail(f"{where}: expected an object, got {show(value)}")
        return {decode(kt, k, f"{where} key", fail, rules): decode(vt, v, f"{where}[{show(k)}]", fail, rules)
                for k, v in value.items()}
    if tp is Any:
        return value
    if tp is float:
        return _float(value, where, fail, rules)
    if tp is int:
        if type(value) is not int:
            raise fail(f"{where}: expected an integer, got {show(value)}")
        if rules.int_range is not None and not rules.int_range[0] <= value <= rules.int_range[1]:
            raise fail(f"{where}: {show(value)} is outside {rules.int_range[0]}..{rules.int_range[1]}")
        return value
    if tp is str:
        if type(value) is not str:
            raise fail(f"{where}: expected a string, got {show(value)}")
        return rules.check_str(value, where) if rules.check_str is not None else value
    if tp is bool:
        if type(value) is not bool:
            raise fail(f"{where}: expected true or false, got {show(value)}")
        return value
    raise TypeError(f"{where}: unsupported annotation {tp}")


def _float(value: Any, where: str, fail: Fail, rules: Rules) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise fail(f"{where}: expected a number, got {rules.show(value)}")
    try:
        number = float(value)
    except OverflowError:  # an integer beyond the float range
        number = math.inf
    if rules.finite and not math.isfinite(number):
        raise fail(f"{where}: expected a finite number, got {rules.show(value)}")
    return number


def _dataclass(tp: type, value: Any, where: str, fail: Fail, rules: Rules) -> Any:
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
        kwargs[name] = decode(hints[name], value[name], f"{where}.{name}", fail, rules)
    try:
        return tp(**kwargs)
    except (TypeError, ValueError) as exc:
        raise fail(f"{where}: {exc}") from exc
