"""What the facility's nodes (satellite, arm, contact) share: the ``/sim/`` coupling, commands, schedules, waits.

The satellite and arm nodes run the two parts of the split plant (:mod:`satellite_sim.plant`) and exchange its
messages on the ``/sim/`` topics below; they rebuild the same robot model, take their stamped commands alike
(:class:`CommandInput`), keep their real-time grids alike (:class:`RealTimeSchedule`), and wait at start-up for
the participants of their protocol. Their parameters: :mod:`satellite_sim.node_params`.

``/sim/`` coupling topics (all std_msgs/Float64MultiArray, flat layouts of :mod:`satellite_sim.plant`; the
plant time ``t`` travels in the data, so the coupling is independent of the ROS clock):

=============================  ==========================  =======================================  ==========
topic                          publisher -> subscriber     content                                   QoS
=============================  ==========================  =======================================  ==========
``/sim/arm_to_satellite``      arm -> satellite, 1 kHz     :class:`ArmToSatellite` (flat float64)     QOS_COUPLING
``/sim/satellite_to_arm``      satellite -> arm, 250 Hz    :class:`SatelliteToArm` (flat float64)     QOS_COUPLING
``/sim/satellite_config``      satellite -> arm, latched   :data:`CONFIG_FIELDS` (21 float64)        QOS_LATCHED
``/sim/contact_schedule``      contact -> arm, latched     see :mod:`satellite_sim.contact_node`     QOS_LATCHED
=============================  ==========================  =======================================  ==========

``/sim/arm_to_satellite`` carries one or more samples concatenated (22 float64 each, oldest first): in lockstep the
arm node sends the samples of a satellite period together at the tick (one message per 4 ms), in real time each
sample as it is computed (the composed facility hands them over in process and still publishes them). Everything
is published as pre-serialized CDR bytes.

The momentum split needs the full mass properties in both nodes: the satellite node owns the satellite's mass,
inertia and initial base state (its parameters) and publishes them latched on ``/sim/satellite_config``; the arm
node builds its model from them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pinocchio as pin
from geometry_msgs.msg import WrenchStamped
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from std_msgs.msg import Float64MultiArray

from space_robot_control.lateness import Lateness
from space_robot_control.model import SpaceRobotModel
from space_robot_control.ros.cdr import (
    TemplateDecoder,
    float64_multiarray_values,
)
from space_robot_control.ros.diagnostics import Diagnostics
from space_robot_control.ros.executor import StampedInbox, context_ok, drain, spin_until
from space_robot_control.ros.params import inertia_matrix

ARM_TO_SAT_TOPIC = "/sim/arm_to_satellite"
SAT_TO_ARM_TOPIC = "/sim/satellite_to_arm"
SAT_CONFIG_TOPIC = "/sim/satellite_config"

#: Layout of ``/sim/satellite_config``.
CONFIG_FIELDS = ("period", "mass", "ixx", "iyy", "izz", "ixy", "ixz", "iyz", "px", "py", "pz", "qx", "qy", "qz", "qw",
                 "vx", "vy", "vz", "wx", "wy", "wz")
MAX_CATCH_UP = 20
"""Real time: steps behind the wall clock beyond which a schedule is re-anchored (counted)."""
GRID_SPIN = 100e-6
"""s: real time, the last stretch before a deadline that a loop spins instead of waiting."""



# ----------------------------------------------------------------------------------------------- shared helpers
def build_robot(mass: float | None = None, inertia: Sequence[float] | None = None) -> SpaceRobotModel:
    """The packaged robot, with the satellite body's mass (kg) and inertia about base_link (kg m^2) replaced."""
    robot = SpaceRobotModel.default()
    if mass is None and inertia is None:
        return robot
    model = robot.model
    old = model.inertias[1]
    m = float(old.mass if mass is None else mass)
    inertia_mat = np.array(old.inertia) if inertia is None else inertia_matrix(inertia)
    model.inertias[1] = pin.Inertia(m, np.array(old.lever), inertia_mat)
    return SpaceRobotModel(model, ee_frame=robot.ee_frame, source=robot.source + " (satellite mass properties "
                           "from parameters)")


def array_msg(values: np.ndarray) -> Float64MultiArray:
    """A Float64MultiArray carrying a flat float64 array."""
    msg = Float64MultiArray()
    msg.data = values.tolist()
    return msg


def finite_vector(values: Sequence[float]) -> np.ndarray | None:
    """``values`` as a float array, or ``None`` if any entry is NaN/inf."""
    a = np.asarray(values, dtype=float)
    return a if bool(np.all(np.isfinite(a))) else None


def coupling_values(raw: bytes) -> np.ndarray:
    """The values of a raw ``/sim/`` coupling message (Float64MultiArray CDR).

    Read in place when laid out as the simulator nodes write it
    (:func:`~space_robot_control.ros.cdr.float64_multiarray_values`), else deserialized.
    """
    data = float64_multiarray_values(raw)
    if data is None:
        data = np.asarray(deserialize_message(raw, Float64MultiArray).data, dtype=float)
    return data


def received_at(info: dict[str, Any]) -> float:
    """When a message was received (``time.monotonic()`` s), from its DDS reception time (system clock, ns).

    The reception time is the reader's, when Fast DDS took the sample in: not when the node's loop took it.
    """
    return info["received_timestamp"] * 1e-9 - (time.time() - time.monotonic())


def put_fast_command(decoder: TemplateDecoder, data: bytes, inbox: StampedInbox,
                     drop: Callable[[str, str], None], key: str, topic: str, received: float | None = None) -> bool:
    """The fast path of a stamped command: raw CDR in our controller's layout (:class:`TemplateDecoder`).

    Its values go into ``inbox`` at their stamp (``received``: see :func:`received_at`) or, with a NaN/inf among
    them, are dropped (``drop(key, reason)``).
    False if ``data`` is not in that layout (the caller deserializes and checks it).
    """
    fast = decoder.decode(data)
    if fast is None:
        return False
    sec, nanosec, values = fast
    if not np.isfinite(values).all():
        drop(key, f"{topic} with NaN/inf")
    else:
        inbox.put(sec * 1_000_000_000 + nanosec, values, received)
    return True


def joint_torques(names: list[str], effort: list[float], joint_names: list[str],
                  index: dict[str, int]) -> tuple[np.ndarray | None, str]:
    """Joint torques in model order from an effort command's names and efforts, or ``(None, reason)``.

    ``index``: name -> position in ``joint_names``. Refused: a wrong number, NaN/inf, unknown or repeated names.
    """
    n = len(joint_names)
    if len(names) != n:
        return None, f"effort_cmd with {len(names)} joint names, expected {n}"
    if len(effort) != n:
        return None, f"effort_cmd with {len(effort)} efforts for {n} names"
    tau = finite_vector(effort)
    if tau is None:
        return None, "effort_cmd with NaN/inf"
    if names == joint_names:
        return tau, ""
    unknown = [x for x in names if x not in index]
    if unknown:
        return None, f"effort_cmd with unknown joint names {unknown}"
    if len(set(names)) != n:
        return None, "effort_cmd with repeated joint names"
    out = np.empty(n)
    for name, value in zip(names, tau, strict=True):
        out[index[name]] = value
    return out, ""


def checked_wrench(msg: WrenchStamped, frame: str, what: str) -> tuple[np.ndarray | None, str]:
    """``[f; tau]`` of a WrenchStamped in ``frame`` (or no frame), or ``(None, reason)``; never raises."""
    try:
        if msg.header.frame_id not in (frame, ""):
            return None, f"{what} in frame '{msg.header.frame_id}', expected {frame}"
        w = finite_vector(wrench_of(msg))
        return (None, f"{what} with NaN/inf") if w is None else (w, "")
    except Exception as exc:  # noqa: BLE001 - no message may crash a node
        return None, f"malformed {what} ({exc})"


def wrench_of(msg: WrenchStamped) -> np.ndarray:
    """``[f; tau]`` of a WrenchStamped (6,)."""
    f, t = msg.wrench.force, msg.wrench.torque
    return np.array([f.x, f.y, f.z, t.x, t.y, t.z], dtype=float)


class PublisherCount:
    """Cached ``count_publishers(topic)`` (a graph query costs tens of microseconds; refresh every 0.2 s)."""

    def __init__(self, node: Node, topic: str, period: float = 0.2) -> None:
        self._node, self._topic, self._period = node, topic, period
        self._next = -math.inf
        self._value = 0

    def __call__(self) -> int:
        """The number of publishers on the topic (at most ``period`` old)."""
        now = time.monotonic()
        if now >= self._next:
            self._value = self._node.count_publishers(self._topic)
            self._next = now + self._period
        return self._value


class CommandInput:
    """A simulator node's stamped command (``/satellite/wrench_cmd``, ``/arm/effort_cmd``): what the step applies.

    The node's callbacks call :meth:`heard` for every message on the topic and put the valid commands into
    :attr:`inbox` at their stamps. Lockstep (:meth:`at_step`): the command stamped at the step, waited for; one that
    does not come in time is a miss (zero, counted, logged), and nothing is waited for while nobody publishes on the
    topic. Once the controller has been heard, after ``free_float_after`` misses in a row without a message heard,
    or when its publisher leaves, it counts as dead: the node stops waiting and steps at full speed with zero (free
    floating, each step counted as ``free_floating_steps``) until a message comes again, then waits as before. Real time
    (:meth:`newest`): the newest valid command, held until it is ``command_timeout`` old, then zero (counted once
    per timeout).
    """

    def __init__(self, node: Node, executor: Any, diag: Diagnostics, topic: str, name: str, zero: str,
                 progress: Callable[[], int]) -> None:
        """``progress``: the node's count of messages its callbacks took (to take what is queued, see drain)."""
        self.inbox = StampedInbox()
        self.publishers = PublisherCount(node, topic)
        self._node, self._executor, self._diag, self._progress = node, executor, diag, progress
        self._name, self._zero = name, zero  # for the log: "wrench_cmd", "zero wrench"
        self._was_timed_out = False
        self._heard = 0  # messages on the topic, valid or not: a sign that the controller lives
        self._heard_by_last_step = 0
        self._silent_misses = 0  # misses in a row without a message heard
        self._heard_at_free = 0
        self.free_floating = False
        diag.set("free_floating", False)

    def heard(self) -> None:
        """A message came on the topic (valid or not)."""
        self._heard += 1

    def at_step(self, t_ns: int, timeout: float, free_float_after: int = 0) -> np.ndarray | None:
        """Lockstep: the command stamped ``t_ns``, waiting up to ``timeout`` wall seconds; None: zero.

        ``free_float_after``: silent misses in a row after which no command is waited for until a message comes
        (0: always wait).
        """
        nobody = self.publishers() == 0
        if nobody and not self._heard:  # no controller yet (or a run without one): zero, nothing waited for
            self.inbox.take(t_ns)
            return None
        if nobody and not self.free_floating:
            self._set_free_floating(True, f"the publisher of {self._name} left")
        if self.free_floating:
            drain(self._executor, self._progress)
            if self._heard == self._heard_at_free:  # still nothing: the controller is gone
                self.inbox.take(t_ns)
                self._diag.count("free_floating_steps")
                return None
            self._set_free_floating(False)  # a message came (perhaps for an earlier step): wait for this one
        spin_until(self._executor, lambda: self.inbox.has(t_ns), timeout)
        value = self.inbox.take(t_ns)
        silent, self._heard_by_last_step = self._heard == self._heard_by_last_step, self._heard
        if value is not None or not context_ok(self._node.context):  # (a stop signal ends the wait: no miss)
            self._silent_misses = 0
            return value
        self._diag.count("misses")
        self._silent_misses = self._silent_misses + 1 if silent else 0  # (nothing heard since the last step)
        if free_float_after and self._heard and self._silent_misses >= free_float_after:  # (it had lived)
            self._set_free_floating(True, f"{self._silent_misses} {self._name} missed in a row")
        else:
            self._node.get_logger().warning(f"no {self._name} stamped {t_ns * 1e-9:.3f} s within lockstep_timeout: "
                                            f"{self._zero}", throttle_duration_sec=1.0)
        return None

    def _set_free_floating(self, on: bool, why: str = "") -> None:
        if on:
            self._heard_at_free = self._heard
            self._node.get_logger().warning(f"{why}: the controller looks dead; free floating at full speed with "
                                            f"{self._zero} until the next {self._name}")
        else:
            self._node.get_logger().info(f"a {self._name} came: lockstep again")
        self.free_floating = on
        self._silent_misses = 0
        self._diag.set("free_floating", on)

    def answered(self, stamp_ns: int) -> bool:
        """Real time: whether the answer to the state stamped ``stamp_ns`` is in (or nobody is expected to)."""
        latest = self.inbox.latest_ns
        return not self._heard or (latest is not None and latest >= stamp_ns)

    def newest(self, timeout: float, answer_to: int | None = None, fresh_since: float | None = None,
               by: float | None = None) -> np.ndarray | None:
        """Real time: the newest valid command unless it is older than ``timeout`` wall seconds; None: zero.

        ``by``: the step's deadline (``time.monotonic()``): only what had been received by then counts, whenever
        the loop took it (the DDS reception time: a loop that ran late neither loses a command that was there in
        time nor takes one that came after). Once the controller has been heard, a step whose command did not come
        in time is a miss (the older command is held), counted as ``misses``: ``answer_to``, the stamp (ns) of the
        state this step's command answers (a newest command stamped before it is a miss; stamps on this node's
        grid); or ``fresh_since``, the wall time that state went out (no command received since is a miss: for a
        node whose stamps are not on the grid of the state's publisher).
        """
        inbox = self.inbox
        if by is None:
            stamp, value, wall = inbox.latest_ns, inbox.latest_value, inbox.latest_wall
        else:
            stamp, value, wall = inbox.newest_by(by)
        late = (answer_to is not None and (stamp is None or stamp < answer_to)) or (
            fresh_since is not None and wall < fresh_since)
        if late and self._heard:
            self._diag.count("misses")
        if value is None or time.monotonic() - wall > timeout:
            if value is not None and not self._was_timed_out:
                self._diag.count("command_timeouts")
                self._node.get_logger().warning(f"no valid {self._name} within command_timeout: {self._zero}")
            self._was_timed_out = value is not None
            return None
        self._was_timed_out = False
        return value


class RealTimeSchedule:
    """A node's real-time wall-clock grid: step ``k`` is due ``k`` periods after the schedule's start.

    :meth:`wait` waits for a step's deadline in the executor (its callbacks run meanwhile) up to
    :data:`GRID_SPIN` before it, spins the last stretch (an executor's wait wakes up to ~0.1 ms late), and
    records the lateness (``/diagnostics``: ``lateness_median_us``, ``_p99_us``, ``_max_us``). A loop more than
    :data:`MAX_CATCH_UP` steps behind (an overloaded machine) re-anchors the grid instead of catching up:
    simulated time then runs slower than the wall clock, counted as ``overruns`` and ``overrun_steps``.
    """

    def __init__(self, period: float, diag: Diagnostics, start: float | None = None) -> None:
        """``period`` (s); ``start``: the wall time (``time.monotonic()``) of step 0, by default now."""
        self.period = period
        self.wall0 = time.monotonic() if start is None else start
        self._diag = diag
        self.lateness = diag.lateness = Lateness()
        # from a step's start (its deadline, or its commands in: wait_for) to the next wait: the loop's budget
        self.work = diag.work = Lateness("step_work")
        self._started: float | None = None

    def wait_for(self, executor: Any, k: int, done: Callable[[], bool]) -> bool:
        """Serve the executor until ``done()`` or step ``k``'s deadline; return ``done()``.

        The step's work is counted from here to the next :meth:`wait`.
        """
        ok = spin_until(executor, done, self.wall0 + k * self.period - time.monotonic())
        self._started = time.monotonic()
        return ok

    def deadline(self, k: int) -> float:
        """When step ``k`` is due (``time.monotonic()`` s)."""
        return self.wall0 + k * self.period

    def wait(self, executor: Any, k: int, progress: Callable[[], int], take: bool = True) -> int:
        """Wait for step ``k``'s deadline and take what arrived; return the whole periods it begins late (0: on time).

        ``progress``: see :func:`drain`; ``take`` false: what arrived is left for the loop's next wait.
        """
        deadline = self.wall0 + k * self.period
        if self._started is not None:
            self.work.add(time.monotonic() - self._started)
        spin_until(executor, lambda: False, max(0.0, deadline - GRID_SPIN - time.monotonic()))
        now = time.monotonic()
        while now < deadline:
            now = time.monotonic()
        self.lateness.add(now - deadline)
        self._started = now
        if take:
            drain(executor, progress)  # take what arrived even when behind the schedule
        late = int((time.monotonic() - self.wall0) / self.period) - k
        if late > MAX_CATCH_UP:  # too far behind to catch up: re-anchor the schedule, honestly counted
            self.wall0 += late * self.period
            self._diag.count("overruns")
            self._diag.count("overrun_steps", late)
        return late


def wait_for_graph(node: Node, executor: Any, checks: dict[str, Any], timeout: float,
                   settle: float) -> list[str]:
    """Spin until every ``checks[name]()`` is true (or ``timeout``), then ``settle`` s more; return the missing."""
    deadline = time.monotonic() + timeout
    missing = [k for k, f in checks.items() if not f()]
    while missing and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
        missing = [k for k, f in checks.items() if not f()]
    if missing:
        node.get_logger().warning(f"starting without {missing} after {timeout} s")
    end = time.monotonic() + settle
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=max(0.0, end - time.monotonic()))
    return missing
