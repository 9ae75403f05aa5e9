"""Reading torch checkpoint files that pickle foreign objects, without running or importing them.

The paper's training code saves ``{'opt': omegaconf config, 'model': state_dict, 'optimizer': ...}``;
``torch.load(weights_only=True)`` refuses such a file and full unpickling needs omegaconf installed
and can run arbitrary code. ``restricted_load`` resolves only the globals a state dict needs
(``_allowed``); every other global becomes an inert ``StandIn`` class: never imported, never called,
it only records the arguments and state the pickle gives it. ``stand_ins`` lists where they ended up,
so the caller can refuse them outside the parts it ignores, and ``plain_values`` reads an omegaconf
config's plain values back out of its stand-ins.
"""

from __future__ import annotations

import _compat_pickle
import collections
import functools
import logging
import pickle
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import torch

log = logging.getLogger(__name__)


@functools.lru_cache(maxsize=1)
def _allowed() -> dict[tuple[str, str], Any]:
    """The globals a state dict of tensors needs (torch maps ``*Storage`` names itself)."""
    from torch import _utils
    from torch._tensor import _rebuild_from_type_v2

    table: dict[tuple[str, str], Any] = {
        ("collections", "OrderedDict"): collections.OrderedDict,
        ("torch._utils", "_rebuild_tensor_v2"): _utils._rebuild_tensor_v2,
        ("torch._utils", "_rebuild_parameter"): _utils._rebuild_parameter,
        ("torch._utils", "_rebuild_parameter_with_state"): _utils._rebuild_parameter_with_state,
        ("torch._tensor", "_rebuild_from_type_v2"): _rebuild_from_type_v2,
        ("torch.nn.parameter", "Parameter"): torch.nn.Parameter,
        ("torch", "Tensor"): torch.Tensor,
        ("torch", "Size"): torch.Size,
        ("torch", "device"): torch.device,
    }
    for name in ("float32", "float64", "float16", "bfloat16", "int64", "int32", "int16", "int8",
                 "uint8", "bool"):
        table[("torch", name)] = getattr(torch, name)
    return table


class StandIn:
    """Base of the inert classes that replace foreign globals (``origin``: "module.name")."""

    origin = ""

    def __new__(cls, *args: Any, **kwargs: Any) -> "StandIn":
        obj = object.__new__(cls)
        obj.__dict__["_args"] = args
        obj.__dict__["_state"] = None
        obj.__dict__["_items"] = []
        return obj

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        """Accepts what the pickle passes and does nothing with it."""

    def __setstate__(self, state: Any) -> None:
        self.__dict__["_state"] = state

    def __setitem__(self, key: Any, value: Any) -> None:
        self.__dict__["_items"].append((key, value))

    def append(self, value: Any) -> None:
        self.__dict__["_items"].append(value)

    def extend(self, values: Any) -> None:
        self.__dict__["_items"].extend(values)

    def __repr__(self) -> str:
        return f"<stand-in for {self.origin}>"


class _RestrictedUnpickler(pickle.Unpickler):
    """Resolves the ``_allowed`` globals; every other global becomes a StandIn subclass."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._stand_ins: dict[tuple[str, str], type] = {}  # one class per foreign global

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _compat_pickle.NAME_MAPPING:  # protocol-2 names of Python 2 ("__builtin__")
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        key = (module, name)
        allowed = _allowed()
        if key in allowed:
            return allowed[key]
        if key not in self._stand_ins:
            self._stand_ins[key] = type(f"StandIn[{module}.{name}]", (StandIn,), {"origin": f"{module}.{name}"})
        return self._stand_ins[key]


def _load(file: Any, **kwargs: Any) -> Any:
    return _RestrictedUnpickler(file, **kwargs).load()


# What torch.load needs of a pickle_module.
RESTRICTED_PICKLE = types.SimpleNamespace(__name__="ugotme_restricted_pickle", Unpickler=_RestrictedUnpickler,
                                          load=_load, UnpicklingError=pickle.UnpicklingError)


def restricted_load(path: Path, *, mmap: bool = True) -> Any:
    """``torch.load`` with the restricted unpickler (see the module docstring); tensors on the CPU.

    mmap: map the file instead of reading it, so tensors nobody touches (an optimizer state) are
    never read into memory.
    """
    kwargs: dict[str, Any] = dict(map_location="cpu", pickle_module=RESTRICTED_PICKLE, weights_only=False)
    if mmap:
        try:
            return torch.load(path, mmap=True, **kwargs)
        except RuntimeError as exc:
            if "mmap" not in str(exc):  # legacy (non-zip) files cannot be mapped
                raise
    return torch.load(path, **kwargs)


@dataclass(frozen=True)
class StandInPlace:
    """One stand-in found in loaded data: where (a key path) and for which global."""

    path: str
    origin: str


def stand_ins(value: Any, path: str = "") -> Iterator[StandInPlace]:
    """Every StandIn inside ``value`` (containers, tensor attributes and stand-ins' own contents)."""
    seen: set[int] = set()
    stack: list[tuple[Any, str]] = [(value, path)]
    while stack:
        obj, where = stack.pop()
        if id(obj) in seen:
            continue
        seen.add(id(obj))
        if isinstance(obj, type):
            if issubclass(obj, StandIn):
                yield StandInPlace(where, obj.origin)
            continue
        if isinstance(obj, StandIn):
            yield StandInPlace(where, obj.origin)
            stack.extend((v, f"{where}(args)") for v in obj._args)
            stack.append((obj._state, f"{where}(state)"))
            stack.extend((v, f"{where}(items)") for v in obj._items)
        elif isinstance(obj, dict):
            stack.extend((v, f"{where}.{k}" if where else str(k)) for k, v in obj.items())
            stack.extend((k, f"{where}(key)") for k in obj if not isinstance(k, (str, int)))
        elif isinstance(obj, (list, tuple, set, frozenset)):
            stack.extend((v, f"{where}[{i}]") for i, v in enumerate(obj))
        elif isinstance(obj, torch.Tensor):
            stack.extend((v, f"{where}.{k}") for k, v in vars(obj).items())


def plain_values(value: Any) -> Any:
    """The plain data of an unpickled omegaconf config read through stand-ins (no omegaconf needed).

    A DictConfig/ListConfig stand-in keeps its children in ``state['_content']``, a value node its
    value in ``state['_val']``; anything else that is not plain data becomes None.
    """
    if isinstance(value, StandIn):
        state = value._state
        if isinstance(state, dict):
            if "_content" in state:
                return plain_values(state["_content"])
            if "_val" in state:
                return plain_values(state["_val"])
        return None
    if isinstance(value, dict):
        return {str(k): plain_values(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain_values(v) for v in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return None
