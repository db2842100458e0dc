"""ROS 2 helpers shared by every node of the project (the simulator nodes and the controller node).

Only ``*_node.py`` modules and the experiment runner import this module (it imports rclpy).

Contents
--------
- QoS profiles per topic (see :data:`TOPIC_QOS` for the table) and why they are what they are.
- :class:`ParamSpec` and :func:`declare_parameters`: parameters with ParameterDescriptors (description, range,
  read_only), validated at start-up (a bad value raises :class:`ValueError` with the reason, the node does not
  start) and at run time (an on-set-parameters callback refuses NaN/inf, out-of-range, wrong-length, wrong-type
  values with the reason and keeps the old value).
- :class:`Diagnostics`: a 1 Hz (wall clock) ``/diagnostics`` publisher of counters (rate achieved, misses,
  dropped messages).
- Stamp and time conversions in integer nanoseconds (exact for the simulator's 1 ms grid).
- :func:`run_node`: the ``main()`` wrapper that builds a node, spins it and shuts down cleanly on SIGINT/SIGTERM.

QoS design (DESIGN.md "QoS"; FACTS.md: a BEST_EFFORT publisher never reaches a RELIABLE subscriber)
----------------------------------------------------------------------------------------------------
Every publisher of the project is RELIABLE: a reliable writer matches both reliable and best-effort readers,
so a user's best-effort subscriber still gets data. Publishers keep a deep history (KEEP_LAST 1000 = 1 s at
1 kHz) so that a slow reliable reader (the recorder, a busy Python client) is not overrun by a writer
overwriting a sample before it is acknowledged. Control-path subscribers are RELIABLE with a short history
(KEEP_LAST 10): the lockstep protocol must not lose a state or a command (a lost command is a miss and
changes the trajectory), and in real-time mode the node uses the newest sample only. Consequence for users:
commands to the simulator (``/satellite/wrench_cmd``, ``/arm/effort_cmd``) and ``/contact/wrench`` must be
published RELIABLE.
``/clock`` is published RELIABLE, KEEP_LAST 1000 like the other topics (the recorder must not lose a sample); the
time sources subscribe BEST_EFFORT depth 1 (compatible: they only want the newest).
``/sim/contact_schedule`` is RELIABLE + TRANSIENT_LOCAL (latched), so a node that starts later still gets it.
"""

from __future__ import annotations

import itertools
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import InvalidHandle
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from space_robot_control.cdr import NS_PER_S

# --------------------------------------------------------------------------------------------------------------
# QoS
# --------------------------------------------------------------------------------------------------------------

#: Publishers of states, commands and telemetry: RELIABLE, KEEP_LAST 1000, VOLATILE.
QOS_PUB = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
#: Control-path subscribers (states, commands, coupling, contact): RELIABLE, KEEP_LAST 10, VOLATILE.
QOS_SUB = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
#: ``/sim/`` coupling publishers and subscribers: RELIABLE, KEEP_LAST 1000. Every coupling sample is needed (a
#: lost joint sample stalls the satellite's integration frontier), and a KEEP_LAST history silently drops the
#: oldest sample when the reader is busy for longer than depth / rate (10 samples = 10 ms at 1 kHz: too few).
QOS_COUPLING = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
#: Recorder subscribers: RELIABLE, KEEP_LAST 1000 (1 s at 1 kHz: the worst pause of a slow reader).
QOS_RECORD = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
#: ``/clock`` publisher: RELIABLE, KEEP_LAST 1000. The nodes' time sources subscribe BEST_EFFORT depth 1 (only
#: the newest time matters to them); the depth is for a reliable reader that records every sample (the recorder,
#: ``ros2 bag record``): with depth 1 a reader that falls behind for a moment loses the samples in between.
QOS_CLOCK = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
#: Latched configuration topics (``/sim/contact_schedule``): RELIABLE, TRANSIENT_LOCAL, KEEP_LAST 1.
QOS_LATCHED = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
#: ``/diagnostics``: RELIABLE, KEEP_LAST 10.
QOS_DIAGNOSTICS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

#: Topic -> (publisher QoS, subscriber QoS) used by the project's nodes (documentation and single source).
TOPIC_QOS: dict[str, tuple[QoSProfile, QoSProfile]] = {
    "/satellite/odom": (QOS_PUB, QOS_SUB),
    "/arm/joint_states": (QOS_PUB, QOS_SUB),
    "/satellite/wrench_cmd": (QOS_PUB, QOS_SUB),
    "/satellite/wrench_applied": (QOS_PUB, QOS_SUB),
    "/arm/effort_cmd": (QOS_PUB, QOS_SUB),
    "/contact/wrench": (QOS_PUB, QOS_SUB),
    "/controller/target_pose": (QOS_PUB, QOS_SUB),
    "/sim/arm_to_satellite": (QOS_COUPLING, QOS_COUPLING),
    "/sim/satellite_to_arm": (QOS_COUPLING, QOS_COUPLING),
    "/sim/contact_schedule": (QOS_LATCHED, QOS_LATCHED),
    "/clock": (QOS_CLOCK, QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)),
    "/diagnostics": (QOS_DIAGNOSTICS, QOS_DIAGNOSTICS),
}

# --------------------------------------------------------------------------------------------------------------
# Time
# --------------------------------------------------------------------------------------------------------------


def stamp_to_ns(stamp: TimeMsg) -> int:
    """Nanoseconds of a ``builtin_interfaces/Time`` (exact integer)."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> TimeMsg:
    """A ``builtin_interfaces/Time`` from integer nanoseconds (``ns`` >= 0)."""
    ns = int(ns)
    if ns < 0:
        raise ValueError(f"a stamp cannot be negative: {ns} ns")
    return TimeMsg(sec=ns // NS_PER_S, nanosec=ns % NS_PER_S)


def stamp_to_sec(stamp: TimeMsg) -> float:
    """Seconds (float) of a ``builtin_interfaces/Time``."""
    return int(stamp.sec) + int(stamp.nanosec) * 1e-9


def sec_to_ns(t: float) -> int:
    """Integer nanoseconds of ``t`` seconds, rounded to the nearest ns (1 ms grid points are exact)."""
    if not math.isfinite(t):
        raise ValueError(f"time must be finite, got {t}")
    return round(t * NS_PER_S)


def sec_to_stamp(t: float) -> TimeMsg:
    """A ``builtin_interfaces/Time`` for ``t`` seconds (rounded to the ns)."""
    return ns_to_stamp(sec_to_ns(t))


def ns_to_sec(ns: int) -> float:
    """Seconds (float) of integer nanoseconds."""
    return ns / NS_PER_S


# --------------------------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------------------------

Checker = Callable[[Any], "str | None"]


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name, default (its type fixes the ROS type), description and constraints.

    ``lo``/``hi`` bound a number or every element of a number array (inclusive); ``lengths`` lists the
    allowed lengths of an array; ``choices`` the allowed values of a string; ``check`` is a further
    validator returning a reason string (refused) or ``None`` (accepted); ``read_only`` parameters can only be
    set at start-up (``--ros-args -p`` or a params file); ``empty_type``: the ``ParameterType`` of an empty
    array default (a double array if not given); ``allow_inf``: ``+inf`` is a value (no limit).
    """

    name: str
    default: Any
    description: str
    lo: float | None = None
    hi: float | None = None
    read_only: bool = False
    lengths: tuple[int, ...] | None = None
    choices: tuple[str, ...] | None = None
    check: Checker | None = None
    unit: str = ""
    empty_type: int | None = None
    allow_inf: bool = False
    """Accept ``+inf`` (a limit that is off); NaN and ``-inf`` are still refused."""

    @property
    def ptype(self) -> int:
        """The ROS parameter type implied by the default value.

        An empty array default has none of its own: ``empty_type`` (e.g. ``ParameterType.PARAMETER_STRING_ARRAY``)
        if given, else a double array.
        """
        if self.empty_type is not None and _is_empty_array(self.default):
            return self.empty_type
        return _ros_type(self.default, self.name)

    def descriptor(self) -> ParameterDescriptor:
        """The ParameterDescriptor (description, range, read_only, constraints text)."""
        d = ParameterDescriptor()
        d.name = self.name
        d.type = int(self.ptype)
        d.description = self.description + (f" [{self.unit}]" if self.unit else "")
        d.read_only = self.read_only
        constraints = []
        if self.lo is not None or self.hi is not None:
            constraints.append(f"range [{self.lo}, {self.hi}]")
        if self.lengths is not None:
            constraints.append(f"length in {list(self.lengths)}")
        if self.choices is not None:
            constraints.append(f"one of {list(self.choices)}")
        if self.check is not None and self.check.__doc__:
            constraints.append(self.check.__doc__.strip().splitlines()[0])
        d.additional_constraints = "; ".join(constraints)
        if self.lo is not None and self.hi is not None:
            if d.type == ParameterType.PARAMETER_DOUBLE:
                d.floating_point_range = [FloatingPointRange(from_value=float(self.lo), to_value=float(self.hi),
                                                             step=0.0)]
            elif d.type == ParameterType.PARAMETER_INTEGER:
                d.integer_range = [IntegerRange(from_value=int(self.lo), to_value=int(self.hi), step=0)]
        return d

    def validate(self, value: Any) -> str | None:
        """Return why ``value`` is refused, or ``None`` if it is acceptable."""
        ptype = self.ptype
        numeric = ptype in (ParameterType.PARAMETER_DOUBLE, ParameterType.PARAMETER_INTEGER,
                            ParameterType.PARAMETER_DOUBLE_ARRAY, ParameterType.PARAMETER_INTEGER_ARRAY)
        is_array = ptype in (ParameterType.PARAMETER_DOUBLE_ARRAY, ParameterType.PARAMETER_INTEGER_ARRAY,
                             ParameterType.PARAMETER_STRING_ARRAY, ParameterType.PARAMETER_BOOL_ARRAY)
        try:
            vtype = _ros_type(value, self.name)
        except ValueError as exc:
            return str(exc)
        if vtype != ptype and not (is_array and _is_empty_array(value)):
            hint = ""
            if ptype == ParameterType.PARAMETER_DOUBLE and vtype == ParameterType.PARAMETER_INTEGER:
                hint = f" (write {value}.0, not {value})"
            return f"{self.name} must be of type {_TYPE_NAMES[ptype]}, got {_TYPE_NAMES.get(vtype, vtype)}{hint}"
        items = list(value) if is_array else [value]
        if self.lengths is not None and is_array and len(items) not in self.lengths:
            return f"{self.name} must have {' or '.join(map(str, self.lengths))} values, got {len(items)}"
        if numeric:
            for x in items:
                if not math.isfinite(float(x)) and not (self.allow_inf and float(x) == math.inf):
                    return f"{self.name} must be finite{' or .inf' if self.allow_inf else ''}, got {x}"
                if self.lo is not None and x < self.lo:
                    return f"{self.name} must be >= {self.lo}, got {x}"
                if self.hi is not None and x > self.hi:
                    return f"{self.name} must be <= {self.hi}, got {x}"
        if self.choices is not None:
            for x in items:
                if x not in self.choices:
                    return f"{self.name} must be one of {list(self.choices)}, got {x!r}"
        if self.check is not None:
            reason = self.check(list(value) if is_array else value)
            if reason:
                return f"{self.name}: {reason}"
        return None


_TYPE_NAMES = {
    ParameterType.PARAMETER_BOOL: "bool", ParameterType.PARAMETER_INTEGER: "integer",
    ParameterType.PARAMETER_DOUBLE: "double", ParameterType.PARAMETER_STRING: "string",
    ParameterType.PARAMETER_BOOL_ARRAY: "bool array", ParameterType.PARAMETER_INTEGER_ARRAY: "integer array",
    ParameterType.PARAMETER_DOUBLE_ARRAY: "double array", ParameterType.PARAMETER_STRING_ARRAY: "string array",
    ParameterType.PARAMETER_NOT_SET: "not set", ParameterType.PARAMETER_BYTE_ARRAY: "byte array",
}


def _is_empty_array(value: Any) -> bool:
    return isinstance(value, list | tuple) and len(value) == 0


def _ros_type(value: Any, name: str) -> int:
    """ROS parameter type of a Python value (bool before int: bool is an int in Python)."""
    if value is None:
        return ParameterType.PARAMETER_NOT_SET
    if isinstance(value, bool):
        return ParameterType.PARAMETER_BOOL
    if isinstance(value, int):
        return ParameterType.PARAMETER_INTEGER
    if isinstance(value, float):
        return ParameterType.PARAMETER_DOUBLE
    if isinstance(value, str):
        return ParameterType.PARAMETER_STRING
    if isinstance(value, bytes):
        return ParameterType.PARAMETER_BYTE_ARRAY
    if hasattr(value, "__len__"):
        items = list(value)
        if not items:
            return ParameterType.PARAMETER_DOUBLE_ARRAY
        if all(isinstance(x, bool) for x in items):
            return ParameterType.PARAMETER_BOOL_ARRAY
        if all(isinstance(x, int) and not isinstance(x, bool) for x in items):
            return ParameterType.PARAMETER_INTEGER_ARRAY
        if all(isinstance(x, float) for x in items):
            return ParameterType.PARAMETER_DOUBLE_ARRAY
        if all(isinstance(x, str) for x in items):
            return ParameterType.PARAMETER_STRING_ARRAY
    raise ValueError(f"{name}: unsupported parameter value {value!r}")


def _from_parameter_value(p: Parameter) -> Any:
    """Plain Python value of an rclpy Parameter (arrays as lists)."""
    v = p.value
    if v is None and p.type_ == Parameter.Type.NOT_SET:
        return []  # an empty array (YAML ``[]`` and empty defaults come in as NOT_SET)
    if v is not None and not isinstance(v, str | bytes | bool | int | float):
        v = list(v)
    return v


@dataclass
class ParameterSet:
    """Current validated values of a node's parameters, kept in step with the node by :func:`declare_parameters`.

    Read values as ``params["mass"]`` or ``params.mass``. ``on_change(changes)`` (if given) is called after a
    run-time change was accepted, with ``{name: new_value}``; it may raise ``ValueError`` to refuse.
    """

    specs: dict[str, ParamSpec]
    values: dict[str, Any] = field(default_factory=dict)
    group_check: Callable[[dict[str, Any]], str | None] | None = None
    on_change: Callable[[dict[str, Any]], None] | None = None

    def __getitem__(self, name: str) -> Any:
        """The current value of parameter ``name``."""
        return self.values[name]

    def __getattr__(self, name: str) -> Any:
        """Attribute access to the current values."""
        values = self.__dict__.get("values", {})
        if name in values:
            return values[name]
        raise AttributeError(name)

    def validate_changes(self, changes: dict[str, Any]) -> str | None:
        """Why ``changes`` would be refused (each value, then the whole set), or ``None``."""
        for name, value in changes.items():
            spec = self.specs.get(name)
            if spec is None:
                continue
            reason = spec.validate(value)
            if reason:
                return reason
        if self.group_check is not None:
            merged = {**self.values, **{k: v for k, v in changes.items() if k in self.specs}}
            reason = self.group_check(merged)
            if reason:
                return reason
        return None

    def on_set(self, parameters: list[Parameter]) -> SetParametersResult:
        """The on-set-parameters callback: validate all, keep old values on refusal, give the reason."""
        changes: dict[str, Any] = {}
        for p in parameters:
            spec = self.specs.get(p.name)
            if spec is None:
                continue
            if spec.read_only:
                return SetParametersResult(successful=False,
                                           reason=f"{p.name} is read-only (set it at start-up)")
            changes[p.name] = _from_parameter_value(p)
        reason = self.validate_changes(changes)
        if reason:
            return SetParametersResult(successful=False, reason=reason)
        if changes and self.on_change is not None:
            try:
                self.on_change(changes)
            except ValueError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        self.values.update(changes)
        return SetParametersResult(successful=True, reason="")


def declare_parameters(
    node: Node,
    specs: Iterable[ParamSpec],
    group_check: Callable[[dict[str, Any]], str | None] | None = None,
    on_change: Callable[[dict[str, Any]], None] | None = None,
) -> ParameterSet:
    """Declare ``specs`` on ``node`` with descriptors, validate the start-up values and install the callback.

    Raises ``ValueError`` naming the parameter and the reason if a start-up value (default, params file or
    ``-p``) is refused: wrong type (a YAML ``5`` for a double), NaN/inf, out of range, wrong length, a failed
    ``check`` or ``group_check`` (cross-parameter: e.g. a non-positive-definite inertia).
    """
    spec_map = {s.name: s for s in specs}
    pset = ParameterSet(specs=spec_map, group_check=group_check, on_change=on_change)
    for spec in spec_map.values():
        try:
            # ranges are enforced by our validator (which also catches NaN); declare with the descriptor
            # an empty array default would be typed BYTE_ARRAY by rclpy: declare it by type (NOT_SET == [])
            default = Parameter.Type(int(spec.ptype)) if _is_empty_array(spec.default) else spec.default
            param = node.declare_parameter(spec.name, default, spec.descriptor())
        except Exception as exc:  # rclpy raises several exception types; all mean "refused"
            raise ValueError(f"parameter {spec.name} refused: {_exception_reason(exc, spec)}") from exc
        value = _from_parameter_value(param)
        reason = spec.validate(value)
        if reason:
            raise ValueError(f"parameter refused: {reason}")
        pset.values[spec.name] = value
    if group_check is not None:
        reason = group_check(dict(pset.values))
        if reason:
            raise ValueError(f"parameters refused: {reason}")
    node.add_on_set_parameters_callback(pset.on_set)
    return pset


def _exception_reason(exc: Exception, spec: ParamSpec) -> str:
    text = str(exc) or type(exc).__name__
    if type(exc).__name__ == "InvalidParameterTypeException":
        text = f"must be of type {_TYPE_NAMES[spec.ptype]} ({text})"
        if spec.ptype == ParameterType.PARAMETER_DOUBLE:
            text += "; write a float such as 5.0, not 5"
    return text


def check_positive_definite(values: Sequence[float]) -> str | None:
    """Inertia: 3 values (Ixx, Iyy, Izz) or 6 (Ixx, Iyy, Izz, Ixy, Ixz, Iyz), positive definite."""
    v = [float(x) for x in values]
    if len(v) == 3:
        mat = np.diag(v)
    elif len(v) == 6:
        ixx, iyy, izz, ixy, ixz, iyz = v
        mat = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    else:
        return f"needs 3 or 6 values, got {len(v)}"
    if not np.all(np.isfinite(mat)):
        return "must be finite"
    eig = np.linalg.eigvalsh(mat)
    if eig[0] <= 0.0:
        return f"not positive definite (eigenvalues {eig.round(6).tolist()})"
    return None


def inertia_matrix(values: Sequence[float]) -> Any:
    """3x3 inertia matrix from 3 (diagonal) or 6 (Ixx, Iyy, Izz, Ixy, Ixz, Iyz) values (kg m^2)."""
    v = [float(x) for x in values]
    if len(v) == 3:
        return np.diag(v)
    ixx, iyy, izz, ixy, ixz, iyz = v
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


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
        st.values = kv
        return st

    def publish(self, final: bool = False) -> None:
        """Publish one DiagnosticArray now (called by the 1 Hz timer; ``final``: the last one, at the stop)."""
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


# --------------------------------------------------------------------------------------------------------------
# A lean single-threaded executor
# --------------------------------------------------------------------------------------------------------------


class LeanExecutor:
    """A single-threaded executor for the project's nodes: one wait, then EVERY ready callback, no Tasks.

    Why: rclpy's ``SingleThreadedExecutor.spin_once`` rebuilds its wait set from every entity of the node (each
    subscription, timer, parameter service and QoS event handler, each entered as a context manager) for every
    callback it runs, wraps the callback in a Task/coroutine, and triggers its own guard condition twice per
    callback, which makes the next wait return at once and rebuild again. With ~30 entities per node that is
    about 0.1-0.3 ms of Python per message, the dominant cost of a lockstep step (bench/lockstep.py).

    This executor caches the entity lists (rebuilt only after ``wake()``, which rclpy's Node calls whenever an
    entity is created or destroyed), waits once on a reused ``rcl`` wait set, then takes and runs everything that
    is ready: a message of each ready subscription, timers, guard conditions, and, at least every
    ``housekeeping_period`` s, the services (the parameter services keep working) and waitables (QoS event
    handlers). Callbacks are called directly; a callback that returns a coroutine is run to completion (it may
    not await anything pending).

    Supported: subscriptions, timers, services, guard conditions, waitables (not service clients: the project's
    nodes have none; a node with one is refused). Single-threaded only: entities must be created and destroyed
    from the thread that spins. Callback groups are ignored (everything runs in this one thread, in turn).
    The interface used by the nodes matches rclpy's executors: ``add_node``, ``remove_node``, ``spin_once``,
    ``spin``, ``wake``, ``shutdown``, ``context``.
    """

    def __init__(self, context: Any = None, housekeeping_period: float = 0.05) -> None:
        from rclpy.guard_condition import GuardCondition
        from rclpy.impl.implementation_singleton import rclpy_implementation
        from rclpy.signals import SignalHandlerGuardCondition
        from rclpy.utilities import get_default_context

        self._rclpy = rclpy_implementation
        self._context = context if context is not None else get_default_context()
        self._nodes: list[Node] = []
        self._guard = GuardCondition(None, None, context=self._context)
        self._sigint_gc = SignalHandlerGuardCondition(self._context)
        self._context.on_shutdown(self.wake)
        self.housekeeping_period = housekeeping_period
        self._next_house = -math.inf
        self._dirty = True
        self._is_shutdown = False
        self._wait_set: Any = None
        self._subs: list[Any] = []
        self._timers: list[Any] = []
        self._services: list[Any] = []
        self._guards: list[Any] = []
        self._waitables: list[Any] = []

    @property
    def context(self) -> Any:
        """The rclpy Context of this executor."""
        return self._context

    def add_node(self, node: Node) -> bool:
        """Serve ``node``'s callbacks from this executor (``True`` if it was not served yet)."""
        if node in self._nodes:
            return False
        self._nodes.append(node)
        node.executor = self  # rclpy's Node calls wake() when its entities change
        self.wake()
        return True

    def remove_node(self, node: Node) -> None:
        """Stop serving ``node``."""
        if node in self._nodes:
            self._nodes.remove(node)
            self.wake()

    def get_nodes(self) -> list[Node]:
        """The nodes served."""
        return list(self._nodes)

    def wake(self) -> None:
        """Entities changed (or shutdown): rebuild the wait set before the next wait, and end the current one."""
        self._dirty = True
        guard = self._guard
        if guard is not None:
            try:
                guard.trigger()
            except Exception:  # noqa: BLE001 - destroyed at shutdown
                pass

    def _rebuild(self) -> None:
        subs, timers, services, guards, waitables = [], [], [], [], []
        for node in self._nodes:
            if next(iter(node.clients), None) is not None:
                raise RuntimeError(f"LeanExecutor does not serve service clients (node {node.get_name()})")
            # (handle, entity, pointer): the pointers are what a wait reports ready (each .pointer is a C call)
            subs += [(s.handle, s, s.handle.pointer) for s in node.subscriptions]
            timers += [(t.handle, t, t.handle.pointer) for t in node.timers]
            services += [(s.handle, s, s.handle.pointer) for s in node.services]
            guards += [(g.handle, g, g.handle.pointer) for g in node.guards]
            waitables += list(node.waitables)
        n_events = 0
        n_subs, n_guards, n_timers, n_services = len(subs), len(guards) + 2, len(timers), len(services)
        for w in waitables:
            k = w.get_num_entities()
            n_subs += k.num_subscriptions
            n_guards += k.num_guard_conditions
            n_timers += k.num_timers
            n_services += k.num_services
            n_events += k.num_events
        self._subs, self._timers, self._services, self._guards, self._waitables = (
            subs, timers, services, guards, waitables)
        self._own_guards = (self._guard.handle, self._sigint_gc.handle)
        self._wait_set = self._rclpy.WaitSet(n_subs, n_guards, n_timers, 0, n_services, n_events,
                                             self._context.handle)
        self._dirty = False

    def spin_once(self, timeout_sec: float | None = None) -> int:
        """Wait up to ``timeout_sec`` (``None``: forever; 0: do not block), run all ready callbacks; return how many.

        Subscriptions, timers and guard conditions are in every wait. The housekeeping entities (parameter
        services, QoS event handlers) are in a wait at least every ``housekeeping_period`` s (the wait is cut
        short to that): a parameter request or an incompatible-QoS warning is served within that period, and a
        1 kHz loop does not pay for ~20 rarely ready entities in every wait.
        """
        if self._is_shutdown or not context_ok(self._context):
            return 0
        if self._dirty:
            self._rebuild()
        ws = self._wait_set
        ws.clear_entities()
        for h, _, _ in self._subs:
            ws.add_subscription(h)
        for h in self._own_guards:
            ws.add_guard_condition(h)
        for h, _, _ in self._guards:
            ws.add_guard_condition(h)
        for h, _, _ in self._timers:
            ws.add_timer(h)
        now = time.monotonic()
        house = now >= self._next_house
        if house:
            self._next_house = now + self.housekeeping_period
            for h, _, _ in self._services:
                ws.add_service(h)
            for w in self._waitables:
                w.add_to_wait_set(ws)
            timeout_ns = -1 if timeout_sec is None else max(0, int(timeout_sec * 1e9))
        else:
            left = self._next_house - now
            timeout_ns = int(1e9 * (left if timeout_sec is None or timeout_sec > left else max(0.0, timeout_sec)))
        ws.wait(timeout_ns)
        if not context_ok(self._context):
            return 0
        ran = 0
        subs_ready = ws.get_ready_entities("subscription")
        if subs_ready:
            for h, sub, ptr in self._subs:
                if ptr in subs_ready:
                    # one message per ready subscription and wait (as rclpy): a queue that holds more keeps the
                    # subscription ready, so the next wait returns at once
                    taken = h.take_message(sub.msg_type, sub.raw)
                    if taken is None:
                        continue
                    cb = sub.callback
                    _finish(cb(taken[0]) if sub._callback_type is sub.CallbackType.MessageOnly else cb(*taken))
                    ran += 1
                    if self._dirty:  # a callback created or destroyed entities: stop, rebuild next time
                        return ran
        if self._timers:
            timers_ready = ws.get_ready_entities("timer")
            for h, tmr, ptr in self._timers:
                if ptr in timers_ready and h.is_timer_ready():
                    h.call_timer()
                    _finish(tmr.callback())
                    ran += 1
                    if self._dirty:
                        return ran
        if self._guards:
            guards_ready = ws.get_ready_entities("guard_condition")
            for _, gc, ptr in self._guards:
                if ptr in guards_ready and gc.callback is not None:
                    _finish(gc.callback())
                    ran += 1
                    if self._dirty:
                        return ran
        if house:
            services_ready = ws.get_ready_entities("service") if self._services else ()
            for h, srv, ptr in self._services:
                if ptr in services_ready:
                    request, header = h.service_take_request(srv.srv_type.Request)
                    if header is None:
                        continue
                    response = _finish(srv.callback(request, srv.srv_type.Response()))
                    srv.send_response(response, header)
                    ran += 1
                    if self._dirty:
                        return ran
            for w in self._waitables:
                if w.is_ready(ws):
                    _finish(w.execute(w.take_data()))
                    ran += 1
                    if self._dirty:
                        return ran
        return ran

    def spin(self) -> None:
        """Spin until the context is shut down (or :meth:`shutdown`)."""
        while not self._is_shutdown and context_ok(self._context):
            self.spin_once(0.5)

    def shutdown(self, timeout_sec: float | None = None) -> bool:
        """Stop serving and release the guard conditions."""
        self._is_shutdown = True
        for node in list(self._nodes):
            self.remove_node(node)
        for attr in ("_guard", "_sigint_gc"):
            gc = getattr(self, attr)
            if gc is not None:
                try:
                    gc.destroy()
                except Exception:  # noqa: BLE001 - already gone at shutdown
                    pass
                setattr(self, attr, None)
        return True


def _finish(result: Any) -> Any:
    """The value of a callback: a coroutine is run to completion (it must not wait for anything)."""
    send = getattr(result, "send", None)
    if send is None or not hasattr(result, "__await__"):
        return result
    try:
        send(None)
    except StopIteration as stop:
        return stop.value
    result.close()
    raise RuntimeError("LeanExecutor: a coroutine callback awaited something pending (not supported)")


# --------------------------------------------------------------------------------------------------------------
# Lockstep helpers
# --------------------------------------------------------------------------------------------------------------


def context_ok(context: Any) -> bool:
    """``context.ok()`` (not shut down) from the C context itself, for loops that ask it every step.

    rclpy's ``Context.ok`` takes a Python lock and enters the handle as a context manager around the same C call:
    10 us against 2.5 us for the call alone on this machine (2026-12-22, while a main job ran). A context that
    was never initialized, or whose handle is destroyed, is not ok.
    """
    handle = context.handle
    if handle is None:
        return False
    try:
        return handle.ok()
    except InvalidHandle:
        return False


def raw_publisher(publisher: Any) -> Callable[[bytes], None]:
    """The C-level publish of ``publisher`` for pre-serialized CDR ``bytes`` (a node's hot path).

    It is what rclpy's ``Publisher.publish`` calls for bytes, without that method's Python around it: a
    ``with`` on the publisher's handle (which keeps another thread from destroying it mid-publish) and two type
    checks. The ``with`` alone is about half of a publish with nobody matched (7 of 14-18 us on this machine,
    2026-12-22). The nodes that use this publish from one thread and destroy their publishers on that thread
    only. Anything but ``bytes`` raises ``TypeError``, as ``publish`` does.
    """
    return publisher.handle.publish_raw


class StampedInbox:
    """Messages keyed by their stamp (integer ns), for the lockstep protocol (match a reply to a state).

    ``put`` stores a value under its stamp (keeping at most ``maxlen``, dropping the oldest); ``take(t)``
    returns and removes the value stamped exactly ``t`` and discards every older one (a late reply to a past
    step is useless); ``latest`` is the newest value by stamp (real-time mode: latest-value input).
    """

    def __init__(self, maxlen: int = 256) -> None:
        self._items: dict[int, Any] = {}
        self._maxlen = maxlen
        self.latest_ns: int | None = None
        self.latest_value: Any = None
        self.latest_wall: float = -math.inf

    def put(self, stamp_ns: int, value: Any) -> None:
        """Store ``value`` under ``stamp_ns`` (a duplicate stamp replaces the older value)."""
        self._items[stamp_ns] = value
        if len(self._items) > self._maxlen:
            del self._items[min(self._items)]
        if self.latest_ns is None or stamp_ns >= self.latest_ns:
            self.latest_ns, self.latest_value, self.latest_wall = stamp_ns, value, time.monotonic()

    def has(self, stamp_ns: int) -> bool:
        """Whether a value stamped ``stamp_ns`` is waiting."""
        return stamp_ns in self._items

    def take(self, stamp_ns: int) -> Any:
        """Remove and return the value stamped ``stamp_ns`` (``None`` if absent); drop all older values."""
        value = self._items.pop(stamp_ns, None)
        for k in [k for k in self._items if k < stamp_ns]:
            del self._items[k]
        return value

    def pop_until(self, stamp_ns: int) -> list[tuple[int, Any]]:
        """Remove and return every ``(stamp, value)`` stamped ``<= stamp_ns``, oldest first."""
        keys = sorted(k for k in self._items if k <= stamp_ns)
        return [(k, self._items.pop(k)) for k in keys]

    def clear(self) -> None:
        """Forget everything."""
        self._items.clear()
        self.latest_ns, self.latest_value, self.latest_wall = None, None, -math.inf


def drain(executor: Any, progress: Callable[[], int], max_callbacks: int = 1000) -> int:
    """Run the callbacks that are ready now, without blocking; return how many made ``progress``.

    ``progress()`` is a counter the node's callbacks increment (e.g. messages received). rclpy's ``spin_once``
    runs at most one callback, so this loops until a non-blocking ``spin_once`` ran nothing that counted. A loop
    that is behind its schedule must still take its messages (a zero ``spin_until`` timeout would not).
    """
    start = progress()
    for _ in range(max_callbacks):
        before = progress()
        executor.spin_once(timeout_sec=0.0)
        if progress() == before:
            break
    return progress() - start


def spin_until(executor: Any, done: Callable[[], bool], timeout: float) -> bool:
    """Spin ``executor`` until ``done()`` is true or ``timeout`` wall seconds passed; return ``done()``.

    ``done`` is checked before the first wait, so a reply that already arrived costs nothing.
    """
    if done():
        return True
    deadline = time.monotonic() + timeout
    while context_ok(executor.context):
        remaining = deadline - time.monotonic()
        if remaining <= 0.0:
            return done()
        executor.spin_once(timeout_sec=remaining)
        if done():
            return True
    return done()


# --------------------------------------------------------------------------------------------------------------
# main() wrapper
# --------------------------------------------------------------------------------------------------------------


class StopSignals:
    """SIGINT and SIGTERM handled by the process itself (start rclpy with ``SignalHandlerOptions.NO``).

    A context manager: inside, each signal is appended to :attr:`received` and ``action(count)`` is called with
    the number received so far (in the main thread, between two Python steps); on exit the previous handlers are
    restored. Used by :func:`run_node` (flush, then shut down) and the recorder (drain, then close the bag).
    """

    def __init__(self, action: Callable[[int], None] | None = None) -> None:
        self.received: list[int] = []
        self._action = action
        self._old: dict[int, Any] = {}

    def _on_signal(self, signum: int, _frame: object) -> None:
        self.received.append(signum)
        if self._action is not None:
            self._action(len(self.received))

    def __enter__(self) -> StopSignals:
        self._old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *exc: object) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


FLUSH_TIMEOUT = 5.0
"""On SIGINT/SIGTERM: longest wait (s, all publishers together) for the reliable readers to acknowledge.

A reader acknowledges in reply to the writer's heartbeats: every 100 ms with the project's Fast DDS profile
(``config/fastdds.xml``; the wait takes about 0.07 s), every 3 s with Fast DDS's default (2.4 s). A reader that
could not take a sample when it came (it was frozen, or its queue was full) gets it again after such a heartbeat
too: the wait covers the default as well."""


def flush_publishers(node: Node, timeout: float = FLUSH_TIMEOUT,
                     cancelled: Callable[[], bool] | None = None,
                     waiting: Callable[[str, float], None] | None = None, notice_after: float = 0.5) -> list[str]:
    """Wait until every reliable reader acknowledged what ``node`` published (at most ``timeout`` s in all).

    A reliable writer keeps each sample until its readers have it; a process that exits first takes the samples
    still in flight with it. The recorder, a few ms behind on a loaded machine, would miss the last messages of
    a run (seen: the last 40 joint states of a lockstep run). Waits in slices of at most 50 ms and gives up as
    soon as ``cancelled()`` is true (a second signal). ``waiting(topic, seconds_left)`` is called once, when the
    wait has lasted ``notice_after`` s (long enough to be noticed). Returns the topics not confirmed: the one
    whose wait timed out or was cancelled and those not waited for after it (empty: every reader acknowledged
    everything).
    """
    from rclpy.duration import Duration

    deadline = time.monotonic() + timeout
    pubs = list(node.publishers)
    for i, pub in enumerate(pubs):
        while True:
            if cancelled is not None and cancelled():
                return [p.topic_name for p in pubs[i:]]
            left = deadline - time.monotonic()
            try:
                if pub.wait_for_all_acked(Duration(nanoseconds=int(max(0.0, min(left, 0.05)) * 1e9))):
                    break
            except Exception:  # noqa: BLE001 - a publisher destroyed or a context gone: nothing left to wait for
                return [p.topic_name for p in pubs[i:]]
            if left <= 0.05:
                return [p.topic_name for p in pubs[i:]]
            if waiting is not None and timeout - left >= notice_after:
                waiting(pub.topic_name, left)
                waiting = None
    return []


class StepGuard:
    """A stop signal that comes while a step's messages go out is handled once they all have gone.

    ``with node.step_guard: pub_a.publish(...); pub_b.publish(...)``: :func:`run_node`'s stop handler, which runs
    between two Python steps of the main thread, anywhere, defers itself to the end of the block. Else a stop
    could fall between two messages of one step that other nodes wait for together (the arm's coupling sample
    and its joint state at a satellite tick: the satellite would make the odometry of a step whose joint state
    never came, and count the controller's missing answer as a miss). Only for blocks that do not wait.
    """

    def __init__(self) -> None:
        self.depth = 0  # nested blocks: the outermost one's end runs the deferred stop
        self.deferred: Callable[[], None] | None = None

    @property
    def active(self) -> bool:
        """Inside a block."""
        return self.depth > 0

    def __enter__(self) -> StepGuard:
        self.depth += 1
        return self

    def __exit__(self, *exc: object) -> None:
        self.depth -= 1  # first: at depth 0 a signal from here on is handled at once, not deferred
        if self.depth == 0:
            deferred, self.deferred = self.deferred, None
            if deferred is not None:
                deferred()


PARENT_ENV = "SPACE_ROBOT_DIE_WITH_PARENT"
"""Set by a runner (:mod:`satellite_sim.suite`) to its pid in its nodes' environment: see :func:`die_with_parent`."""


def die_with_parent(parent: int | None = None) -> None:
    """SIGTERM this process when its parent dies, if :data:`PARENT_ENV` (or ``parent``) names the parent (Linux).

    A runner killed outright (SIGKILL, the OOM killer) cannot stop its nodes; without this they went on forever
    (a lockstep arm has no end of its own: two orphaned suites were seen running 14 minutes later, at full CPU, and
    one's recorder took the traffic of a new suite that drew the same ROS domain). SIGTERM stops a node as Ctrl-C
    does: the recorder finalises its bag. ``prctl(PR_SET_PDEATHSIG)``, then a check that the parent is still the
    one named (it may have died before the call). Nodes started by hand do not have the variable.
    """
    want = str(parent) if parent is not None else os.environ.get(PARENT_ENV, "")
    if not want.isdigit() or not sys.platform.startswith("linux"):
        return
    import ctypes

    pr_set_pdeathsig = 1
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)
    if os.getppid() != int(want):
        os.kill(os.getpid(), signal.SIGTERM)


def init_ros(args: list[str], who: str) -> bool:
    """``rclpy.init`` for a node's process (rclpy's signal handlers off); False if it cannot start.

    Then it has said why on stderr, instead of a traceback: a ``--params-file`` that does not exist, or rcl's own
    reason (e.g. a params file it cannot parse).
    """
    from rclpy.signals import SignalHandlerOptions

    die_with_parent()
    for flag, value in itertools.pairwise(args):
        if flag == "--params-file" and not Path(value).is_file():
            print(f"{who}: cannot start: params file {value}: no such file", file=sys.stderr, flush=True)
            return False
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # noqa: BLE001 - rclpy raises RCLError and others; each means "cannot start"
        print(f"{who}: cannot start: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}",
              file=sys.stderr, flush=True)
        return False
    return True


def run_node(node_cls: Callable[..., Node], args: list[str] | None = None) -> int:
    """Build ``node_cls()``, spin it, and shut down cleanly on SIGINT/SIGTERM; return the exit code.

    A node may define ``run()`` (its own loop, e.g. the lockstep loop; it must return when ``rclpy.ok()`` is
    false); otherwise it is spun with a :class:`LeanExecutor`. A ``ValueError`` from the constructor (refused
    parameters) is printed as ``<node>: refused: <reason>`` on stderr and gives exit code 2.

    SIGINT/SIGTERM: this function's own handlers (rclpy's are off; inside a node's :class:`StepGuard` block the
    first signal is handled at the block's end), which first publish the node's final
    ``/diagnostics`` status (its totals, ``final: true``; for a node with a :class:`Diagnostics` as ``diag``),
    then let the reliable readers acknowledge what the node published (:func:`flush_publishers`, at most
    :data:`FLUSH_TIMEOUT` s, logged once the wait is noticeable; a second signal cuts it short within 50 ms),
    then have a thread shut the context down, which ends the node's loop.
    The handler runs in the main thread between two of its Python steps, within a wait of the executor (at most
    its housekeeping period), so the node publishes nothing more while it waits.
    """
    from space_robot_control.paths import use_dds_profile

    use_dds_profile()  # config/fastdds.xml: a stop's wait for acknowledgements takes 0.07 s, not 2.4 s
    if not init_ros(list(args if args is not None else sys.argv), getattr(node_cls, "__name__", "node")):
        return 2
    node: Node | None = None
    shutter: list[threading.Thread] = []

    def on_signal(count: int) -> None:
        guard = getattr(node, "step_guard", None)
        if isinstance(guard, StepGuard):
            if count == 1 and guard.active:
                guard.deferred = lambda: on_signal(count)  # after the step's last message (see StepGuard)
                return
            guard.deferred = None  # a second signal: stop at once (no final report and no wait, as documented)
        if count == 1 and node is not None:
            diag = getattr(node, "diag", None)
            if isinstance(diag, Diagnostics):
                try:  # the node's totals, before the flush (so the readers get them too)
                    diag.publish(final=True)
                except Exception as exc:  # noqa: BLE001 - stopping must not fail on a report
                    node.get_logger().warning(f"final diagnostics not published: {exc!r}")
            log = node.get_logger()

            def waiting(topic: str, seconds: float) -> None:
                log.info(f"stopping: waiting up to {seconds:.1f} s more for the reliable readers of {topic} (and of "
                         "the node's other topics) to acknowledge; a second Ctrl-C (SIGINT/SIGTERM) stops at once")

            left = flush_publishers(node, cancelled=lambda: len(stops.received) > 1, waiting=waiting)
            if left:
                node.get_logger().warning(f"stopping with samples not acknowledged by every reliable reader of {left}")
        # Not rclpy.try_shutdown() here: this handler runs between two Python steps of the main thread, which may
        # be inside Context.ok() holding the context's lock that try_shutdown takes (seen: the node hung for
        # good). A thread takes the lock once the interrupted call has let it go, and shuts the context down.
        # Usually the lock is free and the thread is done at once: waiting for it (briefly, since it may need the
        # lock the interrupted call holds) keeps the loop from running another step after the flush.
        if not shutter:
            shutter.append(threading.Thread(target=rclpy.try_shutdown, name="stop_signal_shutdown", daemon=True))
            shutter[0].start()
            shutter[0].join(timeout=0.1)

    with StopSignals(on_signal) as stops:
        code = 0
        try:
            try:
                node = node_cls()
            except ValueError as exc:
                print(f"{getattr(node_cls, '__name__', 'node')}: refused: {exc}", file=sys.stderr, flush=True)
                return 2
            runner = getattr(node, "run", None)
            if callable(runner):
                runner()
            else:
                executor = LeanExecutor(context=node.context)
                executor.add_node(node)
                executor.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except Exception:
            if rclpy.ok():
                raise
            # SIGINT/SIGTERM shut the context down under a running loop (e.g. mid-publish): a clean stop
        finally:
            if shutter:
                shutter[0].join(timeout=FLUSH_TIMEOUT)
            if node is not None:
                try:
                    closer = getattr(node, "close", None)
                    if callable(closer):
                        closer()
                    node.destroy_node()
                except Exception:  # noqa: BLE001 - best effort at shutdown
                    pass
            rclpy.try_shutdown()
    return code


def ignore_sigpipe() -> None:
    """Restore the default SIGPIPE action (so a closed stdout pipe ends a node quietly)."""
    if hasattr(signal, "SIGPIPE"):
        signal.signal(signal.SIGPIPE, signal.SIG_DFL)


def time_source_mismatch(lockstep: bool, use_sim_time: bool, clock_master: bool = False) -> str | None:
    """Why ``use_sim_time`` does not fit the node's mode (DESIGN.md "Time"), or None when it does.

    In lockstep the clock master (the arm node) publishes ``/clock`` and runs on the wall clock; every other node
    runs on ``/clock``. In real time nobody publishes ``/clock`` and every node runs on the system clock.
    """
    if clock_master and use_sim_time:
        return ("use_sim_time is true, but this node is the clock master (it publishes /clock in lockstep) and runs "
                "on the wall clock: set use_sim_time: false")
    if clock_master:
        return None
    if lockstep and not use_sim_time:
        return ("mode lockstep with use_sim_time false: this node's ROS time is the wall clock while the simulation "
                "stamps simulated time, so its /diagnostics (and a recorder's log times) mix the two clocks: set "
                "use_sim_time: true (as the params files in config/ do)")
    if not lockstep and use_sim_time:
        return ("mode realtime with use_sim_time true: nobody publishes /clock in real time, so this node's ROS time "
                "stands still: set use_sim_time: false")
    return None


def warn_time_source(node: Node, lockstep: bool, clock_master: bool = False) -> str | None:
    """Log :func:`time_source_mismatch` for ``node`` as a warning at start-up; return it."""
    reason = time_source_mismatch(lockstep, bool(node.get_parameter("use_sim_time").value), clock_master)
    if reason is not None:
        node.get_logger().warning(reason)
    return reason


class ClockFeed:
    """The ROS time of a ``use_sim_time`` node fed from the time it already knows, instead of ``/clock``.

    For a node that knows the simulated time from the messages it handles (plant time, stamps): :meth:`detach`
    drops rclpy's ``/clock`` subscription, so the node is not woken every simulated millisecond by ``/clock``, and
    :meth:`set` gives that time to the node's TimeSource, as a ``/clock`` message would. Relies on rclpy's
    private ``_time_source._clock_sub`` (rclpy 7.1.6).
    """

    def __init__(self, time_source: Any) -> None:
        """Feed ``time_source`` (use :meth:`detach`)."""
        from rosgraph_msgs.msg import Clock as ClockMsg

        self._ts = time_source
        self._msg = ClockMsg()

    @classmethod
    def detach(cls, node: Node) -> ClockFeed | None:
        """Drop ``node``'s ``/clock`` subscription and return a feed for its time (None: nothing done)."""
        ts = getattr(node, "_time_source", None)
        sub = getattr(ts, "_clock_sub", None)
        if ts is None or sub is None or not ts.ros_time_is_active:
            return None
        node.destroy_subscription(sub)
        ts._clock_sub = None
        return cls(ts)

    def set(self, stamp: Any) -> None:
        """Set the ROS time to ``stamp`` (builtin_interfaces/Time)."""
        self._msg.clock = stamp
        self._ts.clock_callback(self._msg)

    def set_ns(self, t_ns: int) -> None:
        """Set the ROS time to ``t_ns`` (integer nanoseconds)."""
        c = self._msg.clock
        c.sec, c.nanosec = t_ns // 1_000_000_000, t_ns % 1_000_000_000
        self._ts.clock_callback(self._msg)
