"""Exact JSON round trip of task results that hold numpy arrays.

A task's result must be JSON (it is written as one line of ``tasks.jsonl``). Arrays become
``{"__ndarray__": nested lists, "dtype": str}``: JSON writes a float64 with the shortest
repr that reads back to the same double, so ``from_jsonable(to_jsonable(a))`` equals ``a``
bit for bit (NaN and ±Inf included, which Python's ``json`` writes as ``NaN``/``Infinity``).
Dataclass instances become dicts of their fields (rebuild them with ``cls(**from_jsonable(d))``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

__all__ = ["from_jsonable", "to_jsonable"]

_ARRAY = "__ndarray__"


def to_jsonable(obj: Any) -> Any:
    """``obj`` with arrays, numpy scalars, tuples and dataclasses made JSON-serialisable."""
    if isinstance(obj, np.ndarray):
        return {_ARRAY: obj.tolist(), "dtype": obj.dtype.str, "shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    return obj


def from_jsonable(obj: Any) -> Any:
    """Inverse of :func:`to_jsonable` for arrays (dicts and lists stay dicts and lists)."""
    if isinstance(obj, dict):
        if _ARRAY in obj:
            return np.asarray(obj[_ARRAY], dtype=np.dtype(obj["dtype"])).reshape(obj["shape"])
        return {k: from_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [from_jsonable(v) for v in obj]
    return obj
