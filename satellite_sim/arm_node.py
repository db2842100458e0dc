"""Arm node: the facility's arm computer, a thin ROS adapter around :class:`ArmPart` (1 kHz); owns ``/clock``.

Publishes ``/arm/joint_states`` (sensor_msgs/JointState: ``name``, measured ``position`` and ``velocity``,
``effort`` = the torque applied over the step that ends at the stamp, after delay and saturation) every step;
takes ``/arm/effort_cmd`` (JointState with ``name`` and ``effort``, stamped), the contact and the satellite's
coupling messages (the ``/sim/`` topics: :mod:`satellite_sim.node_common`). Each facility effect the arm applies
is a read-only parameter (:data:`satellite_sim.plant.effects.ARM_FIELDS`), defaulting to the ``effects`` preset's.

Lockstep (DESIGN.md protocol; this node is the clock master, ``/clock`` every ``clock_period``), at step ``t``:
(1) at a satellite tick, wait for ``/sim/satellite_to_arm`` stamped ``t`` and re-anchor on it
(``coupling_timeout``; ``startup_timeout`` for ``t = 0``; then go on without it, counted); (2) wait up to
``lockstep_timeout`` for ``/arm/effort_cmd`` stamped ``t`` (a miss: zero torque, counted; no wait while nobody
publishes effort commands); (3) ``ArmPart.step(tau, contact(t))``, then publish the joint state, the coupling
samples of the satellite period in one ``/sim/arm_to_satellite`` message at the tick (before the joint state:
the satellite's odometry of it is what the controller also waits for) and ``/clock``. This is
:class:`satellite_sim.plant.split.SplitPlant`'s order, so the trajectory equals the offline split plant's. The
contact of step ``t`` is the contact node's latched schedule evaluated at ``t`` (``contact_source: schedule``,
the lockstep default): deterministic, no extra hop. A run starts when the participants of ``wait_for`` are seen
(then ``start_delay``); the first ``/sim/arm_to_satellite`` (t = 0) is the start signal. Every message goes out as
pre-serialized CDR bytes, and the node waits with a :class:`~space_robot_control.ros.executor.LeanExecutor`.

Real time: a 1 ms wall-clock grid (:class:`~satellite_sim.node_common.RealTimeSchedule`); the newest valid effort
command is held, zero after ``command_timeout``, as is the newest ``/contact/wrench`` (``contact_source: topic``,
the real-time default alone); satellite messages are applied when they come. A step whose command is older than
the joint state it answers (published a period before) is a miss. A step begun over a period late is still made
and its joint state published with its grid stamp (``late_steps``), as a real facility delivers a late sample.

Bad input (never raises): an effort command with NaN/inf, a wrong number of joints, unknown or repeated names,
or efforts not matching the names is dropped, counted (``dropped_effort_cmd``) and logged (throttled); likewise a
``/contact/wrench`` with NaN/inf or a frame other than ``world`` (``dropped_contact``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
from geometry_msgs.msg import WrenchStamped
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from satellite_sim.contact_schedule import CONTACT_TOPIC, SCHEDULE_TOPIC, ContactSchedule
from satellite_sim.node_common import (
    ARM_TO_SAT_TOPIC,
    CONFIG_FIELDS,
    SAT_CONFIG_TOPIC,
    SAT_TO_ARM_TOPIC,
    CommandInput,
    RealTimeSchedule,
    build_robot,
    checked_wrench,
    coupling_values,
    joint_torques,
    put_fast_command,
    received_at,
    wait_for_graph,
)
from satellite_sim.node_params import arm_param_specs, declare_effects
from satellite_sim.plant.arm import ArmPart
from satellite_sim.plant.effects import ARM_FIELDS
from satellite_sim.plant.messages import ArmToSatellite, SatelliteToArm
from satellite_sim.topics import clock_steps
from space_robot_control.ros.cdr import (
    JointStateCdr,
    effort_command_cdr,
    serialize_clock,
    serialize_float64_multiarray,
    template_decoder,
)
from space_robot_control.ros.clock import stamp_to_ns, warn_time_source
from space_robot_control.ros.diagnostics import Diagnostics
from space_robot_control.ros.executor import LeanExecutor, StampedInbox, context_ok, raw_publisher, spin_until
from space_robot_control.ros.params import declare_parameters
from space_robot_control.ros.qos import QOS_CLOCK, QOS_COUPLING, QOS_LATCHED, QOS_PUB, QOS_SUB
from space_robot_control.ros.shutdown import StepGuard, run_node

HOUSEKEEPING_STEPS = 64
"""Lockstep: a non-blocking executor pass every this many steps (parameter services, timers), for a run that
never waits (no controller, no satellite)."""

JOINT_STATES_TOPIC = "/arm/joint_states"
EFFORT_CMD_TOPIC = "/arm/effort_cmd"


class ArmNode(Node):
    """``/arm/joint_states`` at 1 kHz from :class:`ArmPart`; lockstep (clock master) or real time."""

    def __init__(self, composed: bool = False, executor: LeanExecutor | None = None, **kwargs: Any) -> None:
        """The arm node; ``composed``: one of the facility process's nodes.

        ``composed``: in the facility process (:mod:`satellite_sim.facility_node`), which hands the satellite's
        messages to :meth:`receive_satellite` and takes this node's from :attr:`to_satellite`, on the one
        ``executor`` of the process; else on its own executor with the coupling over DDS. ``kwargs``: rclpy's
        Node options (``cli_args``, ``context``, ...).
        """
        super().__init__("arm_node", **kwargs)
        self.composed = composed
        self.params = declare_parameters(self, arm_param_specs())
        p = self.params
        self.lockstep, self.realtime = p["mode"] == "lockstep", p["mode"] == "realtime"  # (realtime: run_node's gc)
        self.dt_ns = round(1e9 / p["rate"])
        self.clock_every = clock_steps(p["clock_period"], 1.0 / p["rate"])
        self.effects, effects_text = declare_effects(self, p["effects"], p["effects_seed"], ARM_FIELDS)
        self.effects.delay_steps("torque_delay", self.dt_ns * 1e-9)
        source = p["contact_source"]
        # auto: the schedule where the plant time is exact (lockstep, and the composed facility, whose contact
        # node runs in the same process on the same grid); the newest /contact/wrench otherwise
        self.contact_from_schedule = source == "schedule" or (source == "auto" and (self.lockstep or composed))
        self.robot = build_robot()
        self.joint_names = list(self.robot.joint_names)
        self._index = {n: i for i, n in enumerate(self.joint_names)}
        q = np.asarray(p["initial_joint_positions"], dtype=float)
        lo, hi = self.robot.position_lower, self.robot.position_upper
        if np.any(q < lo) or np.any(q > hi):
            raise ValueError(f"initial_joint_positions {q.tolist()} outside the joint limits "
                             f"[{lo.round(3).tolist()}, {hi.round(3).tolist()}]")
        self.part: ArmPart | None = None
        self.sat_config: np.ndarray | None = None
        self.schedule = ContactSchedule()
        self.schedule_received = False
        self.sat_period_ns = 0
        self.satellite_present = False

        self.js_pub = self.create_publisher(JointState, JOINT_STATES_TOPIC, QOS_PUB)
        self.a2s_pub = self.create_publisher(Float64MultiArray, ARM_TO_SAT_TOPIC, QOS_COUPLING)
        self.clock_pub = self.create_publisher(Clock, "/clock", QOS_CLOCK) if self.lockstep else None
        # the hot path publishes pre-serialized bytes through the C publish (ros.executor.raw_publisher)
        self._send_js, self._send_a2s = raw_publisher(self.js_pub), raw_publisher(self.a2s_pub)
        self._send_clock = raw_publisher(self.clock_pub) if self.clock_pub is not None else None
        self.effort_sub = self.create_subscription(JointState, EFFORT_CMD_TOPIC, self._on_effort, QOS_SUB, raw=True)
        # composed: the satellite's messages come in process (receive_satellite); still published, for the record
        self.s2a_sub = None if composed else self.create_subscription(
            Float64MultiArray, SAT_TO_ARM_TOPIC, self._on_satellite, QOS_COUPLING, raw=True)
        self.to_satellite: Callable[[list[ArmToSatellite]], None] | None = None
        """Composed: takes the coupling samples of each ``/sim/arm_to_satellite`` message, in process."""
        self.create_subscription(Float64MultiArray, SAT_CONFIG_TOPIC, self._on_config, QOS_LATCHED)
        self.create_subscription(Float64MultiArray, SCHEDULE_TOPIC, self._on_schedule, QOS_LATCHED)
        self.create_subscription(WrenchStamped, CONTACT_TOPIC, self._on_contact, QOS_SUB)
        self.sat_inbox = StampedInbox()
        self.contact_inbox = StampedInbox(maxlen=4)
        self.received = 0  # messages taken by the callbacks (for drain())
        self.progress: Callable[[], int] = lambda: self.received  # composed: every node's of the process
        self.step_guard = StepGuard()  # a stop comes between steps, never among one step's messages
        self.diag = Diagnostics(self, expected_rate=p["rate"],
                                warn_keys=("misses", "free_floating_steps", "dropped_effort_cmd", "dropped_contact",
                                           "dropped_coupling", "coupling_misses", "command_timeouts"),
                                refresh=self._update_diag)
        self.executor_ = executor if executor is not None else LeanExecutor()
        self.executor_.add_node(self)
        self.effort_cmd = CommandInput(self, self.executor_, self.diag, EFFORT_CMD_TOPIC, "effort_cmd",
                                       "zero torque", lambda: self.progress())
        self._js_cdr = JointStateCdr("", self.joint_names)
        # the commands of a controller that publishes as ours does (names in model order, no positions or
        # velocities) are read without a message object; any other well-formed command is deserialized
        effort = effort_command_cdr(self.joint_names)
        self._effort_decoder = template_decoder(lambda v: effort.pack_array(0, 0, v), len(self.joint_names))
        self._a2s_batch: list[ArmToSatellite] = []  # lockstep: the samples since the last satellite tick
        self.stamp_base_ns = 0
        self.get_logger().info(f"mode {p['mode']}, {p['rate']} Hz, effects {effects_text}, contact from "
                               f"{'schedule' if self.contact_from_schedule else 'topic'}")
        warn_time_source(self, self.lockstep, clock_master=True)

    # ------------------------------------------------------------------ callbacks (never raise)
    def _drop(self, key: str, reason: str) -> None:
        self.diag.count(key)
        self.get_logger().warning(f"dropped: {reason}", throttle_duration_sec=1.0)

    def parse_effort(self, msg: JointState) -> tuple[np.ndarray | None, str]:
        """Joint torques in model order from an effort command, or ``(None, reason)``."""
        return joint_torques(list(msg.name), list(msg.effort), self.joint_names, self._index)

    def _on_effort(self, data: bytes, info: dict[str, Any]) -> None:
        """An effort command (raw CDR): the fast path for our controller's layout, else deserialized and parsed."""
        self.received += 1
        self.effort_cmd.heard()
        try:  # the fast path: the names are the model's, in its order (see TemplateDecoder)
            rx = received_at(info)
            if put_fast_command(self._effort_decoder, data, self.effort_cmd.inbox, self._drop, "dropped_effort_cmd",
                                "effort_cmd", rx):
                return
            msg = deserialize_message(data, JointState)
            tau, reason = self.parse_effort(msg)
            if tau is None:
                self._drop("dropped_effort_cmd", reason)
                return
            self.effort_cmd.inbox.put(stamp_to_ns(msg.header.stamp), tau, rx)
        except Exception as exc:  # noqa: BLE001 - no message may crash the node
            self._drop("dropped_effort_cmd", f"malformed effort_cmd ({exc})")

    def _on_satellite(self, raw: bytes) -> None:
        self.received += 1
        try:
            self.receive_satellite(SatelliteToArm.from_array(coupling_values(raw)))
        except Exception as exc:  # noqa: BLE001 - no message may crash the node
            self._drop("dropped_coupling", f"bad {SAT_TO_ARM_TOPIC} message ({exc})")

    def receive_satellite(self, m: SatelliteToArm) -> None:
        """The satellite's message of a tick (from ``/sim/satellite_to_arm``, or in process when composed)."""
        self.sat_inbox.put(round(m.t * 1e9), m)

    def _on_config(self, msg: Float64MultiArray) -> None:
        a = np.asarray(msg.data, dtype=float)
        if a.shape != (len(CONFIG_FIELDS),) or not np.all(np.isfinite(a)):
            self._drop("dropped_coupling", f"bad {SAT_CONFIG_TOPIC} message")
            return
        self.sat_config = a

    def _on_schedule(self, msg: Float64MultiArray) -> None:
        try:
            self.schedule = ContactSchedule.from_msg(msg)
            self.schedule_received = True
            self.diag.set("contacts", len(self.schedule))
        except Exception as exc:  # noqa: BLE001 - no message may crash the node
            self._drop("dropped_contact", f"bad contact schedule ({exc})")

    def _on_contact(self, msg: WrenchStamped) -> None:
        self.received += 1
        w, reason = checked_wrench(msg, "world", "contact wrench")
        if w is None:
            self._drop("dropped_contact", reason)
        else:
            self.contact_inbox.put(stamp_to_ns(msg.header.stamp), w)

    # ------------------------------------------------------------------ set-up
    def build_part(self) -> None:
        """Build the arm's part from the parameters and the satellite's configuration (before t = 0)."""
        p = self.params
        pose = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
        twist = np.zeros(6)
        if self.sat_config is not None:
            c = self.sat_config
            self.robot = build_robot(float(c[1]), c[2:8].tolist())
            pose, twist = c[8:15], c[15:21]
            self.sat_period_ns = round(c[0] * 1e9)
            self.satellite_present = True
        q0 = self.robot.configuration(np.asarray(p["initial_joint_positions"], dtype=float), pose[:3], pose[3:])
        v0 = np.concatenate([twist, np.asarray(p["initial_joint_velocities"], dtype=float)])
        self.part = ArmPart(self.robot, q0, v0, dt=self.dt_ns * 1e-9, effects=self.effects)
        self.ratio = self.sat_period_ns // self.dt_ns if self.satellite_present else 0

    def participant_checks(self) -> dict[str, Callable[[], bool]]:
        """What the start-up waits for (``wait_for``, ``min_state_subscribers``): name -> test."""
        checks: dict[str, Callable[[], bool]] = {}
        wait_for = self.params["wait_for"]
        # Matched endpoints, not only discovered ones (get_subscription_count / get_publisher_count count the
        # DDS matches): the t = 0 messages are VOLATILE, so a reader matched a moment too late would miss the
        # start signal and the run would begin without the satellite or with a controller miss.
        if "satellite" in wait_for:  # (the composed facility drops this one: its satellite is in process)
            checks["satellite"] = lambda: (self.sat_config is not None
                                           and self.a2s_pub.get_subscription_count() > 0
                                           and self.s2a_sub.get_publisher_count() > 0)
        if "controller" in wait_for:
            checks["controller"] = lambda: (self.effort_sub.get_publisher_count() > 0
                                            and self.js_pub.get_subscription_count() > 0)
        n_readers = self.params["min_state_subscribers"]
        if n_readers > 0:
            checks[f"{n_readers} readers of {JOINT_STATES_TOPIC}"] = (
                lambda: self.js_pub.get_subscription_count() >= n_readers)
        if "contact" in wait_for:
            checks["contact"] = lambda: self.schedule_received
        return checks

    # ------------------------------------------------------------------ stepping
    def _t_ns(self) -> int:
        assert self.part is not None
        return self.part.steps * self.dt_ns

    def _publish(self, coupling: Any, step: bool = True, hand: bool = True, records: bool = True) -> None:
        """The messages of the step just made (``step``: also count it in the diagnostics; not for t = 0).

        Composed (:attr:`to_satellite` set), the coupling sample is handed over in process right after the joint
        state (``hand`` false: done already). ``records`` false: the joint state only; the composed facility
        publishes the rest by :meth:`publish_records` once what the controller waits for is out.
        """
        part = self.part
        assert part is not None
        # Coupling: in lockstep the satellite integrates [t - 4 ms, t] only once the sample stamped t (its tick) is
        # in, so the samples of a satellite period travel together in one message at the tick (one message per
        # 4 ms instead of 4; the same values, so the same trajectory). Real time, or no satellite: every step.
        self._a2s_batch.append(coupling)
        with self.step_guard:  # a stop signal waits until the step's messages are all out (see StepGuard)
            if (self.to_satellite is None and self.lockstep and self.satellite_present
                    and part.steps % self.ratio == 0):  # first at a tick: the answer needs the odometry of it too
                self._publish_coupling()
            self.publish_joint_state()  # else first: the controller's answer to it is the next wait of this loop
            if hand and self.to_satellite is not None:
                self.to_satellite([coupling])
            if records:
                self.publish_records(step)

    def _coupling_due(self) -> bool:
        """Whether the coupling samples go out now: every step, or at a satellite tick in lockstep."""
        assert self.part is not None
        return bool(self._a2s_batch) and not (
            self.lockstep and self.satellite_present and self.part.steps % self.ratio != 0)

    def publish_joint_state(self) -> None:
        """The joint state of the plant's time, as bytes with zeroed CDR padding (they depend on the values only)."""
        assert self.part is not None
        m = self.part.measure()
        self._send_js(self._js_cdr.pack(self.stamp_base_ns + self._t_ns(), m.position, m.velocity, m.effort))

    def publish_records(self, step: bool = True) -> None:
        """What a step publishes after its joint state, for the record and the split satellite.

        The coupling samples when due, ``/clock`` every ``clock_period`` and the step's count (``step``; not for
        t = 0).
        """
        assert self.part is not None
        with self.step_guard:
            if self._coupling_due():
                self._publish_coupling()
            if self._send_clock is not None and self.part.steps % self.clock_every == 0:  # nobody here waits for it
                self._send_clock(serialize_clock(self.stamp_base_ns + self._t_ns()))
            if step:  # with its messages: the final report counts the last step published
                self.diag.tick()

    def _publish_coupling(self) -> None:
        """Publish the coupling samples since the last message, in one ``/sim/arm_to_satellite`` message."""
        batch = self._a2s_batch
        self._send_a2s(serialize_float64_multiarray(
            batch[0].to_array() if len(batch) == 1 else np.concatenate([c.to_array() for c in batch])))
        self._a2s_batch = []

    def _contact(self, t_ns: int) -> np.ndarray | None:
        if self.contact_from_schedule:
            return self.schedule.wrench_at_ns(t_ns) if self.schedule.contacts else None
        inbox = self.contact_inbox
        if inbox.latest_value is None or time.monotonic() - inbox.latest_wall > self.params["command_timeout"]:
            return None
        return inbox.latest_value

    def _update_diag(self) -> None:
        if self.part is None:
            return
        self.diag.set("sim_time_s", f"{self._t_ns() * 1e-9:.3f}")
        self.diag.set("stale_satellite_messages", self.part.stale_messages)
        self.diag.set("satellite_present", self.satellite_present)

    def run(self) -> None:
        """The node's main loop (called by :func:`run_node`)."""
        wait_for_graph(self, self.executor_, self.participant_checks(), self.params["startup_timeout"],
                       self.params["start_delay"])
        self.start()
        if self.lockstep:
            while context_ok(self.context) and self.lockstep_step():
                pass
        else:
            self._run_realtime()

    def start(self, stamp_base_ns: int | None = None, hand: bool = True) -> None:
        """Build the part (unless :meth:`build_part` did) and publish t = 0 (the start signal of the satellite).

        Real time: step k is stamped ``stamp_base_ns`` + k periods (default: the node's clock now). ``hand``
        false: the composed facility has handed the satellite its start already.
        """
        if self.part is None:
            self.build_part()
        assert self.part is not None
        if not self.lockstep:
            self.stamp_base_ns = self.get_clock().now().nanoseconds if stamp_base_ns is None else stamp_base_ns
            self.diag.set("stamp_base_ns", self.stamp_base_ns)  # the stamp of step 0: misses are gaps after it
        self._publish(self.part.message(), step=False, hand=hand)

    def lockstep_step(self, records: bool = True) -> bool:
        """One lockstep step (module docstring, 1-3); False when a stop signal ended a wait (no step made).

        ``records`` false: publish the joint state only (see :meth:`_publish`).
        """
        part = self.part
        assert part is not None
        params = self.params
        t = self._t_ns()
        if self.satellite_present and part.steps % self.ratio == 0:
            # the first one comes after the satellite's own start-up (it waits for its controller): as long as
            # startup_timeout on a loaded machine, so that is the wait for t = 0 (composed: it is in already)
            timeout = max(params["coupling_timeout"], params["startup_timeout"] if part.steps == 0 else 0.0)
            spin_until(self.executor_, lambda t=t: self.sat_inbox.has(t), timeout)
            m = self.sat_inbox.take(t)
            if m is None and not context_ok(self.context):
                return False  # a stop signal ended the wait: no step after it, and no miss
            if m is None:
                self.diag.count("coupling_misses")
                self.get_logger().error(f"no satellite message for t = {t * 1e-9:.3f} s within coupling_timeout; "
                                        "going on without the satellite node")
                self.satellite_present = False
            else:
                part.receive(m)
        tau = self.effort_cmd.at_step(t, params["lockstep_timeout"], params["free_float_after"])
        if not context_ok(self.context):
            return False
        coupling = part.step(tau, self._contact(t))
        self._publish(coupling, records=records)
        if part.steps % HOUSEKEEPING_STEPS == 0:
            # without a controller and a satellite nothing above waits, so nothing would serve the parameter
            # services and timers: a non-blocking pass now and then (about every 5 ms of wall time then)
            self.executor_.spin_once(timeout_sec=0.0)
        return True

    def _run_realtime(self) -> None:
        ex = self.executor_
        schedule = RealTimeSchedule(self.dt_ns * 1e-9, self.diag)
        while context_ok(self.context):
            k = self.part.steps + 1 if self.part is not None else 1
            late = schedule.wait(ex, k, self.progress)
            self.realtime_step(late, schedule.deadline(k))

    def realtime_step(self, late: int, by: float | None = None) -> None:
        """One real-time step due at ``by``, begun ``late`` whole periods after it (compute, then publish)."""
        self.realtime_publish(self.realtime_compute(by), late)

    def realtime_compute(self, by: float | None = None) -> ArmToSatellite:
        """The step from ``t`` (the plant's time) with the newest command received by ``by``; its coupling sample.

        The command applied is the newest (zero-order hold): the answer to the joint state of ``t`` if it came in
        time (by the step's deadline ``by``, ``time.monotonic()``), else an older one, a miss.
        """
        part = self.part
        assert part is not None
        t = self._t_ns()
        for _, m in self.sat_inbox.pop_until(t):
            part.receive(m)
        tau = self.effort_cmd.newest(self.params["command_timeout"], self.stamp_base_ns + t if part.steps else None,
                                     by=by)
        return part.step(tau, self._contact(t))

    def realtime_publish(self, coupling: ArmToSatellite, late: int) -> None:
        """Publish the step just computed, ``late`` whole periods after it was due.

        A late step's joint state goes out with its grid stamp even so, as a real facility delivers a late sample
        (counted as ``late_steps``).
        """
        if late >= 1:
            self.diag.count("late_steps")
        self._publish(coupling)



def main(args: list[str] | None = None) -> int:
    """Console-script entry point: ``arm_node [--ros-args ...]``."""
    return run_node(ArmNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
