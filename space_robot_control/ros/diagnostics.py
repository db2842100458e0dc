"""A node's ``/diagnostics``: a 1 Hz (wall clock) publisher of its counters (rate achieved, misses, drops)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.node import Node

from space_robot_control import collector
from space_robot_control.lateness import Lateness
from space_robot_control.ros.qos import QOS_DIAGNOSTICS

# --------------------------------------------------------------------------------------------------------------
# Diagnostics
# --------------------------------------------------------------------------------------------------------------


class Diagnostics:
    """A 1 Hz (wall clock, steady) ``/diagnostics`` publisher for one node.

    ``count(key)`` increments a counter (``misses``, ``dropped_effort_cmd`` ...); ``tick()`` counts one step of
    the node's main loop, from which the rate achieved over the last period is computed; ``set(key, value)``
    publishes a free value. Counters are totals since start; the status level is WARN when a counter named in
    ``warn_keys`` grew during the last period, else OK. ``expected_rate`` (Hz) is reported alongside.
    ``refresh()``, if given, is called before each status is built (to :meth:`set` current values).

    :func:`run_node` publishes one more status when the node is told to stop, with ``final: true`` among its
    values: the node's totals, which a recording of the run keeps (the 1 Hz statuses miss the last second).
    """

    def __init__(self, node: Node, expected_rate: float | None = None, period: float = 1.0,
                 warn_keys: Sequence[str] | None = None, hardware_id: str = "space_robot_control",
                 refresh: Callable[[], None] | None = None) -> None:
        self._node = node
        self._refresh = refresh
        self._pub = node.create_publisher(DiagnosticArray, "/diagnostics", QOS_DIAGNOSTICS)
        self._expected = expected_rate
        self._counters: dict[str, int] = {}
        self._values: dict[str, str] = {}
        self._last_counters: dict[str, int] = {}
        self._warn_keys = set(warn_keys) if warn_keys is not None else None
        self._hardware_id = hardware_id
        self._ticks = 0
        self._last_ticks = 0
        self._last_wall = time.monotonic()
        self.last_rate = 0.0
        self.lateness: Lateness | None = None  # a real-time loop's: reported as lateness_*_us
        self.work: Lateness | None = None  # a real-time loop's work per step (its start to its end): step_work_*_us
        self._timer = node.create_timer(period, self.publish, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def count(self, key: str, n: int = 1) -> None:
        """Add ``n`` to counter ``key``."""
        self._counters[key] = self._counters.get(key, 0) + n

    def get(self, key: str) -> int:
        """The current total of counter ``key``."""
        return self._counters.get(key, 0)

    def set(self, key: str, value: Any) -> None:
        """Publish ``value`` (str()-ed) under ``key``."""
        self._values[key] = str(value)

    def tick(self, n: int = 1) -> None:
        """Count ``n`` steps of the main loop (the achieved rate is computed from these)."""
        self._ticks += n

    @property
    def ticks(self) -> int:
        """Total steps counted by :meth:`tick`."""
        return self._ticks

    def status(self) -> DiagnosticStatus:
        """Build the current DiagnosticStatus (also updates the achieved-rate window)."""
        if self._refresh is not None:
            self._refresh()
        now = time.monotonic()
        dt = max(now - self._last_wall, 1e-9)
        self.last_rate = (self._ticks - self._last_ticks) / dt
        self._last_wall, self._last_ticks = now, self._ticks
        grew = [k for k, v in self._counters.items()
                if v > self._last_counters.get(k, 0) and (self._warn_keys is None or k in self._warn_keys)]
        self._last_counters = dict(self._counters)
        st = DiagnosticStatus()
        st.name = f"{self._node.get_name()}"
        st.hardware_id = self._hardware_id
        st.level = DiagnosticStatus.WARN if grew else DiagnosticStatus.OK
        st.message = ("increasing: " + ", ".join(sorted(grew))) if grew else "ok"
        kv = [KeyValue(key="rate_achieved_hz", value=f"{self.last_rate:.3f}"),
              KeyValue(key="steps", value=str(self._ticks)),
              KeyValue(key="monotonic_s", value=f"{now:.6f}")]  # CLOCK_MONOTONIC, comparable across processes
        if self._expected is not None:
            kv.append(KeyValue(key="rate_expected_hz", value=f"{self._expected:.3f}"))
        kv += [KeyValue(key=k, value=str(v)) for k, v in sorted(self._counters.items())]
        kv += [KeyValue(key=k, value=v) for k, v in sorted(self._values.items())]
        for timing in (self.lateness, self.work):
            if timing is not None:
                kv += [KeyValue(key=k, value=v) for k, v in timing.values().items()]
        st.values = kv
        return st

    def publish(self, final: bool = False) -> None:
        """Publish one DiagnosticArray now (called by the 1 Hz timer; ``final``: the last one, at the stop)."""
        took = collector.guard()  # (a real-time process with its collector paused: only if objects piled up)
        if took is not None:
            self.count("gc_collections")
            self._node.get_logger().warning(f"the objects the garbage collector tracks grew past {collector.LIMIT}: "
                                            f"collected, in {took * 1e3:.1f} ms (something makes reference cycles)")
        msg = DiagnosticArray()
        msg.header.stamp = self._node.get_clock().now().to_msg()
        st = self.status()
        if final:
            st.values.append(KeyValue(key="final", value="true"))
        msg.status = [st]
        self._pub.publish(msg)


def parse_diagnostics(msg: DiagnosticArray, node_name: str) -> dict[str, str] | None:
    """The key/values of ``node_name``'s status in a DiagnosticArray (``None`` if absent)."""
    for st in msg.status:
        if st.name == node_name or st.name.endswith("/" + node_name):
            return {kv.key: kv.value for kv in st.values}
    return None
