"""Values derived from an input object, built once per object while it lives.

A job hands the same ``Model`` object from registration to its pictures (and, in one worker
process, to planning): what they derive from it (the mesh's AABB tree, the pictures' sample of
the model) need not be built again. The inputs are immutable (frozen dataclasses; a Model's
arrays are read-only), so the object itself is the key; entries are weak (they go with the object)
and few (the ``size`` most recently used). No locks: two threads may both build a value, never get
another object's.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable
from typing import Generic, TypeVar

K = TypeVar("K")
V = TypeVar("V")


class PerObject(Generic[K, V]):
    """``build(obj)``, remembered for the ``size`` most recently used objects (by identity,
    weakly)."""

    def __init__(self, build: Callable[[K], V], size: int = 2) -> None:
        self._build = build
        self._size = size
        self._entries: list[tuple[weakref.ref[K], V]] = []

    def __call__(self, obj: K) -> V:
        entries = self._entries  # a snapshot: the list is replaced, never changed
        for k, (ref, value) in enumerate(entries):
            if ref() is obj:
                if k:  # the most recently used first
                    self._entries = [entries[k], *entries[:k], *entries[k + 1 :]]
                return value
        value = self._build(obj)
        live = [e for e in self._entries if e[0]() is not None]
        self._entries = [(weakref.ref(obj, self._forget), value), *live[: self._size - 1]]
        return value

    def _forget(self, ref: weakref.ref[K]) -> None:
        self._entries = [e for e in self._entries if e[0] is not ref]

    def clear(self) -> None:
        self._entries = []
