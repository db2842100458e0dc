"""Contact node: plays a schedule of contact wrenches at the end-effector on ``/contact/wrench``.

Each contact i lasts ``[contact_start[i], contact_start[i] + contact_duration[i])`` (s) and applies the
constant force ``(contact_force_x/y/z[i])`` (N) and torque ``(contact_torque_x/y/z[i])`` (N m; optional, empty
means zero) at the ``ee_link`` origin, both in ``world`` (DESIGN.md). Overlapping contacts add. While a contact
lasts the node publishes geometry_msgs/WrenchStamped (``frame_id: world``) at ``rate`` (1 kHz) and one zero
wrench when it ends.

Determinism in lockstep (how the plant consumes the contact)
------------------------------------------------------------
A contact that reached the arm node over a topic would be applied at whatever step the message happens to
arrive: two runs would differ. Instead the schedule itself is the contract: the contact node publishes it,
latched (RELIABLE + TRANSIENT_LOCAL), on ``/sim/contact_schedule`` (std_msgs/Float64MultiArray, rows of
``[start, duration, fx, fy, fz, tx, ty, tz]``, see :class:`ContactSchedule`) at start-up and after every
accepted parameter change, and the simulator nodes evaluate the *same* :class:`ContactSchedule` at their exact
plant time (integer nanoseconds; the wrench of step k is the one active at t_k, held over [t_k, t_k + dt)).
No extra process hop per step is needed, and the lockstep result depends only on the schedule. In lockstep the
node runs on ``/clock`` (``use_sim_time: true``) and its ``/contact/wrench`` messages are the record of what the
plant applies (stamped with sim time, one per 1 ms step of a contact, each exactly once); the schedule times are
simulated seconds since the start (t = 0).

Sim time costs little: the record need not be published at the instant of its step (the plant does not wait
for it), so instead of waking for every ``/clock`` sample (the arm node's ``clock_period``; two callbacks each:
rclpy's time source and a ROS-time timer) the node sleeps :data:`SIM_POLL_PERIOD` wall seconds, takes the newest
``/clock`` sample (its own best-effort, depth-1 reader; rclpy's is dropped,
:class:`~space_robot_control.ros_util.ClockFeed`) and publishes every grid step from the last one it published up
to that time. Measured with ``bench/lockstep.py --modes suite``: see the README.

In real-time mode (``use_sim_time: false``) the schedule times count from the run's start: the header stamp of
the first ``/arm/joint_states`` this node receives (``origin: run_start``; start this node before the arm, as
the experiment runner does, and that is the arm's t = 0), or from this node's start-up (``origin: startup``).
Until the origin is known nothing is published. The simulator nodes apply the newest ``/contact/wrench``
(zero-order hold), as on the facility.
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from geometry_msgs.msg import WrenchStamped
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from space_robot_control.cdr import StampedCdr
from space_robot_control.ros_util import (
    QOS_LATCHED,
    QOS_PUB,
    QOS_SUB,
    TOPIC_QOS,
    ClockFeed,
    Diagnostics,
    LeanExecutor,
    ParamSpec,
    context_ok,
    declare_parameters,
    drain,
    raw_publisher,
    run_node,
    sec_to_ns,
)

#: Columns of one row of ``/sim/contact_schedule``.
SCHEDULE_FIELDS = ("start", "duration", "fx", "fy", "fz", "tx", "ty", "tz")
SCHEDULE_TOPIC = "/sim/contact_schedule"
CATCH_UP_STEPS = 10_000
"""Sim time: grid steps published at most in one tick after a jump of the clock (10 s at 1 kHz)."""
CONTACT_TOPIC = "/contact/wrench"
JOINT_STATES_TOPIC = "/arm/joint_states"
ORIGINS = ("run_start", "startup")
SIM_POLL_PERIOD = 0.05
"""Sim time: wall seconds between two looks at ``/clock`` (each publishes the steps since the last one; the
parameter services and the diagnostics are served then too). Each look costs a few executor passes: at 0.01 s
the node took 0.19 CPU s per simulated s in the lockstep suite, at 0.05 s 0.07-0.08 (``bench/lockstep.py
--modes suite``, 2026-12-22, two pairs in turn). The record is stamped with the steps' own times, so it does not
matter when it goes out; a parameter change waits at most this long."""


@dataclass(frozen=True)
class Contact:
    """One contact: start and duration in integer ns, wrench ``[f; tau]`` (N, N m) in ``world`` at ``ee_link``."""

    start_ns: int
    duration_ns: int
    wrench: tuple[float, float, float, float, float, float]

    @property
    def end_ns(self) -> int:
        """First instant (ns) at which the contact no longer acts."""
        return self.start_ns + self.duration_ns


class ContactSchedule:
    """A list of contacts; evaluates the total contact wrench at a time (pure Python, no ROS).

    Times are compared in integer nanoseconds so that the 1 ms simulation grid is exact: the wrench at t is the
    sum of the contacts with ``start <= t < start + duration``.
    """

    def __init__(self, contacts: Sequence[Contact] = ()) -> None:
        self.contacts: tuple[Contact, ...] = tuple(sorted(contacts, key=lambda c: (c.start_ns, c.duration_ns)))

    @classmethod
    def from_arrays(
        cls,
        start: Sequence[float],
        duration: Sequence[float],
        force_x: Sequence[float],
        force_y: Sequence[float],
        force_z: Sequence[float],
        torque_x: Sequence[float] = (),
        torque_y: Sequence[float] = (),
        torque_z: Sequence[float] = (),
    ) -> ContactSchedule:
        """Build from parameter arrays (s, s, N, N m); torques may be empty (= zero). ``ValueError`` if invalid."""
        reason = cls.check_arrays(start, duration, force_x, force_y, force_z, torque_x, torque_y, torque_z)
        if reason:
            raise ValueError(reason)
        n = len(start)
        tx, ty, tz = (list(a) if len(a) else [0.0] * n for a in (torque_x, torque_y, torque_z))
        contacts = [
            Contact(sec_to_ns(float(start[i])), sec_to_ns(float(duration[i])),
                    (float(force_x[i]), float(force_y[i]), float(force_z[i]),
                     float(tx[i]), float(ty[i]), float(tz[i])))
            for i in range(n)
        ]
        return cls(contacts)

    @staticmethod
    def check_arrays(start: Sequence[float], duration: Sequence[float], force_x: Sequence[float],
                     force_y: Sequence[float], force_z: Sequence[float], torque_x: Sequence[float] = (),
                     torque_y: Sequence[float] = (), torque_z: Sequence[float] = ()) -> str | None:
        """Why the arrays do not form a schedule (lengths, NaN/inf, negative start, non-positive duration)."""
        n = len(start)
        for name, arr in (("contact_duration", duration), ("contact_force_x", force_x),
                          ("contact_force_y", force_y), ("contact_force_z", force_z)):
            if len(arr) != n:
                return f"{name} has {len(arr)} values but contact_start has {n}"
        for name, arr in (("contact_torque_x", torque_x), ("contact_torque_y", torque_y),
                          ("contact_torque_z", torque_z)):
            if len(arr) not in (0, n):
                return f"{name} has {len(arr)} values; it must be empty or have {n} (one per contact)"
        for name, arr in (("contact_start", start), ("contact_duration", duration), ("contact_force_x", force_x),
                          ("contact_force_y", force_y), ("contact_force_z", force_z), ("contact_torque_x", torque_x),
                          ("contact_torque_y", torque_y), ("contact_torque_z", torque_z)):
            for x in arr:
                if not math.isfinite(float(x)):
                    return f"{name} must be finite, got {x}"
        for x in start:
            if x < 0.0:
                return f"contact_start must be >= 0, got {x}"
        for x in duration:
            if x <= 0.0:
                return f"contact_duration must be > 0, got {x}"
        return None

    def wrench_at_ns(self, t_ns: int) -> np.ndarray:
        """Total contact wrench ``[f; tau]`` (6,) acting at ``t_ns`` (world axes, at the ee_link origin)."""
        w = np.zeros(6)
        for c in self.contacts:
            if c.start_ns <= t_ns < c.end_ns:
                w += c.wrench
        return w

    def active_at_ns(self, t_ns: int) -> bool:
        """Whether any contact acts at ``t_ns``."""
        return any(c.start_ns <= t_ns < c.end_ns for c in self.contacts)

    def impulse(self) -> np.ndarray:
        """Integral of the wrench over time (N s, N m s), with each contact held for its duration."""
        w = np.zeros(6)
        for c in self.contacts:
            w += np.asarray(c.wrench) * (c.duration_ns * 1e-9)
        return w

    def to_msg(self) -> Float64MultiArray:
        """The ``/sim/contact_schedule`` message: rows ``[start, duration, fx, fy, fz, tx, ty, tz]`` (s, N, N m)."""
        msg = Float64MultiArray()
        n, m = len(self.contacts), len(SCHEDULE_FIELDS)
        msg.layout.dim = [MultiArrayDimension(label="contacts", size=n, stride=n * m),
                          MultiArrayDimension(label=",".join(SCHEDULE_FIELDS), size=m, stride=m)]
        data: list[float] = []
        for c in self.contacts:
            data += [c.start_ns * 1e-9, c.duration_ns * 1e-9, *c.wrench]
        msg.data = data
        return msg

    @classmethod
    def from_msg(cls, msg: Float64MultiArray) -> ContactSchedule:
        """Parse a ``/sim/contact_schedule`` message (``ValueError`` if malformed)."""
        m = len(SCHEDULE_FIELDS)
        data = list(msg.data)
        if len(data) % m:
            raise ValueError(f"contact schedule has {len(data)} numbers, not a multiple of {m}")
        rows = [data[i:i + m] for i in range(0, len(data), m)]
        cols = list(zip(*rows, strict=True)) if rows else [()] * m
        return cls.from_arrays(*cols)

    def __len__(self) -> int:
        """Number of contacts."""
        return len(self.contacts)

    def __repr__(self) -> str:
        """Short description."""
        return f"ContactSchedule({len(self.contacts)} contacts)"


def _param_specs() -> list[ParamSpec]:
    """Parameters of the contact node."""
    arr = "one value per contact"
    return [
        ParamSpec("contact_start", [], f"start time of each contact, {arr} (sim time in lockstep; in real time "
                  "since the origin)", unit="s"),
        ParamSpec("contact_duration", [], f"duration of each contact, {arr}", unit="s"),
        ParamSpec("contact_force_x", [], f"contact force along world x, {arr}", unit="N"),
        ParamSpec("contact_force_y", [], f"contact force along world y, {arr}", unit="N"),
        ParamSpec("contact_force_z", [], f"contact force along world z, {arr}", unit="N"),
        ParamSpec("contact_torque_x", [], f"contact torque about world x, {arr} or empty (= 0)", unit="N m"),
        ParamSpec("contact_torque_y", [], f"contact torque about world y, {arr} or empty (= 0)", unit="N m"),
        ParamSpec("contact_torque_z", [], f"contact torque about world z, {arr} or empty (= 0)", unit="N m"),
        ParamSpec("rate", 1000.0, "publishing rate while a contact lasts", lo=1.0, hi=10000.0, read_only=True,
                  unit="Hz"),
        ParamSpec("frame_id", "world", "frame of the published wrench (the contract: world)", read_only=True),
        ParamSpec("origin", "run_start", "real time: what the schedule times count from: run_start (the stamp of "
                  "the first /arm/joint_states this node receives, the arm's t = 0 when this node is up before "
                  "the arm) or startup (this node's start-up)", choices=ORIGINS, read_only=True),
    ]


def _schedule_from(values: dict[str, Any]) -> ContactSchedule:
    return ContactSchedule.from_arrays(
        values["contact_start"], values["contact_duration"], values["contact_force_x"], values["contact_force_y"],
        values["contact_force_z"], values["contact_torque_x"], values["contact_torque_y"], values["contact_torque_z"])


def _group_check(values: dict[str, Any]) -> str | None:
    return ContactSchedule.check_arrays(
        values["contact_start"], values["contact_duration"], values["contact_force_x"], values["contact_force_y"],
        values["contact_force_z"], values["contact_torque_x"], values["contact_torque_y"], values["contact_torque_z"])


class ContactNode(Node):
    """Publishes ``/contact/wrench`` from the schedule and the schedule itself on ``/sim/contact_schedule``."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("contact_node", **kwargs)
        self.params = declare_parameters(self, _param_specs(), group_check=_group_check,
                                         on_change=self._on_change)
        self.schedule = _schedule_from(self.params.values)
        self._pub = self.create_publisher(WrenchStamped, CONTACT_TOPIC, QOS_PUB)
        self._send = raw_publisher(self._pub)  # the C publish of pre-serialized bytes (ros_util.raw_publisher)
        self._wrench_cdr = StampedCdr(self.params["frame_id"], 6)  # frame_id is read-only
        self._schedule_pub = self.create_publisher(Float64MultiArray, SCHEDULE_TOPIC, QOS_LATCHED)
        self._sim_time = bool(self.get_parameter("use_sim_time").value)
        self._t0_ns: int | None = 0 if self._sim_time else None  # schedule origin (ROS time, ns)
        self._origin_sub = None
        if not self._sim_time and self.params["origin"] == "run_start":  # the arm's first joint state sets it
            self._origin_sub = self.create_subscription(JointState, JOINT_STATES_TOPIC, self._on_joint_state,
                                                        QOS_SUB, raw=True)
        self._was_active = False
        self._next_ns: int | None = None  # sim time: the next grid step to publish (since the origin, ns)
        self._period_ns = round(1e9 / self.params["rate"])
        self.diag = Diagnostics(self, expected_rate=None, warn_keys=())
        self._schedule_pub.publish(self.schedule.to_msg())
        self._clock_ns: int | None = None  # sim time: the newest /clock sample taken
        self._clock_seen = 0
        self._clock_feed: ClockFeed | None = None
        if self._sim_time:  # polled (see run()): no timer, and rclpy's /clock reader replaced by one polled here
            self._clock_feed = ClockFeed.detach(self)
            self.create_subscription(Clock, "/clock", self._on_clock, TOPIC_QOS["/clock"][1])
        else:
            self._timer = self.create_timer(1.0 / self.params["rate"], self._tick)
            self._clock_check = self.create_timer(1.0, self._check_time_source)
        origin = ("sim time" if self._sim_time else "wall time from the arm's first joint state"
                  if self._origin_sub is not None else "wall time from start-up")
        self.get_logger().info(f"{len(self.schedule)} contacts, impulse {self.schedule.impulse()[:3].tolist()} N s, "
                               f"{origin}")

    def _on_change(self, changes: dict[str, Any]) -> None:
        """Apply a run-time schedule change (validated already) and republish the latched schedule."""
        self.schedule = _schedule_from({**self.params.values, **changes})
        self._schedule_pub.publish(self.schedule.to_msg())
        self.diag.count("schedule_updates")

    def _on_joint_state(self, data: bytes) -> None:
        """Real time, origin ``run_start``: the first joint state's header stamp is the schedule's origin.

        Raw CDR: a 4-byte encapsulation header, then ``header.stamp`` (int32 sec, uint32 nanosec, little endian
        as every rmw here writes it; the byte order is read from the header). A malformed message is ignored.
        """
        if self._t0_ns is not None or len(data) < 12:
            return
        order = "<" if data[1] & 1 else ">"
        sec, nsec = struct.unpack_from(order + "iI", data, 4)
        if sec < 0 or nsec >= 1_000_000_000:
            self.diag.count("dropped_joint_states")
            return
        self._t0_ns = sec * 1_000_000_000 + nsec
        self.diag.set("origin_ns", self._t0_ns)
        self.get_logger().info(f"schedule origin: the arm's joint state stamped {self._t0_ns * 1e-9:.6f} s")
        sub, self._origin_sub = self._origin_sub, None
        if sub is not None:
            self.destroy_subscription(sub)

    def _check_time_source(self) -> None:
        """Wall clock: warn once if somebody publishes ``/clock`` (a lockstep simulation; DESIGN.md "Time")."""
        if self.count_publishers("/clock") == 0:
            return
        self._clock_check.cancel()
        self.get_logger().warning(
            "/clock is published (a lockstep simulation) but this node runs on the wall clock (use_sim_time false): "
            "the schedule counts wall seconds from this node's start-up and /contact/wrench is stamped in wall time, "
            "so the record does not match the contacts the simulator applies; set use_sim_time: true (as "
            "config/contact.yaml does)")

    def _on_clock(self, msg: Clock) -> None:
        self._clock_ns = msg.clock.sec * 1_000_000_000 + msg.clock.nanosec
        self._clock_seen += 1

    def run(self) -> None:
        """Spin (called by :func:`run_node`): real time, a 1 kHz wall timer; sim time, poll ``/clock``."""
        executor = LeanExecutor(context=self.context)
        executor.add_node(self)
        if not self._sim_time:
            executor.spin()
            return
        seen = 0
        while context_ok(self.context):
            time.sleep(SIM_POLL_PERIOD)
            drain(executor, lambda: self._clock_seen)  # the newest /clock sample, services, diagnostics
            if self._clock_seen != seen and self._clock_ns is not None:
                seen = self._clock_seen
                if self._clock_feed is not None:
                    self._clock_feed.set_ns(self._clock_ns)  # the node's ROS time, as /clock would set it
                self._tick()

    def _tick(self) -> None:
        now_ns = self.get_clock().now().nanoseconds
        if self._t0_ns is None:
            if self._origin_sub is not None:
                return  # real time, origin run_start: no joint state yet, no schedule time
            self._t0_ns = now_ns
        t_ns = now_ns - self._t0_ns
        if not self._sim_time:  # real time: the wrench of now (a late tick is a late sample, as on the facility)
            self._sample(t_ns)
            return
        t_ns -= t_ns % self._period_ns  # stamp on the simulation grid: the wrench of that step
        # Sim time: every step of the grid since the last tick (run() looks at /clock every SIM_POLL_PERIOD): one
        # tick publishes the samples of the steps in between, so the record of what the plant applied (the plant
        # evaluates the same schedule) has no holes. A clock that went back (a new run) restarts the grid; at most
        # CATCH_UP_STEPS are caught up.
        nxt = self._next_ns
        if nxt is None or t_ns < nxt - self._period_ns:  # the first tick, or the clock went back (a new run):
            nxt = 0  # from the origin (the first /clock this node sees may come a few steps after t = 0)
        elif t_ns < nxt:  # this step is published already (a second tick at the same time)
            return
        first = max(nxt, t_ns - (CATCH_UP_STEPS - 1) * self._period_ns)
        for step_ns in range(first, t_ns + 1, self._period_ns):
            self._sample(step_ns)
        self._next_ns = t_ns + self._period_ns

    def _sample(self, t_ns: int) -> None:
        """Publish the wrench of time ``t_ns`` (since the schedule origin) if a contact lasts or just ended."""
        active = self.schedule.active_at_ns(t_ns)
        if active or self._was_active:
            w = self.schedule.wrench_at_ns(t_ns)
            # bytes with zeroed CDR padding (deterministic on the wire, see space_robot_control.cdr)
            stamp_ns = t_ns + self._t0_ns
            self._send(self._wrench_cdr.pack_array(stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000, w))
            self.diag.count("published")
            self.diag.tick()
        self._was_active = active
        self.diag.set("active", active)


def main(args: list[str] | None = None) -> int:
    """Console-script entry point: ``contact_node [--ros-args ...]``."""
    return run_node(ContactNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
