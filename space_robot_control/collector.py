"""The cyclic garbage collector in a real-time loop: off, with a guard that collects only if objects pile up.

CPython's cyclic collector runs in the thread that allocates, when the count of tracked objects allocated since the
last collection passes a threshold, and it scans every tracked object of the generations it collects. In the 1 kHz
loops that scan stops the loop for a few tenths of a millisecond (the young generation) to a few milliseconds (an
older one), at the same step of every run, and finds nothing: the loops make no reference cycles, their objects
are freed by reference counting. So a real-time process runs with the collector off once it has started
(:func:`pause`, after ``gc.freeze``). Should something make cycles after all, :func:`guard` (called from the 1 Hz
diagnostics) collects once the objects tracked since the last collection exceed :data:`LIMIT`, and says so.
"""

from __future__ import annotations

import gc
import time

LIMIT = 1_000_000
"""Tracked objects allocated (net of those freed) since the last collection above which :func:`guard` collects:
about a thousand per step for a quarter of an hour of a 1 kHz loop."""

_paused = False


def pause() -> None:
    """Turn the automatic collection off for the rest of the process (a real-time loop: module docstring)."""
    global _paused
    gc.disable()
    _paused = True


def paused() -> bool:
    """Whether :func:`pause` turned the collector off (and it is still off)."""
    return _paused and not gc.isenabled()


def guard(limit: int = LIMIT) -> float | None:
    """Collect if the collector is paused and the objects tracked since the last collection exceed ``limit``.

    Returns the collection's duration (s), or None if none was needed.
    """
    if not paused() or gc.get_count()[0] <= limit:
        return None
    t = time.perf_counter()
    gc.collect()
    return time.perf_counter() - t
