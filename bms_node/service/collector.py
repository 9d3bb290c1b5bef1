"""Python's cyclic garbage collector, run where its pause delays no frame.

CPython's automatic collector starts whenever allocations pass a threshold, i.e. in the
middle of handling a frame. A full (generation 2) collection traverses every object the
process holds (numpy, python-can, cantools and the DBC: ~30 000 after start-up): 4-5 ms
natively, 13-25 ms measured in the UML vcan sandbox, enough to push one 100 ms SOC frame
10+ ms late. :class:`IdleCollector` freezes the start-up objects (:func:`gc.freeze`: never
traversed again), switches automatic collection off, and collects when its owner says the
time is idle (right after a sample's frames went out, ~one period before the next):
generation 0 every time, 1 every 10th, 2 every 100th time (CPython's own 700/10/10 ratio,
per cycle instead of per 700 allocations). Reference counting still frees everything that
is not in a cycle at once; only cyclic garbage waits for the next idle moment.
"""

from __future__ import annotations

import gc

GEN1_EVERY, GEN2_EVERY = 10, 100


class IdleCollector:
    """Owns the process's cyclic collector from :meth:`start` to :meth:`close`."""

    def __init__(self) -> None:
        self.collections = 0
        self._was_enabled = False

    def start(self) -> None:
        """Collect once, freeze what survived (start-up state), disable automatic collection."""
        self._was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()

    def collect(self) -> int:
        """One idle-time collection; returns the generation collected (0, 1 or 2)."""
        self.collections += 1
        gen = (2 if self.collections % GEN2_EVERY == 0
               else 1 if self.collections % GEN1_EVERY == 0 else 0)
        gc.collect(gen)
        return gen

    def close(self) -> None:
        """Hand the collector back: unfreeze and re-enable automatic collection if it was."""
        gc.unfreeze()
        if self._was_enabled:
            gc.enable()
