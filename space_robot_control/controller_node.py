"""Controller node: the workspace-fixation controller (paper Sec. IV) as a ROS 2 participant.

A thin adapter: parameters in, messages in, :class:`~space_robot_control.control.WorkspaceFixationController`
(eqs. 15-29) and :class:`~space_robot_control.estimation.BaseStateEstimator` called, messages out.

Topics (DESIGN.md "Nodes, topics, types"; QoS from :mod:`space_robot_control.ros_util`)
---------------------------------------------------------------------------------------
Subscribes (RELIABLE, KEEP_LAST 10):

* ``/arm/joint_states`` sensor_msgs/JointState: ``name`` (the model's joint names, any order), ``position``
  (rad), ``velocity`` (rad/s); ``effort`` is ignored;
* ``/satellite/odom`` nav_msgs/Odometry: pose of ``base_link`` in ``world`` (``header.frame_id`` ``world`` or
  empty), body twist ``[v_b; w_b]`` in ``base_link`` (``child_frame_id`` ``base_link`` or empty);
* ``/controller/target_pose`` geometry_msgs/PoseStamped in ``world``: a new end-effector target T.

Publishes (RELIABLE, KEEP_LAST 100, except ``/controller/target``):

* ``/arm/effort_cmd`` sensor_msgs/JointState, ``name`` and ``effort`` (N m) filled;
* ``/satellite/wrench_cmd`` geometry_msgs/WrenchStamped, ``f_b``, ``tau_b`` in ``base_link`` (N, N m), eq. (27);
* telemetry, every control step, stamped like the effort command: ``/controller/com`` (PointStamped, p_c in
  ``world``), ``/controller/com_velocity`` (Vector3Stamped, v_c = h_t / m, world), ``/controller/linear_momentum``
  and ``/controller/angular_momentum`` (Vector3Stamped, h_t and h_r about the CoM, world axes, eq. 5),
  ``/controller/ee_pose`` (PoseStamped, ``world``), ``/controller/manipulability`` (Float64, eq. 29);
* ``/controller/target`` PoseStamped (``world``), RELIABLE + TRANSIENT_LOCAL (latched): the active target, on
  capture and on every change, so bags and figures know it;
* ``/diagnostics`` at 1 Hz (wall clock): steps, deadline misses, dropped/rejected messages, watchdog state,
  saturation counts, strategy, callback time (median and p99 over the last 4096 steps).

Lockstep (``mode: lockstep``, with ``use_sim_time: true``; DESIGN.md "Lockstep protocol")
-----------------------------------------------------------------------------------------
Event driven, no timer. Every joint state stamped t is answered by one effort command stamped t, every odometry
stamped t by one wrench command stamped t. At the base period boundaries (t a multiple of ``base_period``) the
node waits until BOTH the joint state and the odometry stamped t are there, whichever comes first, then computes
once from the measured ``(q, v)`` and publishes both commands: the result does not depend on the arrival order.
Between boundaries the base state is propagated by momentum conservation (the estimator), using the base
wrench the satellite node actually holds: each published ``/satellite/wrench_cmd`` from its stamp on.
If a boundary's odometry never comes (the satellite missed it), the next joint state abandons that step
(counted ``abandoned_steps``; the arm node has already counted a miss). A late odometry is still answered.
With ``use_sim_time`` the node's ROS time follows the stamps of the states it answers (they are the simulated
time), so it does not subscribe to ``/clock`` (see ``_advance_clock``). Commands and telemetry are published
as pre-serialized CDR bytes and the node spins a :class:`~space_robot_control.ros_util.LeanExecutor`
(``run_node``); both are measured in ``bench/lockstep.py``.

Real time (``mode: realtime``, system clock)
---------------------------------------------
A wall timer at ``1 / control_period`` uses the newest samples (zero-order hold) and publishes the effort
command every tick, stamped with the node's time at the tick, and the wrench command on each tick that consumed
a new odometry. A tick that comes ``k`` periods after the previous one counts ``k - 1`` deadline misses, so the
count equals the gaps in the command stamps. Ticks without a new joint state count ``stale_input_ticks``.

Watchdog
--------
When the newest good ``/arm/joint_states`` or ``/satellite/odom`` is older than ``state_timeout`` (lockstep:
by message stamps, against the stamp being answered; real time: received longer ago than that, by the node's
clock: the simulator's stamps lag the wall clock after it overran and paused), or the message being
answered is malformed (NaN/inf, wrong joint count, unknown joint names, non-unit quaternion, wrong frame), the
node commands zero joint torque and zero base wrench (free floating, the safe state in orbit), reports the
reason in diagnostics (``watchdog``) and resumes by itself with the next good inputs. The zero commands are
counted (``watchdog_zero_commands``); in real time those of a stale-input episode only once it has ended (until
then: ``zero_commands_ongoing``), since every real-time run ends in one: the controller ticks on after the
simulator was stopped. Malformed messages are dropped and counted (``dropped_*``), logged at most once a
second. A stamp that goes backwards is a new run: the estimator, the stamp bookkeeping and the captured targets
are reset (``time_resets``).

Parameters (``config/controller.yaml``; ranges in the descriptors; ``ros2 param describe`` lists them)
-------------------------------------------------------------------------------------------------------
Gains and limits (``k_e_trans``, ``k_e_rot``, ``damping_ratio``, ``k_c``, ``d_c``, ``d_hr``, ``k_null``,
``min_mode_frequency``, ``max_base_force``, ``max_base_torque``), ``strategy``, ``state_timeout``, the targets
(``target_position``, ``target_orientation``, ``com_setpoint``; empty = captured at the first step) can be
changed at run time through the standard parameter services; a change is validated as a whole (ROS-side type,
range, finiteness, then the core's all-or-nothing gain validation) and used from the next control step; a
refused change gives the reason and leaves every old value in place. ``mode``, ``base_period``,
``control_period`` and ``compute_backend`` are read-only.

``compute_backend``: where the estimator, the model state and the laws are computed. ``python`` (the default,
the reference), ``native`` (their C++ twins of ``satellite_sim/native``, the same arithmetic to rounding,
``test/test_native_control.py``; the start-up is refused if they cannot be had) or ``auto`` (native if the
native core is built already, else Python: a node does not compile it). The first step of a run (it captures
the targets) is always Python's. Diagnostics: ``compute_backend``, the one in use. The suite runner asks for
``auto``: over ROS the controller's step is on the lockstep's critical path.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, fields
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PointStamped, PoseStamped, Vector3Stamped, WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from space_robot_control.cdr import (
    JointStateCdr,
    StampedCdr,
    TemplateDecoder,
    effort_command_cdr,
    odometry_cdr,
    serialize_float64,
    template_decoder,
)
from space_robot_control.control import QUAT_TOLERANCE, STRATEGIES, ControllerGains, WorkspaceFixationController
from space_robot_control.estimation import BaseStateEstimator
from space_robot_control.model import SpaceRobotModel, SpaceRobotState
from space_robot_control.ros_util import (
    QOS_LATCHED,
    QOS_PUB,
    QOS_SUB,
    ClockFeed,
    Diagnostics,
    ParamSpec,
    StepGuard,
    declare_parameters,
    raw_publisher,
    run_node,
    sec_to_ns,
    warn_time_source,
)

NODE_NAME = "controller_node"
STALE_REASONS = ("stale_joint_states", "stale_odom")
"""Watchdog reasons for inputs that stopped coming in time (real time: counted when the episode ends)."""
WORLD_FRAME = "world"
BASE_FRAME = "base_link"
GAIN_NAMES = tuple(f.name for f in fields(ControllerGains))
"""The gains and limits that are both ROS parameters and :class:`ControllerGains` fields (same names)."""
TIMING_WINDOW = 4096
"""Number of recent control steps over which the callback time median and p99 are reported."""
_HISTORY = 16
"""Samples kept per topic, by stamp, for matching a joint state and an odometry of the same stamp."""

MODES = ("lockstep", "realtime")
COUNTERS = (
    "dropped_joint_states", "dropped_odom", "dropped_target_pose", "duplicate_joint_states", "duplicate_odom",
    "watchdog_trips", "watchdog_zero_commands", "watchdog_zero_wrenches", "abandoned_steps", "unmatched_odom",
    "deadline_misses", "overruns", "stale_input_ticks", "compute_errors", "time_resets", "late_wrench_records",
    "target_pose_updates",
)
"""Diagnostics counters (totals since start). ``abandoned_steps``: lockstep boundaries whose odometry never
came (the arm moved on); ``deadline_misses``: real-time periods without a tick; ``overruns``: real-time steps
longer than the control period; ``stale_input_ticks``: real-time ticks that reused the previous joint state."""


class _Sample:
    """One received state: stamp (ns and the message's Time object), parsed arrays, bookkeeping flags."""

    __slots__ = ("answered", "arrays", "bad", "rx_ns", "stamp", "t_ns")

    def __init__(self, t_ns: int, stamp: Any, arrays: tuple[np.ndarray, ...] | None, bad: bool = False) -> None:
        self.t_ns = t_ns
        self.stamp = stamp
        self.arrays = arrays
        self.bad = bad
        self.answered = False
        self.rx_ns = 0  # real time: the node's clock when it was received (the watchdog's reference)


def _check_unit_quaternion(values: list[float]) -> str | None:
    """Empty, or 4 values (x, y, z, w) of unit norm (within 1e-3; normalised)."""
    if len(values) == 0:
        return None
    norm = math.sqrt(sum(float(x) * float(x) for x in values))
    if abs(norm - 1.0) > QUAT_TOLERANCE:
        return f"quaternion (x, y, z, w) must have unit norm, its norm is {norm:.6g}"
    return None


COMPUTE_BACKENDS = ("python", "native", "auto")
"""Values of the ``compute_backend`` parameter."""


def param_specs() -> list[ParamSpec]:
    """The controller node's parameters (defaults: the paper's gains, Sec. V-B; FACTS.md)."""
    d = ControllerGains()
    big = 1.0e6
    return [
        ParamSpec("strategy", "com_control", "control strategy: com_control (the paper, eqs. 18-20, 27), "
                  "momentum_dumping (ref. [3]: f_c = -d_c v_c), free_floating (eq. 28c, no base actuation)",
                  choices=STRATEGIES),
        ParamSpec("k_e_trans", d.k_e_trans, "end-effector translational stiffness of K_e, eq. (18)", lo=0.0, hi=big,
                  unit="N/m"),
        ParamSpec("k_e_rot", d.k_e_rot, "end-effector rotational stiffness of K_e, eq. (18)", lo=0.0, hi=big,
                  unit="N m/rad"),
        ParamSpec("damping_ratio", d.damping_ratio, "damping ratio of the D_e design on M_e* (ref. [12])",
                  lo=0.0, hi=10.0),
        ParamSpec("k_c", d.k_c, "CoM stiffness, eq. (19)", lo=0.0, hi=big, unit="N/m"),
        ParamSpec("d_c", d.d_c, "CoM damping, eq. (19)", lo=0.0, hi=big, unit="N s/m"),
        ParamSpec("d_hr", d.d_hr, "angular momentum dumping gain, eq. (20)", lo=0.0, hi=1.0e4, unit="1/s"),
        ParamSpec("k_null", d.k_null, "null-space joint damping rate (self-motion of the redundant arm)",
                  lo=0.0, hi=1.0e4, unit="1/s"),
        ParamSpec("min_mode_frequency", d.min_mode_frequency, "regularisation of the damping design near "
                  "singularities of J_m* (> 0)", lo=0.0, hi=1.0e4, unit="rad/s"),
        ParamSpec("max_base_force", d.max_base_force, "magnitude limit of the base force f_b", lo=0.0, hi=big,
                  unit="N"),
        ParamSpec("max_base_torque", d.max_base_torque, "magnitude limit of the base torque tau_b", lo=0.0,
                  hi=big, unit="N m"),
        ParamSpec("state_timeout", 0.05, "watchdog: zero commands when a joint state or odometry is older "
                  "than this (lockstep: message stamps; real time: the node's clock)", lo=1.0e-3, hi=60.0,
                  unit="s"),
        ParamSpec("target_position", [], "end-effector target position in world (3 values); empty: the "
                  "end-effector position at the first control step", lo=-1.0e3, hi=1.0e3, lengths=(0, 3), unit="m"),
        ParamSpec("target_orientation", [], "end-effector target attitude in world, quaternion x, y, z, w "
                  "(4 values); empty: the attitude at the first control step", lo=-1.0, hi=1.0, lengths=(0, 4),
                  check=_check_unit_quaternion),
        ParamSpec("com_setpoint", [], "CoM set point p_cd of eq. (19) in world (3 values); empty: the CoM at "
                  "the first control step", lo=-1.0e3, hi=1.0e3, lengths=(0, 3), unit="m"),
        ParamSpec("mode", "lockstep", "lockstep (event driven, answers each state stamp; use_sim_time) or "
                  "realtime (wall timer, zero-order hold)", choices=MODES, read_only=True),
        ParamSpec("base_period", 0.004, "period of /satellite/odom: at multiples of it a step waits for both "
                  "the joint state and the odometry of the same stamp", lo=1.0e-4, hi=1.0, read_only=True,
                  unit="s"),
        ParamSpec("control_period", 0.001, "control period (real-time timer; 1 kHz)", lo=1.0e-4, hi=1.0,
                  read_only=True, unit="s"),
        ParamSpec("telemetry_every", 1, "publish the telemetry every this many control steps (1: every step, "
                  "the DESIGN.md contract)", lo=1, hi=1000),
        ParamSpec("compute_backend", "python", "estimator, model state and laws: python (the reference), native "
                  "(their C++ twins; refused if they cannot be had) or auto (native if built already, else "
                  "python)", choices=COMPUTE_BACKENDS, read_only=True),
    ]


class _ControllerDiagnostics(Diagnostics):
    """:class:`Diagnostics` that refreshes the node's values just before each 1 Hz publication."""

    def __init__(self, node: ControllerNode, **kwargs: Any) -> None:
        self._owner = node
        super().__init__(node, **kwargs)

    def publish(self, final: bool = False) -> None:
        """Publish now, stamped with the node's ROS time brought up to the newest state (``sync_clock``)."""
        self._owner.sync_clock()
        super().publish(final)

    def status(self) -> DiagnosticStatus:
        """The status with fresh values; ERROR (with the reason) while the watchdog commands zero."""
        self._owner.refresh_diagnostics()
        st = super().status()
        wd = self._owner.watchdog
        if wd not in ("ok", "waiting_for_inputs"):
            st.level = DiagnosticStatus.ERROR
            st.message = f"watchdog {wd}: zero commands (free floating); " + st.message
        return st


class ControllerNode(Node):
    """The controller node (see the module docstring for topics, modes, watchdog and parameters)."""

    def __init__(self, robot: SpaceRobotModel | None = None, **kwargs: Any) -> None:
        """Declare the parameters (``ValueError`` if refused), build the core, create the ROS interfaces."""
        super().__init__(NODE_NAME, **kwargs)
        self.robot = robot if robot is not None else SpaceRobotModel.default()
        self.params = declare_parameters(self, param_specs(), on_change=self._on_change)
        p = self.params
        self.ctl = WorkspaceFixationController(
            self.robot, ControllerGains(**{k: p[k] for k in GAIN_NAMES}), strategy=p["strategy"])
        self.n = self.robot.n
        self._names = list(self.robot.joint_names)
        self._name_set = set(self._names)
        self._perm_cache: dict[tuple[str, ...], list[int]] = {}
        self.mode: str = p["mode"]
        self._base_ns = sec_to_ns(p["base_period"])
        self._period_ns = sec_to_ns(p["control_period"])
        self._timeout_ns = sec_to_ns(p["state_timeout"])
        self._telemetry_every = int(p["telemetry_every"])
        self._start_pose: tuple[np.ndarray, np.ndarray] | None = None
        self._start_com: np.ndarray | None = None
        self.compute_backend = self._choose_backend(p["compute_backend"])
        """``python`` or ``native``: where the estimator, the model state and the laws are computed."""

        # ---- publishers and reusable messages (one allocation, fields overwritten each step)
        self._effort_pub = self.create_publisher(JointState, "/arm/effort_cmd", QOS_PUB)
        self._wrench_pub = self.create_publisher(WrenchStamped, "/satellite/wrench_cmd", QOS_PUB)
        self._com_pub = self.create_publisher(PointStamped, "/controller/com", QOS_PUB)
        self._vc_pub = self.create_publisher(Vector3Stamped, "/controller/com_velocity", QOS_PUB)
        self._ht_pub = self.create_publisher(Vector3Stamped, "/controller/linear_momentum", QOS_PUB)
        self._hr_pub = self.create_publisher(Vector3Stamped, "/controller/angular_momentum", QOS_PUB)
        self._ee_pub = self.create_publisher(PoseStamped, "/controller/ee_pose", QOS_PUB)
        self._manip_pub = self.create_publisher(Float64, "/controller/manipulability", QOS_PUB)
        self._target_pub = self.create_publisher(PoseStamped, "/controller/target", QOS_LATCHED)
        # the hot path publishes pre-serialized bytes through the C publish (ros_util.raw_publisher)
        self._send_effort, self._send_wrench, self._send_com, self._send_vc, self._send_ht, self._send_hr, \
            self._send_ee, self._send_manip = (raw_publisher(p) for p in (
                self._effort_pub, self._wrench_pub, self._com_pub, self._vc_pub, self._ht_pub, self._hr_pub,
                self._ee_pub, self._manip_pub))
        # every per-step message is published as pre-serialized CDR bytes (constant parts serialized once, zeroed
        # padding): a fraction of the cost of filling and converting a message object (bench/lockstep.py)
        self._effort_cdr = effort_command_cdr(self._names)
        self._zero_effort = (0.0,) * self.n
        self._wrench_cdr = StampedCdr(BASE_FRAME, 6)
        self._point_cdr = StampedCdr(WORLD_FRAME, 3)  # PointStamped and Vector3Stamped: the same layout
        self._pose_cdr = StampedCdr(WORLD_FRAME, 7)

        # ---- state of the adapter
        self.watchdog = "waiting_for_inputs"
        """``ok``, ``waiting_for_inputs``, ``stale_joint_states``, ``stale_odom``, ``malformed_joint_states``,
        ``malformed_odom`` or ``compute_error``: why the last command was what it was."""
        self._reset_run_state()
        self._timing_cmd = np.zeros(TIMING_WINDOW)
        self._timing_total = np.zeros(TIMING_WINDOW)
        self._timing_n = 0
        self.last_command_latency = math.nan
        """Seconds from entering the callback to the commands being published, of the last computed step."""
        self._perf = time.perf_counter

        self.step_guard = StepGuard()  # a stop comes between steps, never among one step's messages
        self.diag = _ControllerDiagnostics(
            self, expected_rate=1.0 / p["control_period"],
            warn_keys=("dropped_joint_states", "dropped_odom", "dropped_target_pose", "watchdog_zero_commands",
                       "deadline_misses", "abandoned_steps", "compute_errors", "time_resets"))

        for key in COUNTERS:  # every counter is in the diagnostics from the start, at 0
            self.diag.count(key, 0)
        # raw CDR: the simulator's own layouts are read without a message object (cdr.TemplateDecoder, ~3 us
        # instead of 100-150 us per message here); any other well-formed message is deserialized and checked
        js = JointStateCdr("", self._names)
        self._js_decoder = template_decoder(lambda v: js.pack(0, v[:self.n], v[self.n:2 * self.n], v[2 * self.n:]),
                                            3 * self.n)
        odom = odometry_cdr(WORLD_FRAME, BASE_FRAME)
        self._odom_decoder = template_decoder(lambda v: odom.pack_array(0, 0, v), 85)
        self.create_subscription(JointState, "/arm/joint_states", self._on_joint_state, QOS_SUB, raw=True)
        self.create_subscription(Odometry, "/satellite/odom", self._on_odom, QOS_SUB, raw=True)
        self.create_subscription(PoseStamped, "/controller/target_pose", self._on_target_pose, QOS_SUB)
        # lockstep with use_sim_time: the ROS time is the newest state's stamp, not /clock (see _advance_clock)
        self._clock_feed = ClockFeed.detach(self) if self.mode == "lockstep" else None
        self._timer = None
        if self.mode == "realtime":
            self._last_tick_ns: int | None = None
            self._timer = self.create_timer(p["control_period"], self._tick)
        self.get_logger().info(
            f"mode {self.mode}, strategy {self.ctl.strategy}, base period {p['base_period']} s, "
            f"state timeout {p['state_timeout']} s, {self.n} joints {self._names}")
        warn_time_source(self, self.mode == "lockstep")

    # ================================================================== bookkeeping
    def _advance_clock(self, t: int, stamp: Any) -> None:
        """Lockstep with ``use_sim_time``: the node's ROS time is the stamp of the newest state, not ``/clock``.

        In lockstep the simulator stamps every joint state with the simulated time it publishes on ``/clock`` for
        that step (DESIGN.md: messages are stamped with the simulator's ROS time), so setting the ROS time from the
        stamps (through rclpy's TimeSource, as a ``/clock`` message would) gives the same time without the 1 kHz
        ``/clock`` subscription, which woke the node a second time every simulated millisecond. ``use_sim_time``
        stays true; a new run (stamps going backwards) sets the time back, as ``/clock`` would.

        The time is handed to the TimeSource only when the node reads it (:meth:`sync_clock`: its ``/diagnostics``
        and its target's stamp; in lockstep it has no timer on ROS time): rclpy's ``clock_callback`` costs as much
        as a publish, and a step does not read the time.
        """
        if self._clock_feed is not None and t > self._clock_ns:
            self._clock_ns = t
            self._clock_pending = stamp

    def sync_clock(self) -> None:
        """Give the node's ROS time the newest state's stamp now (lockstep; see :meth:`_advance_clock`)."""
        stamp = self._clock_pending
        if stamp is not None and self._clock_feed is not None:
            self._clock_pending = None
            self._clock_feed.set(stamp)

    def _choose_backend(self, requested: str) -> str:
        """The ``compute_backend`` in use for ``requested`` (``ValueError``: native requested, not to be had)."""
        if requested == "python":
            return "python"
        from satellite_sim import native  # (the C++ twins live with the simulator's native core)

        ok, why = native.available(build=requested == "native")
        if ok:
            try:  # (the model must be one the core covers)
                native.NativeControlStep(self.robot, self.ctl)  # (freed at once)
                return "native"
            except native.NativeUnavailableError as exc:
                ok, why = False, str(exc)
        if requested == "native":
            raise ValueError(f"compute_backend native refused: {why.splitlines()[0]}")
        self.get_logger().info(f"compute_backend auto: python ({why.splitlines()[0]})")
        return "python"

    def _reset_run_state(self) -> None:
        """Forget every sample and the estimate (start-up, or a stamp that went backwards: a new run)."""
        self._step_core: Any = None  # the native control step (compute_backend native), else robot.state + compute
        if self.compute_backend == "native":
            from satellite_sim.native import NativeBaseStateEstimator, NativeControlStep

            self.est: Any = NativeBaseStateEstimator(self.robot)
            self._step_core = NativeControlStep(self.robot, self.ctl)
        else:
            self.est = BaseStateEstimator(self.robot)
        self._clock_ns = -1  # lockstep: the newest stamp the ROS time was set to (see _advance_clock)
        self._clock_pending: Any = None  # lockstep: that stamp, until the time is next read (sync_clock)
        self._joints: dict[int, _Sample] = {}
        self._odoms: dict[int, _Sample] = {}
        self._first_ns: int | None = None
        self._last_joint_ns: int | None = None  # newest good joint state stamp
        self._last_odom_ns: int | None = None  # newest good odometry stamp
        self._seen_joint_ns: int | None = None  # newest joint state stamp, good or not
        self._seen_odom_ns: int | None = None
        self._good_joints: deque[int] = deque(maxlen=_HISTORY)  # stamps of the newest good samples
        self._good_odoms: deque[int] = deque(maxlen=_HISTORY)
        self._est_joint_ns = -1  # newest joint stamp fed to the estimator
        self._waiting: _Sample | None = None  # a boundary joint state waiting for its odometry
        self._held_wrench: np.ndarray | None = None  # [f_b; tau_b] the satellite holds until its next step
        self._steps = 0
        # real time: newest good samples and what the estimator has consumed
        self._rt_joint: _Sample | None = None
        self._rt_odom: _Sample | None = None
        self._rt_bad_joint = False
        self._rt_bad_odom = False
        self._rt_odom_used_ns = -1
        self._rt_zero_streak = 0  # zero commands of the watchdog episode going on (counted when it ends)

    def _new_run(self, topic: str, t_ns: int, last_ns: int) -> None:
        self.diag.count("time_resets")
        self.get_logger().warning(f"{topic} stamp went backwards ({last_ns} -> {t_ns} ns): new run, estimator and "
                                  "captured targets reset")
        self._reset_run_state()
        self.ctl.reset()
        self._start_pose = None
        self._start_com = None

    def _remember(self, store: dict[int, _Sample], sample: _Sample) -> None:
        store[sample.t_ns] = sample
        if len(store) > _HISTORY:
            del store[next(iter(store))]

    # ================================================================== parsing (None = good, else a reason)
    def _parse_joints(self, msg: JointState) -> tuple[np.ndarray, np.ndarray] | str:
        names = msg.name
        n = self.n
        perm = None
        if names != self._names:
            if len(names) != n:
                return f"{len(names)} joint names, expected {n} ({self._names})"
            key = tuple(names)
            perm = self._perm_cache.get(key)
            if perm is None:
                if set(names) != self._name_set:
                    return f"unknown joint names {sorted(set(names) - self._name_set)} (expected {self._names})"
                perm = [names.index(j) for j in self._names]
                if len(self._perm_cache) < 8:
                    self._perm_cache[key] = perm
        pos, vel = msg.position, msg.velocity
        if len(pos) != n or len(vel) != n:
            return f"{len(pos)} positions and {len(vel)} velocities, expected {n} of each"
        q = np.array(pos, dtype=float)
        qd = np.array(vel, dtype=float)
        if perm is not None:
            q, qd = q[perm], qd[perm]
        return self._joint_arrays(q, qd)

    @staticmethod
    def _joint_arrays(q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray] | str:
        if not (np.isfinite(q).all() and np.isfinite(qd).all()):
            return "non-finite joint position or velocity"
        return q, qd

    def _decode(self, data: bytes, decoder: TemplateDecoder, msg_type: type, topic: str,
                from_values: Callable[[np.ndarray], Any], from_msg: Callable[[Any], Any]) -> tuple[Any, Any] | None:
        """``(stamp, parsed)`` of an input's raw CDR; None (counted as dropped) for bytes that are no ``msg_type``.

        The simulator's own layout is read by ``decoder`` (``from_values`` of its doubles; see
        cdr.TemplateDecoder), anything else is deserialized and checked field by field (``from_msg``). ``parsed``:
        the arrays, or why they are refused.
        """
        fast = decoder.decode(data)
        if fast is not None:
            sec, nanosec, v = fast
            return TimeMsg(sec=sec, nanosec=nanosec), from_values(v)
        try:
            msg = deserialize_message(data, msg_type)
        except Exception as exc:  # noqa: BLE001 - no message may crash the node
            self._drop(topic, f"not a {msg_type.__name__} message ({exc})")
            return None
        return msg.header.stamp, from_msg(msg)

    def _joints_from_values(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray] | str:
        """The fast path's joint state (the model's names in its order): positions, then velocities, then efforts."""
        n = self.n
        return self._joint_arrays(v[:n], v[n : 2 * n])

    @staticmethod
    def _odom_from_values(v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | str:
        """The fast path's odometry (frames world and base_link): pose 0-7, covariance, twist 43-49, covariance."""
        return ControllerNode._odom_values((*v[:7].tolist(), *v[43:49].tolist()))

    @staticmethod
    def _parse_odom(msg: Odometry) -> tuple[np.ndarray, np.ndarray, np.ndarray] | str:
        if msg.header.frame_id not in (WORLD_FRAME, ""):
            return f"odometry frame_id {msg.header.frame_id!r}, expected {WORLD_FRAME!r}"
        if msg.child_frame_id not in (BASE_FRAME, ""):
            return f"odometry child_frame_id {msg.child_frame_id!r}, expected {BASE_FRAME!r} (twist frame)"
        pose = msg.pose.pose
        p, o = pose.position, pose.orientation
        tw = msg.twist.twist
        lin, ang = tw.linear, tw.angular
        return ControllerNode._odom_values((p.x, p.y, p.z, o.x, o.y, o.z, o.w, lin.x, lin.y, lin.z, ang.x, ang.y,
                                            ang.z))

    @staticmethod
    def _odom_values(vals: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray] | str:
        """Position, unit quaternion and twist from the 13 floats ``p, quat (x, y, z, w), [v; w]``, or why not."""
        if not math.isfinite(sum(vals)):
            return "non-finite odometry"
        x, y, z, w = vals[3:7]
        norm = math.sqrt(x * x + y * y + z * z + w * w)
        if abs(norm - 1.0) > QUAT_TOLERANCE:
            return f"odometry quaternion norm {norm:.6g}, expected 1"
        inv = 1.0 / norm
        return np.array(vals[:3]), np.array((x * inv, y * inv, z * inv, w * inv)), np.array(vals[7:])

    def _drop(self, topic: str, reason: str) -> None:
        self.diag.count(f"dropped_{topic}")
        self.get_logger().warning(f"dropped a malformed /{topic} message: {reason}", throttle_duration_sec=1.0)

    # ================================================================== callbacks
    def _on_joint_state(self, data: bytes) -> None:
        t_in = self._perf()
        decoded = self._decode(data, self._js_decoder, JointState, "joint_states", self._joints_from_values,
                               self._parse_joints)
        if decoded is None:
            return
        stamp, parsed = decoded
        t = stamp.sec * 1_000_000_000 + stamp.nanosec
        if self._seen_joint_ns is not None and t <= self._seen_joint_ns:
            if t == self._seen_joint_ns:
                self.diag.count("duplicate_joint_states")
                return
            self._new_run("/arm/joint_states", t, self._seen_joint_ns)
        self._seen_joint_ns = t
        self._advance_clock(t, stamp)
        if self._first_ns is None:
            self._first_ns = t
        if isinstance(parsed, str):
            self._drop("joint_states", parsed)
            if self.mode == "realtime":
                self._rt_bad_joint = True
                return
            self._remember(self._joints, _Sample(t, stamp, None, bad=True))
            self._step(t, t_in)
            return
        sample = _Sample(t, stamp, parsed)
        self._last_joint_ns = t
        self._good_joints.append(t)
        if self.mode == "realtime":
            sample.rx_ns = self.get_clock().now().nanoseconds
            self._rt_joint = sample
            self._rt_bad_joint = False
            return
        self._remember(self._joints, sample)
        waiting = self._waiting
        if waiting is not None and waiting.t_ns < t:
            # the boundary step waited for an odometry that did not come; the arm node moved on (a miss there)
            waiting.answered = True
            self._waiting = None
            self.diag.count("abandoned_steps")
            self._feed_joints(waiting)
        self._step(t, t_in)

    def _on_odom(self, data: bytes) -> None:
        t_in = self._perf()
        decoded = self._decode(data, self._odom_decoder, Odometry, "odom", self._odom_from_values, self._parse_odom)
        if decoded is None:
            return
        stamp, parsed = decoded
        t = stamp.sec * 1_000_000_000 + stamp.nanosec
        if self._seen_odom_ns is not None and t <= self._seen_odom_ns:
            if t == self._seen_odom_ns:
                self.diag.count("duplicate_odom")
                return
            self._new_run("/satellite/odom", t, self._seen_odom_ns)
        self._seen_odom_ns = t
        self._advance_clock(t, stamp)
        if self._first_ns is None:
            self._first_ns = t
        if isinstance(parsed, str):
            self._drop("odom", parsed)
            if self.mode == "realtime":
                self._rt_bad_odom = True
                return
            self._remember(self._odoms, _Sample(t, stamp, None, bad=True))
            self._step(t, t_in)
            return
        sample = _Sample(t, stamp, parsed)
        self._last_odom_ns = t
        self._good_odoms.append(t)
        if self.mode == "realtime":
            sample.rx_ns = self.get_clock().now().nanoseconds
            self._rt_odom = sample
            self._rt_bad_odom = False
            return
        self._remember(self._odoms, sample)
        self._step(t, t_in)

    def _on_target_pose(self, msg: PoseStamped) -> None:
        if msg.header.frame_id not in (WORLD_FRAME, ""):
            self._drop("target_pose", f"frame_id {msg.header.frame_id!r}, expected {WORLD_FRAME!r}")
            return
        p, o = msg.pose.position, msg.pose.orientation
        try:
            self._set_target(np.array((p.x, p.y, p.z)), np.array((o.x, o.y, o.z, o.w)), msg.header.stamp)
        except ValueError as exc:
            self._drop("target_pose", str(exc))
            return
        self.diag.count("target_pose_updates")
        self.get_logger().info(f"new end-effector target from /controller/target_pose: "
                               f"{[p.x, p.y, p.z]}, {[o.x, o.y, o.z, o.w]}")

    # ================================================================== lockstep
    def _good_before(self, stamps: deque[int], t: int) -> int:
        """Newest good stamp strictly before ``t`` (the first stamp of the run if there is none)."""
        for s in reversed(stamps):  # appended in arrival order, which is stamp order within a run
            if s < t:
                return s
        assert self._first_ns is not None
        return self._first_ns

    def _stale_reason(self, t: int) -> str | None:
        """Why step ``t`` must command zero: the newest good sample of a topic before ``t`` is too old.

        Decided from the stamps before ``t`` only, so the answer does not depend on whether the joint state or
        the odometry stamped ``t`` arrives first (lockstep determinism).
        """
        timeout = self._timeout_ns
        if t - self._good_before(self._good_odoms, t) > timeout:
            return "stale_odom"
        if t - self._good_before(self._good_joints, t) > timeout:
            return "stale_joint_states"
        return None

    def _step(self, t: int, t_in: float) -> None:
        """Answer whatever is due at stamp ``t`` (lockstep); see the module docstring."""
        with self.step_guard:  # a stop signal waits until this step's commands and telemetry are all out
            self._step_guarded(t, t_in)

    def _step_guarded(self, t: int, t_in: float) -> None:
        j = self._joints.get(t)
        o = self._odoms.get(t)
        need_e = j is not None and not j.answered
        need_w = o is not None and not o.answered
        if not (need_e or need_w):
            return
        if j is not None and self._waiting is j and o is not None:
            self._waiting = None
        if (j is not None and j.bad) or (o is not None and o.bad):
            if j is not None and self._waiting is j:
                self._waiting = None
            reason = "malformed_joint_states" if j is not None and j.bad else "malformed_odom"
            self._answer_zero(j if need_e else None, o if need_w else None, reason)
            return
        reason = self._stale_reason(t)
        if j is not None and o is not None:
            if reason is None:
                self._step_both(j, o, need_e, need_w, t_in)
            else:  # keep the estimator anchored to the measurement; command zero
                self._feed_base(o)
                self._feed_joints(j)
                self._answer_zero(j if need_e else None, o if need_w else None, reason)
        elif j is not None:  # a joint state; no odometry with this stamp (yet)
            if reason is not None:
                self._answer_zero(j, None, reason)
            elif t % self._base_ns == 0:
                self._waiting = j  # a boundary: wait for the odometry stamped t
            else:
                self._step_joints(j, t_in)
        else:  # an odometry; no joint state with this stamp (yet)
            if reason is not None:
                self._answer_zero(None, o, reason)
            elif self._seen_joint_ns is not None and self._seen_joint_ns > t:
                self.diag.count("unmatched_odom")  # the joint state stamped t never came
                self._answer_zero(None, o, "stale_joint_states")
            # else: the joint state stamped t will come

    def _feed_base(self, o: _Sample) -> None:
        assert o.arrays is not None
        pos, quat, twist = o.arrays
        self.est.add_base(o.t_ns * 1e-9, pos, quat, twist)

    def _feed_joints(self, j: _Sample) -> None:
        if j.t_ns > self._est_joint_ns and j.arrays is not None:
            self._est_joint_ns = j.t_ns
            q, qd = j.arrays
            self.est.add_joints(j.t_ns * 1e-9, q, qd, check=False)  # _parse_joints made and checked them

    def _step_both(self, j: _Sample, o: _Sample, need_e: bool, need_w: bool, t_in: float) -> None:
        """A base boundary: measured ``(q, v)``, one computation, both commands (a late odometry: wrench only)."""
        assert j.arrays is not None and o.arrays is not None
        qj, qd = j.arrays
        pos, quat, twist = o.arrays
        ts = j.t_ns * 1e-9
        # base sample first, so that the estimator anchors at t without propagating the old estimate to t
        self._feed_base(o)
        self._feed_joints(j)
        q = np.concatenate((pos, quat, qj))
        v = np.concatenate((twist, qd))
        result = self._compute(q, v, j.stamp)
        j.answered = o.answered = True
        if result is None:
            self._answer_zero(j if need_e else None, o if need_w else None, "compute_error")
            return
        state, out = result
        if need_w:  # first: the arm gets it through the satellite (one hop more than the effort command)
            self._publish_wrench(o.stamp, out.f_b, out.tau_b)
            self._record_wrench(ts, out.f_b, out.tau_b)
        if need_e:
            self._publish_effort(j.stamp, out.tau)
        self._finish_step(j.stamp, state, t_in)

    def _step_joints(self, j: _Sample, t_in: float) -> None:
        """Between base boundaries: propagated base state, the effort command only."""
        j.answered = True
        self._feed_joints(j)
        if not self.est.ready:
            self._answer_zero(j, None, "waiting_for_inputs")
            return
        q, v = self.est.estimate()
        # the satellite holds the wrench of the last boundary over its 4 ms step: compensate that one
        result = self._compute(q, v, j.stamp, self._held_wrench)
        if result is None:
            self._answer_zero(j, None, "compute_error")
            return
        state, out = result
        self._publish_effort(j.stamp, out.tau)
        self._finish_step(j.stamp, state, t_in)

    def _answer_zero(self, j: _Sample | None, o: _Sample | None, reason: str) -> None:
        """Zero torque and/or zero base wrench (free floating) for the given samples; watchdog ``reason``."""
        if j is not None:
            j.answered = True
            self._publish_zero_effort(j.stamp)
            if reason != "waiting_for_inputs":
                self.diag.count("watchdog_zero_commands")
        if o is not None:
            o.answered = True
            zero = np.zeros(3)
            self._publish_wrench(o.stamp, zero, zero)
            self._record_wrench(o.t_ns * 1e-9, zero, zero)
            if reason != "waiting_for_inputs":
                self.diag.count("watchdog_zero_wrenches")
        self._set_watchdog(reason)

    # ================================================================== real time
    def _tick(self) -> None:
        """Real-time control step (1 kHz wall timer): newest samples, zero-order hold."""
        t_in = self._perf()
        now = self.get_clock().now()
        now_ns = now.nanoseconds
        stamp = now.to_msg()
        if self._last_tick_ns is not None:
            gap = now_ns - self._last_tick_ns
            if gap * 2 > 3 * self._period_ns:
                self.diag.count("deadline_misses", round(gap / self._period_ns) - 1)
        self._last_tick_ns = now_ns
        j, o = self._rt_joint, self._rt_odom
        new_odom = o is not None and o.t_ns > self._rt_odom_used_ns
        reason = None
        if j is None or o is None:
            reason = "waiting_for_inputs"
        elif self._rt_bad_joint:
            reason = "malformed_joint_states"
        elif self._rt_bad_odom:
            reason = "malformed_odom"
        # by the time of receipt: the simulator's stamps lag the wall clock by whatever it had to skip when it
        # overran (its time pauses), and a run of real-time inputs must not look stale for that
        elif now_ns - j.rx_ns > self._timeout_ns:
            reason = "stale_joint_states"
        elif now_ns - o.rx_ns > self._timeout_ns:
            reason = "stale_odom"
        if j is not None and j.answered:
            self.diag.count("stale_input_ticks")
        if reason is None:
            assert j is not None and o is not None
            if new_odom:
                self._rt_odom_used_ns = o.t_ns
                pos, quat, twist = o.arrays  # type: ignore[misc]
                self.est.add_base(o.t_ns * 1e-9, pos, quat, twist)
            self._feed_joints(j)
            j.answered = True
            if not self.est.ready:
                reason = "waiting_for_inputs"
        if reason not in STALE_REASONS:
            self._end_zero_streak()
        if reason is not None:
            self._publish_zero_effort(stamp)
            self._steps += 1
            if reason in STALE_REASONS:
                self._rt_zero_streak += 1  # counted once the inputs come back (see _end_zero_streak)
            elif reason != "waiting_for_inputs":
                self.diag.count("watchdog_zero_commands")
            if new_odom or self._steps % max(1, self._base_ns // self._period_ns) == 0:
                zero = np.zeros(3)
                self._publish_wrench(stamp, zero, zero)
                self._record_wrench(now_ns * 1e-9, zero, zero)
                if new_odom and o is not None:
                    self._rt_odom_used_ns = o.t_ns
            self._set_watchdog(reason)
            self.diag.tick()
            return
        q, v = self.est.estimate()
        result = self._compute(q, v, stamp, None if new_odom else self._held_wrench)
        if result is None:
            self._publish_zero_effort(stamp)
            zero = np.zeros(3)
            self._publish_wrench(stamp, zero, zero)
            self._record_wrench(now_ns * 1e-9, zero, zero)
            self._set_watchdog("compute_error")
            self.diag.tick()
            return
        state, out = result
        self._publish_effort(stamp, out.tau)
        if new_odom:
            self._publish_wrench(stamp, out.f_b, out.tau_b)
            self._record_wrench(now_ns * 1e-9, out.f_b, out.tau_b)
        self._finish_step(stamp, state, t_in)
        if self.last_command_latency > self._period_ns * 1e-9:
            self.diag.count("overruns")

    def _end_zero_streak(self) -> None:
        """Real time: count the zero commands of a stale-input episode that ended (``watchdog_zero_commands``).

        An episode still going on is not a fault yet: it is what every real-time run ends with, the controller
        ticking on after the simulator was stopped; diagnostics show it as ``zero_commands_ongoing``.
        """
        if self._rt_zero_streak:
            self.diag.count("watchdog_zero_commands", self._rt_zero_streak)
            self._rt_zero_streak = 0

    # ================================================================== the core, commands, telemetry
    def _compute(self, q: np.ndarray, v: np.ndarray, stamp: Any,
                 held: np.ndarray | None = None) -> tuple[SpaceRobotState, Any] | None:
        """Model state and control law; ``held``: the base wrench the satellite holds over this step (or None)."""
        try:
            if self._step_core is not None and self._start_pose is not None:  # (the telemetry of the state)
                out, telemetry = self._step_core(q, v, held)
                return telemetry, out
            state = self.robot.state(q, v, check=False)
            if self._start_pose is None:
                self._capture(state, stamp)
            out = self.ctl.compute(state, held_base_wrench=held)
        except Exception as exc:  # noqa: BLE001 - nothing may crash the node: zero commands, counted, logged
            self.diag.count("compute_errors")
            self.get_logger().error(f"control step failed, commanding zero: {exc!r}", throttle_duration_sec=1.0)
            return None
        return state, out

    def _capture(self, state: SpaceRobotState, stamp: Any) -> None:
        """First control step: the start pose and CoM; the targets from the parameters or from these."""
        self._start_pose = (state.ee_position.copy(), state.ee_quaternion.copy())
        self._start_com = state.com_position.copy()
        p = self.params.values
        if self.ctl.target is None:  # not set by /controller/target_pose before the first step
            pos = np.array(p["target_position"]) if len(p["target_position"]) else self._start_pose[0]
            quat = np.array(p["target_orientation"]) if len(p["target_orientation"]) else self._start_pose[1]
            self.ctl.set_target(pos, quat)
        if self.ctl.com_setpoint is None:
            self.ctl.set_com_setpoint(np.array(p["com_setpoint"]) if len(p["com_setpoint"]) else self._start_com)
        self._publish_target(stamp)

    def _set_target(self, position: np.ndarray, quaternion: np.ndarray, stamp: Any = None) -> None:
        self.ctl.set_target(position, quaternion)
        self._publish_target(stamp)

    def _publish_target(self, stamp: Any = None) -> None:
        target = self.ctl.target
        if target is None:
            return
        pos, quat = target
        if stamp is None:
            self.sync_clock()
        msg = PoseStamped()
        msg.header.frame_id = WORLD_FRAME
        msg.header.stamp = stamp if stamp is not None else self.get_clock().now().to_msg()
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = pos.tolist()
        o = msg.pose.orientation
        o.x, o.y, o.z, o.w = quat.tolist()
        self._target_pub.publish(msg)

    def _publish_effort(self, stamp: Any, tau: np.ndarray) -> None:
        self._send_effort(self._effort_cdr.pack_array(stamp.sec, stamp.nanosec, tau))

    def _publish_zero_effort(self, stamp: Any) -> None:
        self._send_effort(self._effort_cdr.pack(stamp.sec, stamp.nanosec, self._zero_effort))

    def _publish_wrench(self, stamp: Any, f_b: np.ndarray, tau_b: np.ndarray) -> None:
        self._send_wrench(self._wrench_cdr.pack_array(stamp.sec, stamp.nanosec, np.concatenate((f_b, tau_b))))

    def _record_wrench(self, t: float, f_b: np.ndarray, tau_b: np.ndarray) -> None:
        """The base wrench the satellite applies from ``t`` on (it holds each command for its step)."""
        self._held_wrench = np.concatenate((f_b, tau_b))
        try:
            self.est.add_wrench(t, f_b, tau_b)
        except ValueError as exc:  # an older stamp than the last recorded one: a late answer; keep the newest
            self.diag.count("late_wrench_records")
            self.get_logger().debug(f"wrench not recorded: {exc}")

    def _finish_step(self, stamp: Any, state: SpaceRobotState, t_in: float) -> None:
        """After the commands: timing, watchdog ok, telemetry (eqs. 5, 9, 29), counters."""
        t_cmd = self._perf()
        self._set_watchdog("ok")
        self._steps += 1
        if self._steps % self._telemetry_every == 0:
            self._publish_telemetry(stamp, state)
        t_end = self._perf()
        i = self._timing_n % TIMING_WINDOW
        self._timing_cmd[i] = t_cmd - t_in
        self._timing_total[i] = t_end - t_in
        self._timing_n += 1
        self.last_command_latency = t_cmd - t_in
        self.diag.tick()

    def _publish_telemetry(self, stamp: Any, state: SpaceRobotState) -> None:
        sec, nsec = stamp.sec, stamp.nanosec
        point = self._point_cdr
        self._send_com(point.pack_array(sec, nsec, state.com_position))
        h = state.momentum
        self._send_vc(point.pack_array(sec, nsec, state.com_velocity))
        self._send_ht(point.pack_array(sec, nsec, h[:3]))
        self._send_hr(point.pack_array(sec, nsec, h[3:]))
        self._send_ee(self._pose_cdr.pack_array(sec, nsec, np.concatenate((state.ee_position, state.ee_quaternion))))
        self._send_manip(serialize_float64(float(state.manipulability)))

    def _set_watchdog(self, reason: str) -> None:
        if reason == self.watchdog:
            return
        if self.watchdog == "ok" and reason != "ok":
            self.diag.count("watchdog_trips")
        if reason not in ("ok", "waiting_for_inputs"):
            self.get_logger().warning(f"watchdog: {reason}, commanding zero (free floating)",
                                      throttle_duration_sec=1.0)
        elif reason == "ok" and self.watchdog != "waiting_for_inputs":
            self.get_logger().info(f"watchdog: good inputs again after {self.watchdog}, control resumed",
                                   throttle_duration_sec=1.0)
        self.watchdog = reason

    # ================================================================== parameters and diagnostics
    def _on_change(self, changes: dict[str, Any]) -> None:
        """Validate a run-time change as a whole (``ValueError`` refuses it, nothing changed), then apply it."""
        gains = {k: changes[k] for k in GAIN_NAMES if k in changes}
        if gains:
            merged = asdict(self.ctl.gains)
            merged.update(gains)
            ControllerGains(**merged).validate()
        strategy = changes.get("strategy")
        if strategy is not None and strategy not in STRATEGIES:
            raise ValueError(f"unknown strategy {strategy!r}; expected one of {', '.join(STRATEGIES)}")
        values = {**self.params.values, **changes}
        new_target = None
        if ("target_position" in changes or "target_orientation" in changes) and self._start_pose is not None:
            cur = self.ctl.target
            assert cur is not None
            pos = np.array(values["target_position"]) if len(values["target_position"]) else (
                self._start_pose[0] if "target_position" in changes else cur[0])
            quat = np.array(values["target_orientation"]) if len(values["target_orientation"]) else (
                self._start_pose[1] if "target_orientation" in changes else cur[1])
            if quat.shape != (4,) or abs(float(np.linalg.norm(quat)) - 1.0) > QUAT_TOLERANCE:
                raise ValueError("target_orientation must be a unit quaternion (x, y, z, w)")
            new_target = (pos, quat)
        new_com = None
        if "com_setpoint" in changes and self._start_com is not None:
            new_com = np.array(values["com_setpoint"]) if len(values["com_setpoint"]) else self._start_com
        # everything validated: apply (each call below validates again and cannot fail now)
        if gains:
            self.ctl.set_gains(**gains)
        if strategy is not None:
            self.ctl.set_strategy(strategy)
        if new_target is not None:
            self._set_target(*new_target)
        if new_com is not None:
            self.ctl.set_com_setpoint(new_com)
        if "state_timeout" in changes:
            self._timeout_ns = sec_to_ns(float(changes["state_timeout"]))
        if "telemetry_every" in changes:
            self._telemetry_every = int(changes["telemetry_every"])
        self.get_logger().info(f"parameters changed: {changes}")

    def timing(self) -> dict[str, float]:
        """Median and p99 (us) of the callback time, message in to commands out and to telemetry out."""
        n = min(self._timing_n, TIMING_WINDOW)
        if n == 0:
            return {"samples": 0.0}
        cmd = self._timing_cmd[:n] * 1e6
        tot = self._timing_total[:n] * 1e6
        c50, c99 = np.percentile(cmd, (50, 99))
        t50, t99 = np.percentile(tot, (50, 99))
        return {"samples": float(n), "commands_median_us": float(c50), "commands_p99_us": float(c99),
                "total_median_us": float(t50), "total_p99_us": float(t99)}

    def refresh_diagnostics(self) -> None:
        """Put the current values (strategy, watchdog, saturation, timing ...) into the diagnostics."""
        d = self.diag
        d.set("mode", self.mode)
        d.set("compute_backend", self.compute_backend)
        d.set("strategy", self.ctl.strategy)
        d.set("watchdog", self.watchdog)
        d.set("control_steps", self._steps)
        if self.mode == "realtime":
            d.set("zero_commands_ongoing", self._rt_zero_streak)
        for k, v in self.ctl.saturation_counts.items():
            d.set(f"saturation_{k}", v)
        d.set("nonfinite_commands", self.ctl.nonfinite_count)
        d.set("estimator_unmatched_base_samples", self.est.unmatched_base_samples)
        for k, v in self.timing().items():
            d.set(f"callback_{k}", f"{v:.1f}" if k != "samples" else int(v))
        target = self.ctl.target
        if target is not None:
            d.set("target_position", [round(x, 6) for x in target[0].tolist()])

    def close(self) -> None:
        """Called by :func:`run_node` at shutdown: nothing to release beyond the ROS entities."""
        if self._timer is not None:
            self._timer.cancel()


def main(args: list[str] | None = None) -> int:
    """Console-script entry point: ``controller_node [--ros-args ...]``."""
    return run_node(ControllerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
