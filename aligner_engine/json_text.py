"""``json.dumps(obj, sort_keys=True, indent=n)``, the same text, faster.

With an indent the standard library encodes in pure Python, one generator step per value,
which made path.json (a few thousand numbers) the slowest table a job writes. Here a list of
floats, the bulk of such documents, is one ``str.join`` over ``float.__repr__`` (what json
writes for a float); everything else follows json's own rules in json's order. Anything this
does not know (a type json would hand to ``default``) goes to ``json.dumps`` as a whole, so
errors are json's own.
"""

from __future__ import annotations

import json
from json.encoder import encode_basestring_ascii
from typing import Any

_float_repr = float.__repr__
_int_repr = int.__repr__
_INF = float("inf")
_FLAGS = {True: "true", False: "false", None: "null"}
_FLAG_TYPES = {bool, type(None)}


class _UnknownValueError(Exception):
    """A value json.dumps itself must see."""


def dumps_sorted(obj: Any, indent: int = 1) -> str:
    """``json.dumps(obj, sort_keys=True, indent=indent)`` (ASCII, NaN allowed) for a tree of
    dicts, lists, tuples, strings, numbers, booleans and None."""
    try:
        return _encode(obj, "\n", " " * indent)
    except _UnknownValueError:
        return json.dumps(obj, sort_keys=True, indent=indent)


def _float(o: float) -> str:
    if o != o:
        return "NaN"
    if o == _INF:
        return "Infinity"
    if o == -_INF:
        return "-Infinity"
    return _float_repr(o)


def _key(k: Any) -> str:
    if isinstance(k, str):
        return k
    if isinstance(k, float):
        return _float(k)
    if k is True:
        return "true"
    if k is False:
        return "false"
    if k is None:
        return "null"
    if isinstance(k, int):
        return _int_repr(k)
    raise _UnknownValueError


def _encode(o: Any, newline: str, unit: str) -> str:
    """o at the depth whose line break plus indentation is ``newline``."""
    t = type(o)
    # The exact built-in types first (one test each, the commonest first); for them the
    # isinstance order below gives the same answer.
    if t is list or t is tuple:
        return _sequence(o, newline, unit)
    if t is float:
        return _float(o)
    if t is dict:
        return _mapping(o, newline, unit)
    if t is str:
        return encode_basestring_ascii(o)
    if t is int:
        return _int_repr(o)
    if isinstance(o, str):
        return encode_basestring_ascii(o)
    if o is None:
        return "null"
    if o is True:
        return "true"
    if o is False:
        return "false"
    if isinstance(o, int):
        return _int_repr(o)
    if isinstance(o, float):
        return _float(o)
    if isinstance(o, (list, tuple)):
        return _sequence(o, newline, unit)
    if isinstance(o, dict):
        return _mapping(o, newline, unit)
    raise _UnknownValueError


def _sequence(o: list[Any] | tuple[Any, ...], newline: str, unit: str) -> str:
    if not o:
        return "[]"
    inner = newline + unit
    sep = "," + inner
    try:
        body = sep.join(map(_float_repr, o))  # TypeError unless every item is a float
        if "n" in body:  # nan or inf: json spells them NaN, Infinity
            raise TypeError
    except TypeError:
        if set(map(type, o)) <= _FLAG_TYPES:  # flags (by type: 1 == True as a key)
            body = sep.join(map(_FLAGS.__getitem__, o))
        else:
            body = sep.join([_encode(v, inner, unit) for v in o])
    return "[" + inner + body + newline + "]"


def _mapping(o: dict[Any, Any], newline: str, unit: str) -> str:
    if not o:
        return "{}"
    inner = newline + unit
    items = [
        encode_basestring_ascii(_key(k)) + ": " + _encode(v, inner, unit)
        for k, v in sorted(o.items())
    ]
    return "{" + inner + ("," + inner).join(items) + newline + "}"
