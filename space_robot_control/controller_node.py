"""Controller node: the workspace-fixation controller (paper Sec. IV) as a ROS 2 participant.

A thin adapter: parameters in, messages decoded, :class:`~space_robot_control.controller_loop.ControllerLoop` called
(the step order, the lockstep and real-time policies, the watchdog, the targets and the parameter changes are
its; see its module docstring), its outputs published. Also composed in the facility's process (``facility_node
--controller``): states and commands handed over by function calls (:meth:`ControllerNode.compose`), still published.

Topics (DESIGN.md "Nodes, topics, types"; QoS from :mod:`space_robot_control.ros.qos`)
-------------------------------------------------------------------------------------
Subscribes (RELIABLE, KEEP_LAST 10):

* ``/arm/joint_states`` sensor_msgs/JointState: ``name`` (the model's joint names, any order), ``position``
  (rad), ``velocity`` (rad/s); ``effort`` is ignored;
* ``/satellite/odom`` nav_msgs/Odometry: pose of ``base_link`` in ``world`` (``header.frame_id`` ``world`` or
  empty), body twist ``[v_b; w_b]`` in ``base_link`` (``child_frame_id`` ``base_link`` or empty);
* ``/controller/target_pose`` geometry_msgs/PoseStamped in ``world``: a new end-effector target T, from the step
  of its stamp on (one stamped ahead waits for it: a trajectory streamed in advance; ``late_target_poses``
  counts those that came after their step).

Publishes (RELIABLE, KEEP_LAST 100, except ``/controller/target``):

* ``/arm/effort_cmd`` sensor_msgs/JointState, ``name`` and ``effort`` (N m) filled;
* ``/satellite/wrench_cmd`` geometry_msgs/WrenchStamped, ``f_b``, ``tau_b`` in ``base_link`` (N, N m), eq. (27);
* telemetry, every ``telemetry_every`` control steps, stamped like the effort command: ``/controller/com``
  (PointStamped, p_c in ``world``), ``/controller/com_velocity`` (Vector3Stamped, v_c = h_t / m, world),
  ``/controller/linear_momentum`` and ``/controller/angular_momentum`` (Vector3Stamped, h_t and h_r about the CoM,
  world axes, eq. 5), ``/controller/ee_pose`` (PoseStamped, ``world``), ``/controller/manipulability`` (Float64,
  eq. 29);
* ``/controller/target`` PoseStamped (``world``), RELIABLE + TRANSIENT_LOCAL (latched): the active target, on
  capture and on every change, so bags and figures know it;
* ``/diagnostics`` at 1 Hz (wall clock): the loop's counters, watchdog, saturation counts, strategy, step time;
  and at once after the first command a run-time parameter change applies to: ``parameter_changes`` (accepted so
  far), ``last_parameter_change`` (``name=value, ...``) and ``last_parameter_change_from_ns`` (that command's stamp).

Lockstep runs event driven (no timer) with ``use_sim_time``: the node's ROS time follows the stamps of the states it
answers (the simulated time), so it does not subscribe to ``/clock`` (:meth:`ControllerNode.sync_clock`). Real time
(zero-order hold) makes a step per joint state by default (``realtime_trigger: joint_states``: the facility's 1 ms
sample starts the controller's step, and the answer carries the state's stamp, so the simulator can tell an answer
that came too late), or on a wall timer at ``1 / control_period`` (``timer``: stamped with the timer's slot, on
the node's clock). Its lateness (``lateness_*_us`` in ``/diagnostics``) is that of each effort command against its
stamp: a state's answer published more than a period after the state's time misses the simulator's deadline.
Commands and telemetry are published as pre-serialized CDR bytes (:mod:`space_robot_control.ros.cdr`); the
simulator's own message layouts are read without a message object (a few us instead of 100-150 us per message), any
other well-formed message is deserialized and checked field by field.

Parameters (``config/controller.yaml``; ranges in the descriptors; ``ros2 param describe`` lists them): the gains
and limits, ``strategy``, ``state_timeout``, ``telemetry_every`` and the targets (``target_position``,
``target_orientation``, ``com_setpoint``; empty = captured at the first step) can be changed at run time through
the standard parameter services, validated as a whole by the loop; ``mode``, ``base_period``, ``control_period``,
``realtime_trigger`` and ``compute_backend`` (``python``, the reference; ``native``, the C++ twins of
``space_robot_control/native``; ``auto``: native if built already) are read-only.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PointStamped, PoseStamped, Vector3Stamped, WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from space_robot_control.control import ControllerGains, WorkspaceFixationController
from space_robot_control.controller_loop import COUNTERS, GAIN_NAMES, ControllerLoop, choose_backend
from space_robot_control.controller_params import param_specs
from space_robot_control.lateness import Lateness
from space_robot_control.model import SpaceRobotModel
from space_robot_control.ros.cdr import StampedCdr, effort_command_cdr, serialize_float64
from space_robot_control.ros.clock import ClockFeed, timer_next_call_ns, warn_time_source
from space_robot_control.ros.diagnostics import Diagnostics
from space_robot_control.ros.executor import raw_publisher
from space_robot_control.ros.inputs import BASE_FRAME, NS, WORLD_FRAME, StateInputs
from space_robot_control.ros.params import declare_parameters
from space_robot_control.ros.qos import QOS_COUPLING, QOS_LATCHED, QOS_PUB, QOS_SUB
from space_robot_control.ros.shutdown import StepGuard, run_node

NODE_NAME = "controller_node"
_LOG_THROTTLE = 1.0  # s between two log lines of one kind


class _ControllerDiagnostics(Diagnostics):
    """:class:`Diagnostics` that takes the loop's values just before each 1 Hz publication."""

    def __init__(self, node: ControllerNode, **kwargs: Any) -> None:
        self._owner = node
        super().__init__(node, **kwargs)

    def publish(self, final: bool = False) -> None:
        """Publish now, stamped with the node's ROS time brought up to the newest state (``sync_clock``)."""
        self._owner.sync_clock()
        super().publish(final)

    def status(self) -> DiagnosticStatus:
        """The status with fresh values; ERROR (with the reason) while the watchdog commands zero."""
        for key, value in self._owner.loop.status().items():
            self.set(key, value)
        self.set("last_command_stamp_ns", self._owner.last_command_ns)  # the newest step the counts include
        st = super().status()
        wd = self._owner.loop.watchdog
        if wd not in ("ok", "waiting_for_inputs"):
            st.level = DiagnosticStatus.ERROR
            st.message = f"watchdog {wd}: zero commands (free floating); " + st.message
        return st


class ControllerNode(Node):
    """The controller node (see the module docstring for topics, modes and parameters)."""

    def __init__(self, robot: SpaceRobotModel | None = None, composed: bool = False, **kwargs: Any) -> None:
        """Declare the parameters (``ValueError`` if refused), build the loop, create the ROS interfaces.

        ``composed``: in the facility's process, which hands it the states (``take_joint_state``, ``take_odometry``).
        """
        super().__init__(NODE_NAME, **kwargs)
        self.robot = robot if robot is not None else SpaceRobotModel.default()
        self.params = declare_parameters(self, param_specs(), on_change=self._on_change)
        p = self.params
        self.ctl = WorkspaceFixationController(
            self.robot, ControllerGains(**{k: p[k] for k in GAIN_NAMES}), strategy=p["strategy"])
        self._names = list(self.robot.joint_names)
        self.mode: str = p["mode"]
        self.realtime = self.mode == "realtime"  # (run_node: no garbage collection in a real-time loop)
        self._logged: dict[tuple[str, str], float] = {}
        n = self.robot.n

        pubs = {topic: self.create_publisher(msg_type, topic, QOS_PUB) for topic, msg_type in (
            ("/arm/effort_cmd", JointState), ("/satellite/wrench_cmd", WrenchStamped),
            ("/controller/com", PointStamped), ("/controller/com_velocity", Vector3Stamped),
            ("/controller/linear_momentum", Vector3Stamped), ("/controller/angular_momentum", Vector3Stamped),
            ("/controller/ee_pose", PoseStamped), ("/controller/manipulability", Float64))}
        self._target_pub = self.create_publisher(PoseStamped, "/controller/target", QOS_LATCHED)
        # the hot path publishes pre-serialized bytes (zeroed padding) through the C publish
        self._send_effort, self._send_wrench, self._send_com, self._send_vc, self._send_ht, self._send_hr, \
            self._send_ee, self._send_manip = (raw_publisher(pub) for pub in pubs.values())
        self._effort_cdr = effort_command_cdr(self._names)
        self._zero_effort = (0.0,) * n
        self._wrench_cdr = StampedCdr(BASE_FRAME, 6)
        self._point_cdr = StampedCdr(WORLD_FRAME, 3)  # PointStamped and Vector3Stamped: the same layout
        self._pose_cdr = StampedCdr(WORLD_FRAME, 7)

        self.step_guard = StepGuard()  # a stop comes between steps, never among one step's messages
        self.diag = _ControllerDiagnostics(
            self, expected_rate=1.0 / p["control_period"],
            warn_keys=("dropped_joint_states", "dropped_odom", "dropped_target_pose", "watchdog_zero_commands",
                       "deadline_misses", "abandoned_steps", "compute_errors", "time_resets"))
        for key in (*COUNTERS, "parameter_changes"):  # every counter is in the diagnostics from the start, at 0
            self.diag.count(key, 0)
        if self.mode == "realtime":  # the loop's lateness: its step's stamp to its effort command out
            self.diag.lateness = Lateness()
        self.compute_backend = choose_backend(p["compute_backend"], self.robot, self.ctl,
                                              say=self.get_logger().info)
        self.loop = ControllerLoop(self.robot, self.ctl, self, p.values, mode=self.mode,
                                   base_period=p["base_period"], control_period=p["control_period"],
                                   backend=self.compute_backend, count=self.diag.count, log=self._log)
        self._ticked = 0  # the loop's steps counted in the diagnostics' rate

        self._inputs = StateInputs(self._names)
        # the odometry first: when a tick's odometry and joint state are both in, the executor (LeanExecutor: the
        # ready subscriptions in the order they were made) hands the odometry over before the joint state that
        # triggers a real-time step
        if not composed:
            self.create_subscription(Odometry, "/satellite/odom", self._on_odom, QOS_SUB, raw=True)
            self.create_subscription(JointState, "/arm/joint_states", self._on_joint_state, QOS_SUB, raw=True)
        self.take_joint_state, self.take_odometry = self._on_joint_state, self._on_odom  # (composed: called in process)
        self.create_subscription(PoseStamped, "/controller/target_pose", self._on_target_pose, QOS_COUPLING)
        # lockstep with use_sim_time: the ROS time is the newest state's stamp, not /clock (see sync_clock)
        self._clock_feed = ClockFeed.detach(self) if self.mode == "lockstep" else None
        self._clock_ns = -1
        self._clock_pending: TimeMsg | None = None
        self._clock_run = 0
        self._triggered = self.mode == "realtime" and p["realtime_trigger"] == "joint_states"
        self.last_command_ns = -1  # the stamp of the newest effort command (ns; -1: none yet)
        self._change_pending = False  # an accepted parameter change not yet in a command
        self._timer = (self.create_timer(p["control_period"], self._tick)
                       if self.mode == "realtime" and not self._triggered else None)
        self.get_logger().info(
            f"mode {self.mode}, strategy {self.ctl.strategy}, base period {p['base_period']} s, "
            f"state timeout {p['state_timeout']} s, {n} joints {self._names}")
        warn_time_source(self, self.mode == "lockstep")

    def _log(self, level: str, message: str) -> None:
        """The loop's log line, at most one a second of each kind (the text before its first colon)."""
        kind = (level, message.split(":", 1)[0])
        now = time.monotonic()
        if now - self._logged.get(kind, -math.inf) < _LOG_THROTTLE:
            return
        self._logged[kind] = now
        logger = self.get_logger()  # (one call per severity: rclpy ties a call site to one)
        if level == "debug":
            logger.debug(message)
        elif level == "info":
            logger.info(message)
        elif level == "warning":
            logger.warning(message)
        else:
            logger.error(message)

    # ================================================================== the node's clock (lockstep)
    def _advance_clock(self, t: int) -> None:
        """Lockstep with ``use_sim_time``: the node's ROS time is the stamp of the newest state, not ``/clock``.

        The simulator stamps every joint state with the simulated time it publishes on ``/clock`` for that step, so
        the stamps give the same time without the 1 kHz ``/clock`` subscription. It is handed to rclpy's
        TimeSource only when the node reads it (:meth:`sync_clock`: its ``/diagnostics`` and its target's stamp):
        ``clock_callback`` costs as much as a publish. A new run (stamps going backwards) sets the time back.
        """
        if self._clock_feed is None:
            return
        resets = self.loop.counts["time_resets"]
        if resets != self._clock_run:
            self._clock_run, self._clock_ns = resets, -1
        if t > self._clock_ns:
            self._clock_ns = t
            self._clock_pending = TimeMsg(sec=t // NS, nanosec=t % NS)

    def sync_clock(self) -> None:
        """Give the node's ROS time the newest state's stamp now (lockstep; see :meth:`_advance_clock`)."""
        stamp = self._clock_pending
        if stamp is not None and self._clock_feed is not None:
            self._clock_pending = None
            self._clock_feed.set(stamp)

    # ================================================================== callbacks
    def _received(self) -> int:
        """Real time: the node's clock at receipt (the watchdog's reference); lockstep: unused."""
        return self.get_clock().now().nanoseconds if self.mode == "realtime" else 0

    def _on_joint_state(self, data: bytes) -> None:
        t = self._on_state(data, self._inputs.joint_state, "joint_states", self.loop.joint_state)
        if t is not None and self._triggered:  # real time, a step per joint state: its answer stamped with it
            with self.step_guard:
                self.loop.tick(self.get_clock().now().nanoseconds, t)
            self._count_ticks()

    def _on_odom(self, data: bytes) -> None:
        self._on_state(data, self._inputs.odometry, "odom", self.loop.odometry)

    def _on_state(self, data: bytes, decode: Any, topic: str, step: Any) -> int | None:
        """Decode a state, hand it to the loop (which checks it), bring the clock and the rate up to date.

        Its stamp (ns), or None if it could not be decoded (dropped and counted).
        """
        t_in = self.loop.perf()
        try:
            t, arrays = decode(data)
        except ValueError as exc:
            self.loop.drop(topic, str(exc))
            return None
        with self.step_guard:  # a stop signal waits until this step's commands and telemetry are all out
            step(t, arrays, self._received(), t_in)
        self._advance_clock(t)
        self._count_ticks()
        return t

    def _tick(self) -> None:
        now = self.get_clock().now().nanoseconds
        with self.step_guard:
            self.loop.tick(now, self._timer_slot())
        self._count_ticks()

    def _timer_slot(self) -> int:
        """The timer's slot that this call serves (ns, the node's clock): its stamp, on the timer's grid.

        rcl's timer skips the periods that a call more than a period late has missed, so a call serves the newest
        slot due: a period before its next call (rcl's own value, read once: :func:`timer_next_call_ns`).
        Stamped with that slot, consecutive commands are a whole number of periods apart, and the loop counts
        exactly the periods the timer skipped as deadline misses.
        """
        assert self._timer is not None
        return timer_next_call_ns(self._timer) - self._timer.timer_period_ns

    def _count_ticks(self) -> None:
        if self.loop.ticks != self._ticked:
            self.diag.tick(self.loop.ticks - self._ticked)
            self._ticked = self.loop.ticks

    def _on_target_pose(self, msg: PoseStamped) -> None:
        p, o = msg.pose.position, msg.pose.orientation
        if msg.header.frame_id not in (WORLD_FRAME, ""):
            self.loop.drop("target_pose", f"frame_id {msg.header.frame_id!r}, expected {WORLD_FRAME!r}")
            return
        stamp = msg.header.stamp
        try:
            self.loop.set_target(np.array((p.x, p.y, p.z)), np.array((o.x, o.y, o.z, o.w)),
                                 stamp.sec * NS + stamp.nanosec)
        except ValueError as exc:
            self.loop.drop("target_pose", str(exc))
            return
        self.loop.count("target_pose_updates")
        self.get_logger().info(f"new end-effector target from /controller/target_pose: "
                               f"{[p.x, p.y, p.z]}, {[o.x, o.y, o.z, o.w]}")

    def _on_change(self, changes: dict[str, Any]) -> None:
        """A run-time parameter change, validated as a whole by the loop (``ValueError`` refuses it)."""
        self.loop.change(changes)
        self.get_logger().info(f"parameters changed: {changes}")
        self.diag.count("parameter_changes")
        self.diag.set("last_parameter_change", ", ".join(f"{k}={v}" for k, v in changes.items()))
        self._change_pending = True

    def _change_applied(self, t_ns: int) -> None:
        """The first command since a parameter change (stamped ``t_ns``): recorded on ``/diagnostics`` at once."""
        self._change_pending = False
        self.diag.set("last_parameter_change_from_ns", t_ns)
        self.diag.publish()

    def compose(self, to_arm: Callable[[bytes], None], to_satellite: Callable[[bytes], None]) -> Callable[[], None]:
        """In the facility's process: the commands handed over as made, every publication held until ``flush()``.

        ``to_arm``, ``to_satellite``: take the commands' CDR. The facility flushes once its own step is made.
        """
        held: list[tuple[Callable[[bytes], None], bytes]] = []

        def holding(send: Callable[[bytes], None], hand: Callable[[bytes], None] | None = None) -> Any:
            return lambda data: (hand is not None and hand(data), held.append((send, data)))
        self._send_effort, self._send_wrench = holding(self._send_effort, to_arm), holding(self._send_wrench,
                                                                                           to_satellite)
        for name in ("_send_com", "_send_vc", "_send_ht", "_send_hr", "_send_ee", "_send_manip"):
            setattr(self, name, holding(getattr(self, name)))

        def flush() -> None:
            for send, data in held:
                send(data)
            held.clear()
        self.publish_pending = flush  # (run_node: what a node holds back, published at a stop signal)
        return flush

    # ================================================================== the loop's outputs (LoopOutput)
    def effort(self, t_ns: int, tau: np.ndarray | None) -> None:
        """Publish the effort command stamped ``t_ns`` (``None``: zero)."""
        self.last_command_ns = t_ns
        if self.diag.lateness is not None:  # (real time: ROS time is the system clock, as the stamps)
            self.diag.lateness.add((time.time_ns() - t_ns) * 1e-9)
        sec, nsec = divmod(t_ns, NS)
        self._send_effort(self._effort_cdr.pack(sec, nsec, self._zero_effort) if tau is None else
                          self._effort_cdr.pack_array(sec, nsec, tau))
        if self._change_pending:
            self._change_applied(t_ns)

    def wrench(self, t_ns: int, f_b: np.ndarray, tau_b: np.ndarray) -> None:
        """Publish the base wrench command stamped ``t_ns``."""
        sec, nsec = divmod(t_ns, NS)
        self._send_wrench(self._wrench_cdr.pack_array(sec, nsec, np.concatenate((f_b, tau_b))))

    def telemetry(self, t_ns: int, state: Any) -> None:
        """Publish the telemetry of ``state`` stamped ``t_ns`` (eqs. 5, 9, 29)."""
        sec, nsec = divmod(t_ns, NS)
        point = self._point_cdr
        h = state.momentum
        self._send_com(point.pack_array(sec, nsec, state.com_position))
        self._send_vc(point.pack_array(sec, nsec, state.com_velocity))
        self._send_ht(point.pack_array(sec, nsec, h[:3]))
        self._send_hr(point.pack_array(sec, nsec, h[3:]))
        self._send_ee(self._pose_cdr.pack_array(sec, nsec, np.concatenate((state.ee_position, state.ee_quaternion))))
        self._send_manip(serialize_float64(float(state.manipulability)))

    def target(self, t_ns: int | None, position: np.ndarray, quaternion: np.ndarray) -> None:
        """Publish the active target (latched), stamped ``t_ns`` or, if None, with the node's time now."""
        msg = PoseStamped()
        msg.header.frame_id = WORLD_FRAME
        if t_ns is None:
            self.sync_clock()
            msg.header.stamp = self.get_clock().now().to_msg()
        else:
            msg.header.stamp = TimeMsg(sec=t_ns // NS, nanosec=t_ns % NS)
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = position.tolist()
        o = msg.pose.orientation
        o.x, o.y, o.z, o.w = quaternion.tolist()
        self._target_pub.publish(msg)

    @property
    def watchdog(self) -> str:
        """Why the last command was what it was (the loop's watchdog)."""
        return self.loop.watchdog

    @property
    def last_command_latency(self) -> float:
        """Seconds from a step's input to its commands being out, of the last computed step."""
        return self.loop.last_command_latency if self.loop.steps else math.nan

    def close(self) -> None:
        """Called by :func:`run_node` at shutdown: nothing to release beyond the ROS entities."""
        if self._timer is not None:
            self._timer.cancel()


def main(args: list[str] | None = None) -> int:
    """Console-script entry point: ``controller_node [--ros-args ...]``."""
    return run_node(ControllerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
