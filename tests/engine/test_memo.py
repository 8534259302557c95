"""Values built once per input object: by identity, weakly, the last few."""

from __future__ import annotations

import gc

from aligner_engine.memo import PerObject


class _Input:
    """Hashable by value, like a frozen dataclass: the memo must still key on identity."""

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _Input)

    def __hash__(self) -> int:
        return 0


def test_built_once_per_object_and_never_shared_between_equal_objects() -> None:
    built: list[_Input] = []

    def build(obj: _Input) -> list[int]:
        built.append(obj)
        return [len(built)]

    memo: PerObject[_Input, list[int]] = PerObject(build)
    a, b = _Input(), _Input()
    assert memo(a) is memo(a)
    assert memo(b) == [2] and memo(a) == [1]  # equal inputs, each its own value
    assert built == [a, b]


def test_remembers_the_last_few() -> None:
    memo: PerObject[_Input, object] = PerObject(lambda _: object(), size=2)
    a, b, c = _Input(), _Input(), _Input()
    first = memo(a)
    memo(b)
    assert memo(a) is first
    memo(c)  # three objects: the least recent one (b) is dropped
    assert all(ref() is obj for (ref, _), obj in zip(memo._entries, (c, a), strict=True))


def test_forgets_an_object_when_it_is_gone() -> None:
    memo: PerObject[_Input, object] = PerObject(lambda _: object(), size=2)
    a, b = _Input(), _Input()
    memo(a)
    memo(b)
    assert len(memo._entries) == 2
    del b
    gc.collect()
    assert len(memo._entries) == 1 and memo._entries[0][0]() is a
