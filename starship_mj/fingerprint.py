"""Content hashes of plain values, for caches that must never alias.

A cache keyed by object identity or by a hand-written list of fields returns stale results when
an object is rebuilt with the same id, or when a new field is added and forgotten. These hashes
walk the *values* instead: dataclass fields (all of them, by :func:`dataclasses.fields`), NumPy
arrays (dtype, shape and bytes), mappings, sequences and scalars.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections import OrderedDict
from collections.abc import Callable, Hashable, Mapping
from typing import Any, Generic, TypeVar

import numpy as np

T = TypeVar("T")


def _feed(h: Any, value: Any) -> None:
    if isinstance(value, np.generic):  # a NumPy scalar hashes as the Python value it equals
        value = value.item()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        h.update(f"<{type(value).__qualname__}>".encode())
        for f in dataclasses.fields(value):
            h.update(f.name.encode() + b"=")
            _feed(h, getattr(value, f.name))
    elif isinstance(value, np.ndarray):
        a = np.ascontiguousarray(value)
        h.update(f"<array {a.dtype.str} {a.shape}>".encode())
        h.update(a.tobytes())
    elif isinstance(value, Mapping):
        h.update(b"<map>")
        for k in sorted(value, key=repr):
            _feed(h, k)
            _feed(h, value[k])
    elif isinstance(value, list | tuple):
        h.update(f"<seq {len(value)}>".encode())
        for v in value:
            _feed(h, v)
    elif value is None or isinstance(value, bool | int | float | str | bytes):
        # repr keeps every bit of a float (and tells 0.0 from -0.0, 1 from 1.0 and True).
        h.update(f"<{type(value).__name__} {value!r}>".encode())
    else:
        raise TypeError(f"cannot fingerprint a {type(value).__name__}")
    h.update(b";")


def content_hash(*values: Any) -> str:
    """A SHA-256 hex digest of the values' contents (equal contents give equal digests)."""
    h = hashlib.sha256()
    for v in values:
        _feed(h, v)
    return h.hexdigest()


class ContentCache(Generic[T]):
    """A small least-recently-used cache keyed by contents: :func:`content_hash` digests, or
    tuples of values whose equality and hash are by value (frozen dataclasses, strings, floats).

    Not locked: callers that share one across threads hold their own lock (the MuJoCo flights
    already run one at a time per process).
    """

    def __init__(self, size: int) -> None:
        self.size = size
        self._items: OrderedDict[Hashable, T] = OrderedDict()

    def get(self, key: Hashable, make: Callable[[], T]) -> T:
        """The value stored under ``key``, made by ``make()`` (and stored) on a miss."""
        hit = self._items.get(key)
        if hit is not None:
            self._items.move_to_end(key)
            return hit
        value = make()
        self._items[key] = value
        while len(self._items) > self.size:
            self._items.popitem(last=False)
        return value

    def clear(self) -> None:
        """Forget everything."""
        self._items.clear()

    def __len__(self) -> int:
        return len(self._items)


class IdentityCache(Generic[T]):
    """A small cache of values made from objects, keyed by the objects' identity: for objects
    that are immutable in use and costly to hash by content (a tracking design flown thousands
    of times, a ``casadi.Function``).

    It keeps the objects alive beside the value and checks them with ``is``, so an object
    rebuilt at a freed address never aliases a stored one (the hazard of plain id keys, see the
    module docstring). Oldest entry out first. Not locked (as :class:`ContentCache`).
    """

    def __init__(self, size: int) -> None:
        self.size = size
        self._items: dict[tuple[Hashable, ...], tuple[tuple[Any, ...], T]] = {}

    def get(self, objects: tuple[Any, ...], make: Callable[[], T], extra: Hashable = None) -> T:
        """The value made by ``make()`` from ``objects`` (and the hashable ``extra``)."""
        key = (*(id(o) for o in objects), extra)
        hit = self._items.get(key)
        if hit is not None and all(a is b for a, b in zip(hit[0], objects, strict=True)):
            return hit[1]
        value = make()
        self._items[key] = (objects, value)
        while len(self._items) > self.size:
            self._items.pop(next(iter(self._items)))
        return value
