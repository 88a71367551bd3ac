"""daemon.collector: the garbage collector's time is summed while installed, and only then."""
from __future__ import annotations

import gc

from daemon.collector import CollectorTimer


def _cyclic_garbage(count: int) -> None:
    items = [[] for _ in range(count)]
    for item in items:
        item.append(item)


def test_collections_are_timed_and_counted_while_installed_only():
    timer = CollectorTimer()
    before = list(gc.callbacks)
    with timer:
        timer.install()  # a second install does not count collections twice
        assert gc.callbacks.count(timer._callback) == 1
        _cyclic_garbage(50_000)
        gc.collect()
        gc.collect()
        seconds, collections = timer.totals()
    assert collections >= 2 and seconds > 0.0
    assert gc.callbacks == before
    gc.collect()
    assert timer.totals() == (seconds, collections)
