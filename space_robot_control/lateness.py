"""How late a real-time loop's steps start against their grid: median, p99 and max over a whole run.

A step scheduled at wall time ``deadline`` (s) that starts at ``now`` is ``now - deadline`` late. The samples go into
a fixed histogram (10 us bins up to 100 ms, one overflow bin; the maximum kept exactly), so adding one costs a few
operations whatever the run's length and the percentiles are over every step of the run, not a window. The
real-time arm and satellite nodes report it in ``/diagnostics`` (``lateness_*_us``), the real-time controller its
commands' against their stamps, and the runs in ``summary.json`` (``node_health``).
"""

from __future__ import annotations

import math

import numpy as np

BIN_S = 1e-5
"""Histogram bin width (s): the percentiles' resolution."""
BINS = 10_000
"""Bins of :data:`BIN_S` (up to 100 ms); later steps go into one overflow bin (the maximum stays exact)."""


class Lateness:
    """Lateness of a loop's steps against their grid, over the whole run (seconds in, microseconds out)."""

    def __init__(self, name: str = "lateness") -> None:
        """``name``: the prefix of the ``/diagnostics`` keys (``lateness``; ``step_work`` for a loop's work)."""
        self.name = name
        self._hist = np.zeros(BINS + 1, dtype=np.int64)
        self.count = 0
        self.max_s = 0.0

    def add(self, late_s: float) -> None:
        """One step that started ``late_s`` seconds after its deadline (an early start counts as 0)."""
        if not math.isfinite(late_s):
            return
        late = late_s if late_s > 0.0 else 0.0
        i = int(late / BIN_S)
        self._hist[i if i < BINS else BINS] += 1
        self.count += 1
        if late > self.max_s:
            self.max_s = late

    def percentile_s(self, q: float) -> float:
        """The ``q``-th percentile (0-100) of the steps' lateness (s; the upper edge of its bin; nan: none yet)."""
        if not self.count:
            return math.nan
        rank = max(1, math.ceil(q / 100.0 * self.count))
        i = int(np.searchsorted(np.cumsum(self._hist), rank))
        return self.max_s if i >= BINS else min((i + 1) * BIN_S, self.max_s)

    def values(self) -> dict[str, str]:
        """``/diagnostics`` values: ``lateness_median_us``, ``lateness_p99_us``, ``lateness_max_us`` (whole run)."""
        if not self.count:
            return {}
        return {f"{self.name}_median_us": f"{self.percentile_s(50) * 1e6:.0f}",
                f"{self.name}_p99_us": f"{self.percentile_s(99) * 1e6:.0f}",
                f"{self.name}_max_us": f"{self.max_s * 1e6:.0f}"}
