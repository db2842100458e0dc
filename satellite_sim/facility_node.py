"""``facility_node``: the facility composed, its satellite, arm and contact nodes in one process on one executor.

Run: ``facility_node [--satellite FILE ...] [--arm FILE ...] [--contact FILE ...] [--controller [FILE ...]]
[--ros-args ...]``.

In the manner of ROS 2 composition, each node stays a ROS node with its own name, parameters, publishers and
``/diagnostics`` (``satellite_node``, ``arm_node``, ``contact_node``, as when each runs in its own process); each
takes the params files given after its option, in order (by default the packaged ``config/<node>.yaml``), and the
``--ros-args`` after them apply to all three (e.g. ``-p mode:=realtime``; a file with ``/arm_node:`` keys is read
by that node only). What the process changes is the coupling: the ``/sim/`` messages of every step are handed
from one part to the other by a function call (they are still published, so a bag holds them as before), and one
loop drives both parts in :class:`~satellite_sim.plant.split.SplitPlant`'s order, so nothing waits on a process
hop of the facility's own.

- Lockstep: at each arm step the arm's :meth:`~satellite_sim.arm_node.ArmNode.lockstep_step` (it waits for the
  controller's effort command), and at each satellite tick the satellite's
  :meth:`~satellite_sim.satellite_node.SatelliteNode.lockstep_advance` and ``lockstep_command`` (it waits for the
  base wrench): the same steps as the two processes make, so the same trajectories and messages, byte for byte.
  Only what the controller waits for lies between its command and the next joint state (and odometry); what only
  the record needs (``/sim/``, ``/clock``, the wrench applied) goes out after them, while the controller computes.
- Real time: the same steps, on one 1 kHz wall-clock grid (:class:`~satellite_sim.node_common.RealTimeSchedule`):
  the states of ``t`` go out when ``t`` is due, then the loop waits for their answers (the controller's commands
  stamped ``t``) until ``t + 1 ms`` is due, makes the step with what came (the newest command held: a miss when
  the answer did not come in time) and publishes the states of ``t + 1 ms`` at their time (a late one with its
  grid stamp, counted). So the controller has the whole period, not what the step leaves of it, and a run
  without misses is the lockstep run. The satellite integrates a tick's intervals as the arm hands it their
  samples; its odometry goes out before the joint state of the same stamp. One process wakes per step instead
  of two, and the satellite never has to predict a sample that is on its way.
- The contact node publishes its record of ``/contact/wrench`` on the arm's grid up to each ``/clock`` step, and
  the arm evaluates the same schedule at its plant time (``contact_source: auto``), in both modes.

With ``--controller`` the controller node is composed in too (the single-process layout, the runner's in
lockstep): the facility hands it the odometry and joint states as it publishes them, it hands its commands back as
it makes them (:meth:`~space_robot_control.controller_node.ControllerNode.compose`), and its publications of a step
go out once the facility's step is made; every topic is still published, and lockstep bags are the same.

The one-process-per-node layout stays available (``satellite_node``, ``arm_node``, ``contact_node``: the facility's
two computers coupled over the network) and gives the same lockstep bags (``test/test_facility_node.py``).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rclpy.node import Node

from satellite_sim.arm_node import EFFORT_CMD_TOPIC, HOUSEKEEPING_STEPS, ArmNode
from satellite_sim.contact_node import ContactNode
from satellite_sim.node_common import RealTimeSchedule, wait_for_graph
from satellite_sim.plant.messages import ArmToSatellite, SatelliteToArm
from satellite_sim.run.config import CONFIG_FILES, config_dir
from satellite_sim.satellite_node import WRENCH_CMD_TOPIC, SatelliteNode
from space_robot_control.controller_node import ControllerNode
from space_robot_control.ros.executor import LeanExecutor, context_ok, drain
from space_robot_control.ros.shutdown import run_node

NODES = ("satellite_node", "arm_node", "contact_node")
"""The facility's nodes, in the order they are built."""
CONTROLLER = "controller_node"
"""The node ``--controller`` composes in too (the single-process layout)."""


def _take_commands_in_process(node: Node, topic: str) -> None:
    """No DDS reader of ``topic`` for ``node``: the composed controller hands its commands over in process."""
    for sub in list(node.subscriptions):
        if sub.topic_name == topic:
            node.destroy_subscription(sub)


def _then(send: Callable[[bytes], None], to: Callable[[bytes], None]) -> Callable[[bytes], None]:
    """``send`` (a publication's CDR), then the same bytes to ``to`` (the composed controller)."""
    def send_and_hand_over(data: bytes) -> None:
        send(data)
        to(data)
    return send_and_hand_over


def _received_now() -> dict[str, int]:
    """The message info of a command handed over in process: received now (system clock, ns, as DDS stamps it)."""
    return {"received_timestamp": time.time_ns()}


class ComposedSatellite(SatelliteNode):
    """The satellite node in the facility process, with the steps the facility's real-time loop takes apart."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(composed=True, **kwargs)
        self._pending: SatelliteToArm | None = None

    def lockstep_command(self) -> SatelliteToArm | None:
        """Lockstep: the tick's command applied and handed to the arm; its record held for :meth:`publish_pending`."""
        self._pending = super().lockstep_command()
        return self._pending

    def publish_pending(self) -> None:
        """The last tick's record (sent after the arm's next joint state; at a stop, before the final report)."""
        m, self._pending = self._pending, None
        if m is not None:
            self._record_command(m)

    def begin_run(self, stamp_base_ns: int) -> None:
        """The run the arm's t = 0 has just started, its stamps counted from ``stamp_base_ns``."""
        self._started_run = self._run_id
        self.stamp_base_ns = stamp_base_ns
        if not self.lockstep:
            self.diag.set("stamp_base_ns", stamp_base_ns)

    def realtime_advance(self) -> None:
        """Real time: advance to the tick whose samples the arm has just handed in (published later)."""
        part = self.part
        assert part is not None
        need = (part.steps + 1) * self.dt_ns
        part.advance()
        self._sample_stamps = {s for s in self._sample_stamps if s > need}

    def publish_odometry(self, late: int = 0) -> None:
        """Real time: the tick's odometry, ``late`` whole arm periods after it was due.

        Published with its grid stamp even so, counted as ``late_ticks``.
        """
        if late >= 1:
            self.diag.count("late_ticks")
        self._publish_odom()

    def realtime_command(self, by: float) -> SatelliteToArm:
        """Real time: the newest wrench command, applied from this tick on; its message to the arm.

        The command is the answer to this tick's odometry if it came in time (else a miss); the message is handed
        to the arm now and published by :meth:`record_command` later.
        """
        m = self._command(self._newest_wrench(self.stamp_base_ns + self._t_ns(), by))
        assert m is not None  # (one run per facility process in real time)
        return m

    def record_command(self, m: SatelliteToArm) -> None:
        """Real time: publish what :meth:`realtime_command` made (off the loop's critical path)."""
        self._record_command(m)

    def take_wrench(self, data: bytes) -> None:
        """A base wrench command (CDR) of the controller in this process, as if it had come over DDS."""
        self._on_wrench(data, _received_now())


class ComposedArm(ArmNode):
    """The arm node in the facility process, with the steps the facility's real-time loop takes apart."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(composed=True, **kwargs)

    def realtime_hand_over(self, coupling: ArmToSatellite) -> None:
        """Real time: the step's coupling sample to the satellite now.

        It is published by :meth:`publish_records` once the joint state is out.
        """
        self._a2s_batch.append(coupling)
        if self.to_satellite is not None:
            self.to_satellite([coupling])

    def take_effort(self, data: bytes) -> None:
        """An effort command (CDR) of the controller in this process, as if it had come over DDS."""
        self._on_effort(data, _received_now())


class Facility:
    """The satellite, arm and contact nodes on one :class:`LeanExecutor`, driven by one loop (module docstring)."""

    def __init__(self, params_files: dict[str, list[Path]] | None = None, controller: bool = False,
                 **kwargs: Any) -> None:
        """The three nodes, wired together (and the controller node, with ``controller``).

        ``params_files``: node name -> its params files (default: the packaged ``config/<node>.yaml``);
        ``kwargs``: rclpy's Node options common to the nodes (e.g. ``context``). ``ValueError``: a refused
        parameter, or nodes that disagree on the mode.
        """
        files = {name: [config_dir() / CONFIG_FILES[name]] for name in (*NODES, CONTROLLER)}
        files.update({name: list(f) for name, f in (params_files or {}).items() if f})
        self.controller: ControllerNode | None = None
        self.flush: Callable[[], None] = lambda: None  # the composed controller's held publications
        self.executor = ex = LeanExecutor(context=kwargs.get("context"))
        self.nodes: list[Node] = []

        def options(name: str) -> dict[str, Any]:
            args = ["--ros-args"] + [a for f in files[name] for a in ("--params-file", str(f))]
            return {**kwargs, "cli_args": args}

        try:
            self.satellite = ComposedSatellite(executor=ex, **options("satellite_node"))
            self.nodes.append(self.satellite)
            self.arm = ComposedArm(executor=ex, **options("arm_node"))
            self.nodes.append(self.arm)
            self.contact = ContactNode(composed=True, **options("contact_node"))
            self.nodes.append(self.contact)
            ex.add_node(self.contact)
            if controller:
                self.controller = ControllerNode(composed=True, **options(CONTROLLER))
                self.nodes.append(self.controller)
                ex.add_node(self.controller)
            if self.arm.lockstep != self.satellite.lockstep:
                raise ValueError(f"arm_node mode {self.arm.params['mode']!r} and satellite_node mode "
                                 f"{self.satellite.params['mode']!r} differ: the facility runs in one mode")
            if self.controller is not None and (self.controller.mode == "lockstep") != self.arm.lockstep:
                raise ValueError(f"controller_node mode {self.controller.mode!r} and arm_node mode "
                                 f"{self.arm.params['mode']!r} differ: the process runs in one mode")
        except BaseException:
            self.close()
            raise
        arm, sat = self.arm, self.satellite
        arm.to_satellite = sat.receive_arm_samples
        sat.to_arm = arm.receive_satellite
        arm.sat_config = sat.config  # (also latched on /sim/satellite_config, for the record and any other reader)
        arm.progress = sat.progress = lambda: arm.received + sat.received  # what a wait of the executor took
        if self.controller is not None:  # its states and commands by function calls; their topics still published
            ctl = self.controller
            _take_commands_in_process(arm, EFFORT_CMD_TOPIC)
            _take_commands_in_process(sat, WRENCH_CMD_TOPIC)
            arm._send_js, sat._send_odom = _then(arm._send_js, ctl.take_joint_state), _then(sat._send_odom,
                                                                                          ctl.take_odometry)
            self.flush = ctl.compose(arm.take_effort, sat.take_wrench)
        self.step_guard = arm.step_guard  # a stop comes between steps (run_node)
        self.context = arm.context
        self.realtime = not arm.lockstep  # (run_node: no garbage collection in a real-time loop)

    def get_logger(self) -> Any:
        """The arm node's logger (the facility's messages)."""
        return self.arm.get_logger()

    def run(self) -> None:
        """Wait for the participants, then drive both parts until the context shuts down (called by run_node)."""
        arm, sat, contact = self.arm, self.satellite, self.contact
        checks = {**arm.participant_checks(), **sat.participant_checks()}
        checks.pop("satellite", None)  # here already
        if self.controller is not None:  # in process; its readers (the recorder) matched to its writers instead
            checks.pop("controller", None)
            n = arm.params["min_state_subscribers"]
            pubs = [p for p in self.controller.publishers
                    if p.topic_name.startswith("/controller/") or p.topic_name in (EFFORT_CMD_TOPIC, WRENCH_CMD_TOPIC)]
            if n > 0:  # (its first messages recorded: the latched target at t = 0 is replaced within steps)
                checks[f"{n} readers of the controller's topics"] = lambda: all(
                    p.get_subscription_count() >= n for p in pubs)
        wait_for_graph(arm, self.executor, checks, arm.params["startup_timeout"], arm.params["start_delay"])
        if not context_ok(self.context):
            return
        if not arm.lockstep:
            self._run_realtime()
            return
        arm.start()  # t = 0: the arm's first sample builds the satellite's part
        sat.begin_run(arm.stamp_base_ns)
        contact.start_at(arm.stamp_base_ns)
        contact.advance_to(0)
        ratio, clock_every = arm.ratio, arm.clock_every
        sat.lockstep_advance(advance=False)
        sat.lockstep_command()
        # the critical path of a step: the command in, the step, the joint state out (and at a tick the odometry);
        # what only the record needs goes out after that, while the controller computes
        while context_ok(self.context) and arm.lockstep_step(records=False):
            with arm.step_guard:
                sat.publish_pending()
                steps = arm.part.steps
                tick = steps % ratio == 0 and arm.satellite_present
                if tick:
                    sat.lockstep_advance()
                arm.publish_records()
                self.flush()  # (the composed controller's record of its answer, computed as the states went out)
                if steps % clock_every == 0:
                    contact.advance_to(arm._t_ns())
                if self.controller is not None and steps % HOUSEKEEPING_STEPS == 0:
                    # nothing else waits here: what else comes for the controller (its target poses, up to
                    # target_lead ahead; parameter changes), every ready callback
                    drain(self.executor)
            if tick:
                sat.lockstep_command()
            elif arm.satellite_present:  # the tick's intervals while the controller computes (the same to the bit)
                sat.part.integrate_received()

    def _run_realtime(self) -> None:
        """Real time: the lockstep step order, its waits bounded by the 1 ms grid (module docstring)."""
        arm, sat, contact, ex = self.arm, self.satellite, self.contact, self.executor
        # both parts built before the grid starts; step k is stamped base + k periods, due k periods after it
        arm.build_part()
        assert arm.part is not None
        sat.receive_arm_samples([arm.part.message()])  # the start signal: builds the satellite's part
        self.schedule = RealTimeSchedule(arm.dt_ns * 1e-9, arm.diag)
        sat.diag.lateness, sat.diag.work = self.schedule.lateness, self.schedule.work  # one loop: the arm's
        base = arm.get_clock().now().nanoseconds
        sat.begin_run(base)
        contact.start_at(base)
        sat.publish_odometry()  # t = 0: the odometry first, as at every tick
        arm.start(base, hand=False)
        contact.advance_to(0)
        assert sat.part is not None
        ratio, clock_every, dt_ns = arm.ratio, arm.clock_every, arm.dt_ns
        while context_ok(self.context):
            k = arm.part.steps
            base, t = arm.stamp_base_ns, k * dt_ns
            tick, after_tick = k % ratio == 0, (k + 1) % ratio == 0
            # the answers to the states of t, until step k + 1 is due (a controller not heard yet: no wait)
            answered = self.schedule.wait_for(ex, k + 1, lambda s=base + t, tick=tick: arm.effort_cmd.answered(s)
                                              and (not tick or sat.wrench_cmd.answered(s)))
            if not answered:  # what had come by the deadline counts, though the loop (late itself) takes it now
                drain(ex, arm.progress)
            # the critical path: what the states of t + dt need, nothing else (the controller waits for them)
            by = self.schedule.deadline(k + 1)
            s2a = sat.realtime_command(by) if tick else None  # the wrench from t on (a miss: the older one held)
            coupling = arm.realtime_compute(by)
            arm.realtime_hand_over(coupling)
            if after_tick:
                sat.realtime_advance()
            with arm.step_guard:
                self.flush()  # (the composed controller's record of its answer: off the critical path, here)
            late = self.schedule.wait(ex, k + 1, arm.progress, take=False)  # the states of t + dt at their time
            with arm.step_guard:
                if after_tick:
                    sat.publish_odometry(late)  # before the joint state that wakes the controller
                if late >= 1:
                    arm.diag.count("late_steps")
                arm.publish_joint_state()
                # then the record, and what the next steps need
                arm.publish_records()
                if s2a is not None:
                    sat.record_command(s2a)
            if not after_tick:  # the next tick's intervals as their samples come (the same result to the bit)
                sat.part.integrate_received()
            if (k + 1) % clock_every == 0:
                contact.advance_to(t + dt_ns)

    def close(self) -> None:
        """Destroy the nodes (run_node calls it last)."""
        for node in reversed(self.nodes):
            try:
                node.destroy_node()
            except Exception:  # noqa: BLE001 - best effort at shutdown
                pass
        self.nodes = []


def _parse(argv: list[str]) -> tuple[dict[str, list[Path]], list[str]]:
    """Split ``argv`` into the per-node params files and the rest (``--ros-args ...``, for rclpy)."""
    if "--ros-args" in argv:
        i = argv.index("--ros-args")
        own, ros = argv[:i], argv[i:]
    else:
        own, ros = argv, []
    parser = argparse.ArgumentParser(prog="facility_node", description="The satellite, arm and contact nodes in one "
                                     "process (ROS 2 composition): satellite_sim/facility_node.py.")
    for name in NODES:
        short = name.removesuffix("_node")
        parser.add_argument(f"--{short}", nargs="+", type=Path, default=[], metavar="FILE",
                            help=f"params files of {name}, in order (default: the packaged "
                                 f"config/{CONFIG_FILES[name]})")
    parser.add_argument("--controller", nargs="*", type=Path, default=None, metavar="FILE",
                        help=f"compose the controller node in too (the single-process layout), with these params "
                             f"files (default: the packaged config/{CONFIG_FILES[CONTROLLER]})")
    args = parser.parse_args(own)
    files = {name: getattr(args, name.removesuffix("_node")) for name in NODES}
    if args.controller is not None:
        files[CONTROLLER] = args.controller
    for name, paths in files.items():
        for f in paths:
            if not f.is_file():
                parser.error(f"{name} params file {f}: no such file")
    return files, ros


def main(args: list[str] | None = None) -> int:
    """Console-script entry point (the module docstring gives the command line)."""
    argv = list(sys.argv if args is None else args)
    files, ros = _parse(argv[1:])
    return run_node(lambda: Facility(files, controller=CONTROLLER in files), [argv[0], *ros], name="facility_node")


if __name__ == "__main__":
    raise SystemExit(main())
