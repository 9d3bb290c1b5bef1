"""The idle-time garbage collector: off between idle moments, on schedule at them."""

from __future__ import annotations

import gc
import weakref

from bms_node.service.collector import GEN1_EVERY, GEN2_EVERY, IdleCollector


class Node:
    """A reference cycle: freed only by the cyclic collector."""

    def __init__(self) -> None:
        self.me = self


def cyclic_garbage() -> weakref.ref:
    return weakref.ref(Node())


def test_cycles_wait_for_the_idle_collection_and_are_freed_there() -> None:
    collector = IdleCollector()
    assert gc.isenabled()
    collector.start()
    try:
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        refs = [cyclic_garbage() for _ in range(5000)]  # far past the 700-allocation threshold
        assert all(r() is not None for r in refs)
        collector.collect()
        assert all(r() is None for r in refs)
    finally:
        collector.close()
    assert gc.isenabled() and gc.get_freeze_count() == 0


def test_older_generations_every_10th_and_100th_collection() -> None:
    collector = IdleCollector()
    collector.start()
    try:
        gens = [collector.collect() for _ in range(2 * GEN2_EVERY)]
    finally:
        collector.close()
    assert gens.count(2) == 2 and gens[GEN2_EVERY - 1] == 2
    assert gens.count(1) == 2 * GEN2_EVERY // GEN1_EVERY - 2 and gens[GEN1_EVERY - 1] == 1
    assert gens.count(0) == len(gens) - gens.count(1) - gens.count(2)


def test_close_leaves_a_disabled_collector_disabled() -> None:
    gc.disable()
    try:
        collector = IdleCollector()
        collector.start()
        collector.close()
        assert not gc.isenabled()
    finally:
        gc.enable()
