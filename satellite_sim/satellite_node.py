"""Satellite node: the facility's satellite computer, a thin ROS adapter around :class:`SatellitePart` (250 Hz).

Publishes ``/satellite/odom`` (nav_msgs/Odometry: pose of ``base_link`` in ``world``, twist ``[v_b; w_b]`` in
``base_link`` = ``child_frame_id``) every satellite step, and ``/satellite/wrench_applied`` (WrenchStamped,
``base_link``, stamped ``t``: the wrench the base gets over ``[t, t + dt)``, after the facility's delay and
saturation; its propellant, :class:`ThrusterModel`, in ``/diagnostics``); takes ``/satellite/wrench_cmd``
(WrenchStamped, ``[f_b; tau_b]`` at the base origin, ``base_link`` axes) and the arm's coupling messages (the
``/sim/`` topics: :mod:`satellite_sim.node_common`). Each facility effect it applies is a read-only parameter
(:data:`satellite_sim.plant.effects.SATELLITE_FIELDS`). It never samples ``/contact/wrench``: the arm applies the
contact at 1 kHz and reports its exact impulse in every ``/sim/arm_to_satellite`` message. The part is built when
the arm's first coupling message (t = 0) arrives, the start signal of a run. In lockstep with ``use_sim_time`` the
node's ROS time is its plant time (no ``/clock`` reader; see ``_set_plant_time``).

Lockstep (DESIGN.md; the arm owns ``/clock``), at each tick ``t``: ``advance()`` once the arm's sample stamped
``t`` is in -> publish ``/satellite/odom`` stamped ``t`` -> wait up to ``lockstep_timeout`` for
``/satellite/wrench_cmd`` stamped ``t`` (a miss: zero wrench, counted; no wait while nobody publishes one) ->
``command()`` -> publish ``/sim/satellite_to_arm``: :class:`SplitPlant`'s order, so a lockstep run over ROS
reproduces the offline split plant bit for bit.

Real time, alone (in the composed facility the arm's loop drives this part: :mod:`satellite_sim.facility_node`): a
4 ms grid anchored at the start signal; the newest valid command is held (zero after ``command_timeout``), a tick
whose command is older than the previous tick's odometry is a miss, a tick begun over a period late is still
published with its grid stamp (``late_ticks``), joint samples not in one arm step after the tick are
extrapolated (counted). The arm is the wall-clock master: when it is behind a tick, the schedule moves on by that
much (``overruns``, ``overrun_steps``); ticks this node is late for are caught up, never skipped, so its time
stays the arm's. A tick is computed at most ``PREDICTION_LIMIT_NS`` ahead of the arm's newest sample.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from geometry_msgs.msg import WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from std_msgs.msg import Float64MultiArray

from satellite_sim.node_common import (
    ARM_TO_SAT_TOPIC,
    SAT_CONFIG_TOPIC,
    SAT_TO_ARM_TOPIC,
    CommandInput,
    array_msg,
    build_robot,
    checked_wrench,
    coupling_values,
    put_fast_command,
    received_at,
    wait_for_graph,
)
from satellite_sim.node_params import declare_effects, satellite_param_specs
from satellite_sim.plant.arm import ArmPart
from satellite_sim.plant.effects import (
    SATELLITE_FIELDS,
)
from satellite_sim.plant.lost_samples import RecentArmSamples
from satellite_sim.plant.messages import ArmToSatellite, SatelliteToArm
from satellite_sim.plant.satellite import SatellitePart
from satellite_sim.plant.thrusters import ThrusterModel
from space_robot_control.lateness import Lateness
from space_robot_control.ros.cdr import (
    StampedCdr,
    odometry_cdr,
    serialize_float64_multiarray,
    template_decoder,
)
from space_robot_control.ros.clock import ClockFeed, stamp_to_ns, warn_time_source
from space_robot_control.ros.diagnostics import Diagnostics
from space_robot_control.ros.executor import LeanExecutor, context_ok, drain, raw_publisher, spin_until
from space_robot_control.ros.params import declare_parameters, inertia_matrix
from space_robot_control.ros.qos import QOS_COUPLING, QOS_LATCHED, QOS_PUB, QOS_SUB
from space_robot_control.ros.shutdown import run_node

ODOM_TOPIC = "/satellite/odom"
WRENCH_CMD_TOPIC = "/satellite/wrench_cmd"
WRENCH_APPLIED_TOPIC = "/satellite/wrench_applied"
SAMPLE_WAIT = 0.02  # s, real time: longest wait for the arm's sample of a tick before predicting it
PREDICTION_LIMIT_NS = 100_000_000
"""Real time: the farthest (ns) a tick is computed ahead of the arm's newest sample; beyond it the node waits."""


class SatelliteNode(Node):
    """``/satellite/odom`` at 250 Hz from :class:`SatellitePart`; lockstep or real time (module docstring)."""

    def __init__(self, composed: bool = False, executor: LeanExecutor | None = None, **kwargs: Any) -> None:
        """The satellite node; ``composed``: in the facility process, on its ``executor`` (module docstring).

        The facility (:mod:`satellite_sim.facility_node`) hands it the arm's samples (:meth:`receive_arm_samples`)
        and takes its messages from :attr:`to_arm`; alone it is coupled over DDS. ``kwargs``: rclpy's Node options.
        """
        super().__init__("satellite_node", **kwargs)
        self.composed = composed
        self.params = declare_parameters(self, satellite_param_specs())
        p = self.params
        self.dt_ns = round(1e9 / p["rate"])
        self.lockstep = p["mode"] == "lockstep"
        self.realtime = not self.lockstep  # (run_node: no garbage collection in a real-time loop)
        self.effects, effects_text = declare_effects(self, p["effects"], p["effects_seed"], SATELLITE_FIELDS)
        self.effects.delay_steps("wrench_delay", self.dt_ns * 1e-9)  # refuse a delay off the grid now
        self.robot = build_robot(p["mass"], p["inertia"])
        quat = np.asarray(p["initial_orientation"], dtype=float)
        self.initial_pose = np.concatenate([p["initial_position"], quat / np.linalg.norm(quat)])
        self.initial_twist = np.asarray(p["initial_twist"], dtype=float)
        self.part: SatellitePart | None = None
        self._fuel = ThrusterModel(p["isp"], p["thruster_lever_arm"])  # propellant_kg: since the part was built
        self._run_id = 0  # incremented by every start signal (t = 0 from the arm)
        self._start_wall = 0.0
        self._start_stamp_ns = 0
        self._started_run = 0
        self._sample_stamps: set[int] = set()
        self._sample_source: dict[int, int] = {}
        self._odom_walls = (-math.inf, -math.inf)  # real time: when the last two odometries went out

        self.odom_pub = self.create_publisher(Odometry, ODOM_TOPIC, QOS_PUB)
        self.applied_pub = self.create_publisher(WrenchStamped, WRENCH_APPLIED_TOPIC, QOS_PUB)
        self._applied_cdr = StampedCdr("base_link", 6)
        self.s2a_pub = self.create_publisher(Float64MultiArray, SAT_TO_ARM_TOPIC, QOS_COUPLING)
        self.config_pub = self.create_publisher(Float64MultiArray, SAT_CONFIG_TOPIC, QOS_LATCHED)
        # the hot path publishes pre-serialized bytes through the C publish (ros.executor.raw_publisher)
        self._send_odom, self._send_applied, self._send_s2a = (
            raw_publisher(self.odom_pub), raw_publisher(self.applied_pub), raw_publisher(self.s2a_pub))
        # raw CDR: the layouts of our controller and arm node are read without a message object (the fast path of
        # cdr.TemplateDecoder and cdr.float64_multiarray_values); anything else is deserialized and checked
        wrench = StampedCdr("base_link", 6)
        self._wrench_decoder = template_decoder(lambda v: wrench.pack_array(0, 0, v), 6)
        self.create_subscription(WrenchStamped, WRENCH_CMD_TOPIC, self._on_wrench, QOS_SUB, raw=True)
        if not composed:  # composed: the arm's samples come in process (receive_arm_samples)
            self.create_subscription(Float64MultiArray, ARM_TO_SAT_TOPIC, self._on_arm, QOS_COUPLING, raw=True)
        self.to_arm: Callable[[SatelliteToArm], None] | None = None
        """Composed: takes each ``/sim/satellite_to_arm`` message in process (still published, for the record)."""
        self.received = 0  # messages taken by the callbacks (for drain())
        self.progress: Callable[[], int] = lambda: self.received  # composed: every node's of the process
        self.diag = Diagnostics(self, expected_rate=p["rate"],
                                warn_keys=("misses", "free_floating_steps", "dropped_wrench_cmd", "dropped_coupling",
                                           "command_timeouts", "interpolated_samples"),
                                refresh=self._update_diag)
        self.executor_ = executor if executor is not None else LeanExecutor()
        self.executor_.add_node(self)
        self.wrench_cmd = CommandInput(self, self.executor_, self.diag, WRENCH_CMD_TOPIC, "wrench_cmd",
                                       "zero wrench", lambda: self.progress())
        self._set_covariance()
        self._odom_cdr = odometry_cdr("world", "base_link")
        # lockstep with use_sim_time: the ROS time is the plant time, not /clock (see _set_plant_time)
        self._clock_feed = ClockFeed.detach(self) if self.lockstep else None
        self.stamp_base_ns = 0  # lockstep: stamps are the plant time; real time: system time at the start
        inertia = inertia_matrix(p["inertia"])
        cfg = np.concatenate([[self.dt_ns * 1e-9, p["mass"]], np.diag(inertia), [inertia[0, 1], inertia[0, 2],
                              inertia[1, 2]], self.initial_pose, self.initial_twist])
        self.config = cfg
        """The ``/sim/satellite_config`` values (:data:`CONFIG_FIELDS`): what the arm builds its model from."""
        self.config_pub.publish(array_msg(cfg))
        self.get_logger().info(f"mode {p['mode']}, {p['rate']} Hz, mass {p['mass']} kg, effects {effects_text}")
        warn_time_source(self, self.lockstep)

    # ------------------------------------------------------------------ callbacks (never raise)
    def _set_covariance(self) -> None:
        self._pose_cov, self._twist_cov = self.effects.odometry_covariances()

    def _set_plant_time(self, t_ns: int) -> None:
        """Lockstep with ``use_sim_time``: the ROS time from the plant instead of ``/clock``.

        In lockstep this node's plant time at a tick is the simulated time itself (the arm node's ``/clock`` at
        that step carries the same integer nanoseconds), so the node's ROS time is set from it at every tick
        (through rclpy's TimeSource, as a ``/clock`` message would) and the 1 kHz ``/clock`` subscription, which
        woke the node every simulated millisecond for nothing else, is dropped. ``use_sim_time`` stays true;
        between ticks the clock reads the last tick (it stamps only the 1 Hz diagnostics).
        """
        if self._clock_feed is not None:
            self._clock_feed.set_ns(t_ns)

    def _drop(self, key: str, reason: str) -> None:
        self.diag.count(key)
        self.get_logger().warning(f"dropped: {reason}", throttle_duration_sec=1.0)

    def _on_wrench(self, data: bytes, info: dict[str, Any]) -> None:
        """A base wrench command (raw CDR): the fast path for our controller's layout, else deserialized."""
        self.received += 1
        self.wrench_cmd.heard()
        try:  # the fast path: frame base_link (see cdr.TemplateDecoder)
            rx = received_at(info)
            if put_fast_command(self._wrench_decoder, data, self.wrench_cmd.inbox, self._drop, "dropped_wrench_cmd",
                                "wrench_cmd", rx):
                return
            msg = deserialize_message(data, WrenchStamped)
            w, reason = checked_wrench(msg, "base_link", "wrench_cmd")
            if w is None:
                self._drop("dropped_wrench_cmd", reason)
                return
            self.wrench_cmd.inbox.put(stamp_to_ns(msg.header.stamp), w, rx)
        except Exception as exc:  # noqa: BLE001 - no message may crash the node
            self._drop("dropped_wrench_cmd", f"malformed wrench_cmd ({exc})")

    def _on_arm(self, raw: bytes, info: dict[str, Any]) -> None:
        """One /sim/arm_to_satellite message (raw CDR); ``info``: its MessageInfo (two arguments: rclpy passes it)."""
        self.received += 1
        try:
            data = coupling_values(raw)
            size = ArmToSatellite.SIZE
            if data.size == 0 or data.size % size:
                raise ValueError(f"{data.size} values, expected a multiple of {size}")
            samples = [ArmToSatellite.from_array(data[i:i + size]) for i in range(0, data.size, size)]
        except Exception as exc:  # noqa: BLE001 - no message may crash the node
            self._drop("dropped_coupling", f"bad {ARM_TO_SAT_TOPIC} message ({exc})")
            return
        self.receive_arm_samples(samples, info.get("source_timestamp"))

    def receive_arm_samples(self, samples: list[ArmToSatellite], src: int | None = None) -> None:
        """The arm's coupling samples of one message, oldest first (over DDS, or in process when composed).

        ``src``: the message's DDS source timestamp (system clock, ns), by which real time sees a late arm.
        """
        for m in samples:  # one sample, or (lockstep) the samples of a satellite period, oldest first
            self._on_arm_sample(m)
            if src and not self.lockstep and self.part is not None:
                t_ns = round(m.t * 1e9)
                if t_ns % self.dt_ns == 0:
                    self._sample_source[t_ns] = src

    def _on_arm_sample(self, m: ArmToSatellite) -> None:
        t_ns = round(m.t * 1e9)
        if t_ns == 0:  # the start signal of a run (the arm's initial joint state)
            if self.part is not None:
                self.get_logger().warning("the arm restarted at t = 0: restarting the satellite part")
                self.diag.count("restarts")
            # build the part now, so that the samples that follow are not lost; the loops see the new run id.
            # Real time: the schedule is anchored at the arrival of the start signal (the arm's t = 0)
            self._start_wall = time.monotonic()
            self._start_stamp_ns = self.get_clock().now().nanoseconds
            self._build_part(m)
            return
        if self.part is None:
            self.diag.count("ignored_before_start")
            return
        self.part.receive(m)
        self._sample_stamps.add(t_ns)
        self._recent.add(t_ns, m)

    # ------------------------------------------------------------------ stepping
    def _build_part(self, m: ArmToSatellite) -> None:
        q0 = self.robot.configuration(m.joint_position, self.initial_pose[:3], self.initial_pose[3:])
        v0 = np.concatenate([self.initial_twist, m.joint_velocity])
        self.part = SatellitePart(self.robot, q0, v0, dt=self.dt_ns * 1e-9, arm_dt=m.dt, effects=self.effects)
        self.propellant_kg = 0.0
        self.arm_dt_ns = round(m.dt * 1e9)
        self._sample_stamps = set()
        self._sample_source = {}  # real time: tick sample stamp -> its DDS source timestamp (ns)
        self._recent = RecentArmSamples(m, self.dt_ns, self.arm_dt_ns)  # real time: to fill a lost sample in
        self.wrench_cmd.inbox.clear()
        self._run_id += 1

    def _t_ns(self) -> int:
        assert self.part is not None
        return self.part.steps * self.dt_ns

    def _publish_odom(self) -> None:
        assert self.part is not None
        o = self.part.odometry()
        # published as bytes with zeroed CDR padding: the wire bytes depend on the values only
        t_ns = self.stamp_base_ns + self._t_ns()
        self._set_plant_time(t_ns)
        self._send_odom(self._odom_cdr.pack_array(
            t_ns // 1_000_000_000, t_ns % 1_000_000_000,
            np.concatenate((o.position, o.quaternion, self._pose_cov, o.twist, self._twist_cov))))
        self._odom_walls = (self._odom_walls[1], time.monotonic())  # the previous tick's and this one's

    def _command(self, wrench: np.ndarray | None, send: bool = True) -> SatelliteToArm | None:
        """Apply ``wrench`` from this tick on; the arm's message, handed over if ``send`` (None: a new run began)."""
        assert self.part is not None
        if self._run_id != self._started_run:
            return None
        m = self.part.command(wrench)
        if send and self.to_arm is not None:
            self.to_arm(m)
        return m

    def _command_and_send(self, wrench: np.ndarray | None, send: bool = True) -> None:
        m = self._command(wrench, send)
        if m is not None:
            self._record_command(m if send else None)

    def _record_command(self, m: SatelliteToArm | None) -> None:
        """The tick's messages for the record: ``m`` to the arm (unless None), the wrench applied from the tick."""
        assert self.part is not None
        if m is not None:
            self._send_s2a(serialize_float64_multiarray(m.to_array()))
        # the wrench the base gets over [t, t + dt): the command after delay and saturation
        t_ns = self.stamp_base_ns + self._t_ns()
        self._send_applied(self._applied_cdr.pack_array(
            t_ns // 1_000_000_000, t_ns % 1_000_000_000, self.part.base_wrench))
        self.propellant_kg += self._fuel.propellant(self.part.base_wrench, self.dt_ns * 1e-9)
        self.diag.tick()

    def _wait_start(self) -> bool:
        while context_ok(self.context):
            if self._run_id > self._started_run:
                self._started_run = self._run_id
                return True
            self.executor_.spin_once(timeout_sec=0.1)
        return False

    def _update_diag(self) -> None:
        if self.part is not None:
            self.diag.set("sim_time_s", f"{self._t_ns() * 1e-9:.3f}")
            self.diag.set("propellant_used_kg", repr(self.propellant_kg))
            for key in ("predicted_samples", "extrapolated_samples", "late_impulses"):
                if hasattr(self.part, key):
                    self.diag.set(key, getattr(self.part, key))

    def run(self) -> None:
        """The node's main loop (called by :func:`run_node`)."""
        ex = self.executor_
        checks = self.participant_checks()
        if checks:
            wait_for_graph(self, ex, checks, self.params["startup_timeout"], self.params["start_delay"])
        while context_ok(self.context):
            if not self._wait_start():
                return
            if self.lockstep:
                self._run_lockstep()
            else:
                self._run_realtime()

    def participant_checks(self) -> dict[str, Callable[[], bool]]:
        """What the lockstep start-up waits for (``wait_for``, ``min_state_subscribers``): name -> test."""
        checks: dict[str, Callable[[], bool]] = {}
        if self.lockstep and "controller" in self.params["wait_for"]:
            # the controller must be matched both ways before odom(0) goes out (a VOLATILE sample published
            # before the reader is matched is lost, and the run would start with a miss)
            checks["controller"] = lambda: (self.count_publishers(WRENCH_CMD_TOPIC) > 0
                                            and self.count_subscribers(ODOM_TOPIC) > 0)
        n_readers = self.params["min_state_subscribers"]
        if self.lockstep and n_readers > 0:  # e.g. the recorder too: matched to this writer, not only discovered
            checks[f"{n_readers} readers of {ODOM_TOPIC}"] = lambda: self.odom_pub.get_subscription_count() >= n_readers
        return checks

    def _run_lockstep(self) -> None:
        ex = self.executor_
        self.lockstep_tick(advance=False)
        while context_ok(self.context) and self._run_id == self._started_run:
            assert self.part is not None
            if (self.part.steps + 1) * self.dt_ns not in self._sample_stamps:  # the arm's sample ending the step
                ex.spin_once(timeout_sec=0.1)
                continue
            self.lockstep_tick()

    def lockstep_tick(self, advance: bool = True) -> None:
        """One lockstep tick once the arm's samples are in (module docstring); ``advance`` false: t = 0's."""
        self.lockstep_advance(advance)
        m = self.lockstep_command()
        if m is not None:
            self._record_command(m)

    def lockstep_advance(self, advance: bool = True) -> None:
        """Integrate to the tick whose samples are in (``advance`` false: t = 0, nothing to integrate); odometry."""
        part = self.part
        assert part is not None
        if advance:
            need = (part.steps + 1) * self.dt_ns
            part.advance()
            self._sample_stamps = {s for s in self._sample_stamps if s > need}
        self._publish_odom()

    def lockstep_command(self) -> SatelliteToArm | None:
        """Wait for the tick's wrench (lockstep's timeouts), apply it; the arm's message (None: a new run, a stop)."""
        wrench = self.wrench_cmd.at_step(self._t_ns(), self.params["lockstep_timeout"],
                                         self.params["free_float_after"])
        return self._command(wrench) if context_ok(self.context) else None

    def _newest_wrench(self, answer_to: int | None = None, by: float | None = None) -> np.ndarray | None:
        """Real time: the newest wrench command (``answer_to``, ``by``: see :meth:`CommandInput.newest`).

        Alone, the node applies at a tick the answer to the previous tick's odometry: a miss unless a command came
        since that went out (its stamps are on its own grid, which the arm's, and so the controller's, is not).
        """
        if answer_to is None and self._t_ns():
            return self.wrench_cmd.newest(self.params["command_timeout"], fresh_since=self._odom_walls[0])
        return self.wrench_cmd.newest(self.params["command_timeout"], answer_to, by=by)

    def _run_realtime(self) -> None:
        ex = self.executor_
        self.stamp_base_ns = self._start_stamp_ns
        self.diag.set("stamp_base_ns", self.stamp_base_ns)  # the stamp of step 0: misses are gaps after it
        wall0 = self._start_wall
        dt = self.dt_ns * 1e-9
        grace = self.arm_dt_ns * 1e-9
        lateness = self.diag.lateness = Lateness()
        self._publish_odom()
        self._command_and_send(self.wrench_cmd.newest(self.params["command_timeout"]))
        while context_ok(self.context) and self._run_id == self._started_run:
            part = self.part
            assert part is not None
            j = part.steps + 1
            deadline = wall0 + j * dt
            need = j * self.dt_ns
            # the tick, then the arm's sample of it: one arm step past the deadline, or up to SAMPLE_WAIT when the
            # arm (the wall-clock master) is behind: predicting joints it has not computed yet costs for nothing
            spin_until(ex, lambda: False, max(0.0, deadline - time.monotonic()))
            lateness.add(time.monotonic() - deadline)
            spin_until(ex, lambda need=need: need in self._sample_stamps,
                       max(deadline + grace - time.monotonic(), SAMPLE_WAIT))
            drain(ex, self.progress)  # take what arrived even when behind the schedule
            # An arm behind this tick (its sample not in, or published over a period late) moves the schedule on
            # by that much (overrun steps). The plant never skips a tick: one this node is late for is caught up,
            # a pass of this loop each without waiting, so its time stays the arm's.
            newest_ns = round(part.newest_sample_t * 1e9)  # the arm's newest sample in (ns)
            reached = newest_ns >= need
            src = self._sample_source.pop(need, None)
            if not reached or src is not None:
                ref = time.monotonic() if not reached else src * 1e-9 + (time.monotonic() - time.time())
                arm_late = int((ref - deadline - grace) / dt)  # whole periods the arm is behind this tick
                if arm_late > 0:
                    wall0 += arm_late * dt
                    self.diag.count("overruns")
                    self.diag.count("overrun_steps", arm_late)
            if not reached and need - newest_ns > PREDICTION_LIMIT_NS:
                # the arm is silent (stopped, or stalled): wait for it, not predict ever farther ahead
                self.diag.count("arm_silent_waits")
                continue
            late = int((time.monotonic() - wall0) / dt) - j  # whole periods behind the schedule
            self.diag.set("behind_ticks", late)  # the backlog still to catch up (ticks computed late, not skipped)
            filled = self._recent.fill_gap(part)  # a joint sample that never came (the frontier stuck behind newer)
            if filled:
                self.diag.count("interpolated_samples", filled)
            part.advance()
            self._sample_stamps = {s for s in self._sample_stamps if s > need}
            for k in [k for k in self._sample_source if k <= need]:
                del self._sample_source[k]
            if late >= 1:
                self.diag.count("late_ticks")  # published even so, with its grid stamp
            self._publish_odom()
            # catching up, the arm gets the last message only (older ones would be older than its history):
            # caught up once its samples do not reach the next tick, less than half its history behind
            caught_up = (round(part.newest_sample_t * 1e9) < (part.steps + 1) * self.dt_ns
                         and late * self.dt_ns <= ArmPart.HISTORY * self.arm_dt_ns // 2)
            self._command_and_send(self._newest_wrench(), send=caught_up)


def main(args: list[str] | None = None) -> int:
    """Console-script entry point: ``satellite_node [--ros-args ...]``."""
    return run_node(SatelliteNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
