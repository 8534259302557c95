"""The fast sorted, indented JSON text is json.dumps' own, byte for byte."""

from __future__ import annotations

import json
import math
import random
from typing import Any

import numpy as np
import pytest

from aligner_engine.json_text import dumps_sorted

LEAVES: list[Any] = [
    0.0,
    -0.0,
    1.5,
    1e-7,
    123456789.125,
    math.nan,
    math.inf,
    -math.inf,
    np.float64(0.1),
    0,
    -3,
    2**70,
    True,
    False,
    None,
    "",
    "a",
    'q"uote\\ \n tab\t é ✓ \x00',
]


def tree(rng: random.Random, depth: int) -> Any:
    r = rng.random()
    if depth == 0 or r < 0.3:
        return rng.choice(LEAVES)
    if r < 0.5:  # a list of floats, the fast path (sometimes with a NaN or an int in it)
        items: list[Any] = [rng.uniform(-1e3, 1e3) for _ in range(rng.randint(0, 6))]
        if items and rng.random() < 0.3:
            items[rng.randrange(len(items))] = rng.choice(LEAVES)
        return items if rng.random() < 0.8 else tuple(items)
    if r < 0.75:
        return [tree(rng, depth - 1) for _ in range(rng.randint(0, 4))]
    keys = rng.choice([["b", "a", "c", "é"], [3, 1, 2], [1.5, 0.25], [True, False]])
    return {k: tree(rng, depth - 1) for k in rng.sample(keys, rng.randint(0, len(keys)))}


@pytest.mark.parametrize("seed", range(200))
@pytest.mark.parametrize("indent", [1, 2])
def test_random_trees_are_written_as_json_writes_them(seed: int, indent: int) -> None:
    obj = tree(random.Random(seed), 4)
    assert dumps_sorted(obj, indent) == json.dumps(obj, sort_keys=True, indent=indent)


def test_what_json_cannot_write_fails_as_in_json() -> None:
    for bad in ({"a": [1.0, np.int64(2)]}, [object()], {None: 1, "a": 2}):
        with pytest.raises(TypeError) as ours:
            dumps_sorted(bad)
        with pytest.raises(TypeError) as theirs:
            json.dumps(bad, sort_keys=True, indent=1)
        assert str(ours.value) == str(theirs.value)
