"""infra.heap: what a serving process has loaded is kept out of the collector's walks."""

from __future__ import annotations

import gc

from infra.heap import freeze_loaded


def test_frozen_objects_are_not_walked_and_garbage_still_goes() -> None:
    gc.unfreeze()
    loaded = [[i] for i in range(10_000)]  # what a process loads and keeps
    garbage = [[]]
    garbage[0].append(garbage)  # a cycle, unreachable below
    del garbage
    try:
        frozen = freeze_loaded()
        assert frozen == gc.get_freeze_count() >= len(loaded)
        tracked = {id(o) for o in gc.get_objects()}
        assert id(loaded) not in tracked and id(loaded[0]) not in tracked
        # made after the freeze: walked and collected as usual
        later = [[]]
        later[0].append(later)
        probe = id(later)
        del later
        assert gc.collect() >= 1
        assert probe not in {id(o) for o in gc.get_objects()}
    finally:
        gc.unfreeze()
    assert id(loaded) in {id(o) for o in gc.get_objects()}
