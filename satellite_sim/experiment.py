"""The paper's experiments: run a scenario under a strategy, record a bag, summarise it.

Two ways to run the same scenario, writing the same bag layout (rosbag2 folder, MCAP, the topics of DESIGN.md):

* :func:`run_offline`: no ROS. The split plant (:class:`satellite_sim.plant.SplitPlant`, the objects the
  satellite and arm nodes run, or its C++ twin :class:`satellite_sim.native.NativeSplitPlant`, the same
  arithmetic to rounding), the base-state estimator and the controller core (the objects the controller
  node runs; the estimator, and the state with the law in one call, are C++ twins too where they can be had:
  :class:`satellite_sim.native.NativeBaseStateEstimator`, :class:`~satellite_sim.native.NativeControlStep`)
  stepped in one Python loop; the messages the nodes would publish are encoded with the nodes' own
  CDR packers (:mod:`space_robot_control.cdr`, so the bytes are those the nodes publish) and written by
  :class:`satellite_sim.bag.BagWriter`.
* the node suite over ROS (lockstep or real time): :mod:`satellite_sim.suite`.

:func:`summarize_bag` reads a bag back and computes, per contact, what the paper's Figs. 3-7 show: the contact
impulse, the CoM displacement it caused and where the CoM settled, the minimum manipulability, the end-effector
error after settling, the angular momentum left before the next contact and the base impulse spent.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from satellite_sim.bag import BagWriter, Finding, read_messages, read_tables
from satellite_sim.effects import FacilityEffects
from satellite_sim.native import (
    TICK_LAYOUT,
    LoopBlock,
    NativeBaseStateEstimator,
    NativeControlStep,
    NativeOfflineLoop,
    NativeSplitPlant,
    make_control_step,
    make_estimator,
    make_offline_loop,
    make_split_plant,
)
from satellite_sim.runs import SimRate, eta_text
from satellite_sim.scenario import Scenario
from satellite_sim.topics import CLOCK_PERIOD, TOPIC_TYPES, clock_steps
from space_robot_control.cdr import (
    JointStateCdr,
    StampedCdr,
    clock_rows,
    effort_command_cdr,
    float64_rows,
    odometry_cdr,
    serialize_clock,
    serialize_float64,
)
from space_robot_control.control import ControllerGains, WorkspaceFixationController
from space_robot_control.model import SpaceRobotModel

ARM_DT = 1e-3
SATELLITE_DT = 4e-3
NS = 1_000_000_000

RECORDED_TOPICS = [name for name in TOPIC_TYPES if name not in ("/diagnostics", "/controller/target_pose")]
"""What an offline run records: the topics of DESIGN.md but ``/diagnostics`` (no nodes run) and the target input."""

STRATEGIES = ("com_control", "momentum_dumping", "free_floating")


def _positive_float(text: str | None) -> float | None:
    """A recorded number (a bag's custom data) if it is a finite float > 0, else None (absent or unusable)."""
    try:
        value = float(text) if text is not None else math.nan
    except ValueError:
        return None
    return value if math.isfinite(value) and value > 0.0 else None


def _node_pattern(key: str) -> re.Pattern[str]:
    """A params-file section name as rcl matches it against a node's full name.

    ``/**`` matches any number of namespace tokens, ``*`` one token; a name without a leading ``/`` is relative to
    the root.
    """
    name = key if key.startswith("/") else "/" + key
    parts = []
    for token in name.strip("/").split("/"):
        parts.append("(/[^/]+)*" if token == "**" else "/" + ("[^/]+" if token == "*" else re.escape(token)))
    return re.compile("".join(parts) + "$")


class _QuotedStr(str):
    """A YAML scalar that was quoted in the file: rcl keeps it a string whatever it looks like."""


def _rcl_value(value: Any) -> Any:
    """A YAML scalar as rcl types it: PyYAML reads ``1e3`` as a string, rcl (``strtod``) as the double 1000.0.

    A quoted scalar (``'1e3'``) is a string for both.
    """
    if isinstance(value, _QuotedStr):
        return str(value)
    if isinstance(value, str):
        try:
            int(value)
        except ValueError:
            try:
                return float(value)
            except ValueError:
                return value
    return value


def _params_loader() -> type:
    """A ``yaml.SafeLoader`` that marks quoted scalars (:class:`_QuotedStr`), as rcl's parser sees their style."""
    import yaml

    class Loader(yaml.SafeLoader):
        pass

    def construct_str(loader: yaml.SafeLoader, node: yaml.ScalarNode) -> str:
        value = loader.construct_scalar(node)
        return _QuotedStr(value) if node.style in ("'", '"') else value

    Loader.add_constructor("tag:yaml.org,2002:str", construct_str)
    return Loader


def controller_parameters_from_file(path: str | os.PathLike[str], node: str = "/controller_node") -> dict[str, Any]:
    """The ``ros__parameters`` a ROS 2 params file gives ``node`` (its full name), as rcl reads the file.

    Every section whose name matches the node (``/**``, ``/**/controller_node``, ``controller_node``, ...) in file
    order, a later one overriding an earlier one. ``ValueError`` names the file and what is wrong with it
    (unreadable YAML, no parameters for the node).
    """
    import yaml

    text = Path(path).read_text(encoding="utf-8")
    try:
        data = yaml.load(text, Loader=_params_loader()) or {}  # a SafeLoader subclass
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: not YAML ({exc})") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a params file is a mapping of node names, got {type(data).__name__}")
    full = node if node.startswith("/") else "/" + node
    out: dict[str, Any] = {}
    found = False
    for key, section in data.items():
        if not isinstance(key, str) or not _node_pattern(key).match(full):
            continue
        params = section.get("ros__parameters") if isinstance(section, dict) else None
        if not isinstance(params, dict):
            raise ValueError(f"{path}: {key}: expected a 'ros__parameters' mapping")
        out.update({k: _rcl_value(v) for k, v in params.items()})
        found = True
    if not found:
        raise ValueError(f"{path}: no parameters for {full} (no section such as '/**' or '{full.lstrip('/')}')")
    return out


def controller_gains_from_parameters(params: dict[str, Any], source: str = "parameters") -> ControllerGains:
    """The :class:`ControllerGains` among a controller node's parameters (the rest is ignored).

    Checked as the node checks them: a gain must be a float (a YAML ``700`` is an integer, which the node's double
    parameter refuses), finite and in range. ``ValueError`` names ``source`` and the gain.
    """
    names = {f.name for f in dataclasses.fields(ControllerGains)}
    values: dict[str, float] = {}
    for name in sorted(names & params.keys()):
        value = params[name]
        if not isinstance(value, float):
            hint = f" (write {value}.0)" if isinstance(value, int) and not isinstance(value, bool) else ""
            raise ValueError(f"{source}: {name} must be a float, got {type(value).__name__} {value!r}{hint}")
        values[name] = value
    gains = ControllerGains(**values)
    try:
        gains.validate()
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from exc
    return gains


def configured_controller_gains(overrides: dict[str, Any] | None = None) -> ControllerGains:
    """The gains the node suite's controller runs with: the packaged ``config/controller.yaml``'s.

    ``overrides``: a run's own parameters, on top. The CLI's offline runs use them too, so a change to that file
    changes both modes alike.
    """
    from satellite_sim.suite import CONFIG_FILES, config_dir

    path = config_dir() / CONFIG_FILES["controller_node"]
    return controller_gains_from_parameters({**controller_parameters_from_file(path), **(overrides or {})},
                                            str(path))


def configured_clock_period() -> float:
    """The ``clock_period`` the node suite's arm node runs with: the packaged ``config/arm.yaml``'s (s)."""
    from satellite_sim.suite import CONFIG_FILES, config_dir

    path = config_dir() / CONFIG_FILES["arm_node"]
    value = controller_parameters_from_file(path, node="/arm_node").get("clock_period", CLOCK_PERIOD)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{path}: clock_period must be a number of seconds, got {value!r}")
    clock_steps(float(value), ARM_DT)
    return float(value)


def run_custom_data(scenario: Scenario, strategy: str, mode: str, gains: ControllerGains) -> dict[str, str]:
    """The rosbag2 ``custom_data`` a run of this project writes into its bag: what produced it.

    So the bag alone says it (``space-robot info`` shows it; :func:`summarize_bag` takes ``d_c`` from it). Keys:
    ``run.mode``, ``run.strategy``, ``run.scenario`` (the file), ``run.effects``, and ``controller.<gain>`` for
    every gain (the repr of the float, so it reads back exactly).
    """
    out = {"run.mode": mode, "run.strategy": strategy, "run.scenario": scenario.source or "",
           "run.effects": scenario.effects_name}
    out.update({f"controller.{k}": repr(float(v)) for k, v in dataclasses.asdict(gains).items()})
    return out


def effects_from_scenario(scenario: Scenario) -> FacilityEffects:
    """The plant's facility effects of a scenario (``ideal``, ``facility`` or a mapping; see its schema)."""
    return scenario.effects


def initial_configuration(robot: SpaceRobotModel, scenario: Scenario) -> np.ndarray:
    """Base at the world origin, identity attitude; joints from the scenario or the home pose."""
    from satellite_sim.cli import HOME_JOINTS

    joints = scenario.initial_joint_positions or HOME_JOINTS
    return robot.configuration(np.array(joints, dtype=float))


ProgressSink = Callable[[float], None]
"""Where a run reports its simulated time (s) instead of drawing a bar (see :class:`Progress`)."""


class Progress:
    """A one-line progress bar on stderr (silent when ``enabled`` is False).

    With ``sink`` the bar is not drawn: ``sink(t)`` is called instead, at most 5 times per wall second and once
    at the end (a parallel run reports its simulated time to the parent process that draws them all).
    """

    def __init__(self, label: str, total: float, enabled: bool = True, sink: ProgressSink | None = None) -> None:
        """``total``: simulated seconds of the run."""
        self.label, self.total, self.enabled, self.sink = label, total, enabled, sink
        self.start = time.perf_counter()
        self._rate = SimRate()
        self._last = -1.0
        self._decile = -1

    def update(self, t: float, force: bool = False) -> None:
        """Redraw at most 5 times per wall second on a terminal; elsewhere (a log) a line every 10 %."""
        if self.sink is not None:
            now = time.perf_counter()
            if force or now - self._last >= 0.2:
                self._last = now
                self.sink(t)
            return
        if not self.enabled:
            return
        now = time.perf_counter()
        tty = sys.stderr.isatty()
        if tty and not force and now - self._last < 0.2:
            return
        if not tty:
            decile = int(10 * t / self.total) if self.total > 0 else 10
            if not force and decile == self._decile:
                return
            self._decile = decile
        self._last = now
        frac = min(max(t / self.total, 0.0), 1.0) if self.total > 0 else 1.0
        rate = self._rate(t, now)
        end = "" if tty else "\n"
        head = "\r" if tty else ""
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        sys.stderr.write(f"{head}{self.label:>18s} [{bar}] {100 * frac:5.1f}%  t={t:7.2f} s  "
                         f"{rate:5.2f}x real time{eta_text(t, self.total, rate)}{end}")
        sys.stderr.flush()

    def done(self) -> None:
        """Finish the line."""
        if self.sink is not None:
            return
        if self.enabled:
            self.update(self.total, force=True)
            if sys.stderr.isatty():
                sys.stderr.write("\n")


def make_progress(label: str, total: float, progress: bool | ProgressSink) -> Progress:
    """A :class:`Progress` drawn (``True``), silent (``False``) or reporting to a sink (a callable)."""
    if callable(progress):
        return Progress(label, total, enabled=False, sink=progress)
    return Progress(label, total, enabled=bool(progress))


def _stamp(t_ns: int) -> tuple[int, int]:
    return t_ns // NS, t_ns % NS


def run_offline(scenario: Scenario, strategy: str, bag_dir: str | os.PathLike[str],
                robot: SpaceRobotModel | None = None, gains: ControllerGains | None = None,
                progress: bool | ProgressSink = False, stop: Callable[[], bool] | None = None,
                plant_backend: str = "auto", control_backend: str = "auto", loop_backend: str = "auto",
                clock_period: float = CLOCK_PERIOD) -> Path:
    """Run ``scenario`` under ``strategy`` without ROS and record the bag into ``bag_dir``; return its path.

    The same objects as the node suite, in the same order per 1 ms step: the arm's joint state stamped t (and
    the satellite's odometry at the 4 ms ticks) feed the estimator, the controller answers with joint torques
    (and at the ticks the base wrench, held by the satellite over its step), the contact wrench of the scenario
    acts on the end effector over ``[t, t + 1 ms)``. ``stop()`` is polled every simulated 10 ms (every block of
    the native loop, at most 256 ms): when it returns True the run ends early and the bag is still finalised
    (Ctrl-C does the same). ``progress``: draw a bar, or a :data:`ProgressSink` to report the simulated time to.
    ``plant_backend``: the split plant's (:func:`satellite_sim.native.make_split_plant`: ``"auto"`` is the native
    one where it can be had, else the Python one; the two agree to rounding, ``test/test_native_plant.py``); the
    bag's ``run.plant`` says which ran. ``control_backend``: the controller's
    (:func:`satellite_sim.native.make_estimator` and :func:`~satellite_sim.native.make_control_step`: the
    base-state estimator, and ``robot.state`` of its estimate with ``controller.compute`` in one call, in C++ where
    they can be had, else in Python; they agree to rounding, ``test/test_native_estimator.py``,
    ``test/test_native_control.py``); the bag's ``run.estimator`` and ``run.control`` say which ran.
    ``loop_backend``: the loop's (:func:`satellite_sim.native.make_offline_loop`: ``"auto"`` takes the steps in
    blocks in C++ where the plant, estimator and control step are all native, and packs and writes each block's
    messages at once; ``"python"`` one step at a time; the bags hold the same messages, byte for byte,
    ``test/test_native_loop.py``); the bag's ``run.loop`` says which ran. ``clock_period``: ``/clock`` is written
    every this many simulated seconds, as the arm node publishes it (its parameter of that name; the CLI passes
    ``config/arm.yaml``'s, :func:`configured_clock_period`).
    """
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown strategy {strategy!r}; expected one of {STRATEGIES}")
    robot = robot or SpaceRobotModel.default()
    q0 = initial_configuration(robot, scenario)
    plant = make_split_plant(robot, q0, np.zeros(robot.nv), effects=effects_from_scenario(scenario), arm_dt=ARM_DT,
                             satellite_dt=SATELLITE_DT, backend=plant_backend)
    controller = WorkspaceFixationController(robot, gains=gains, strategy=strategy)
    estimator = make_estimator(robot, backend=control_backend)
    control_step = make_control_step(robot, controller, backend=control_backend)
    loop = make_offline_loop(plant, estimator, control_step, backend=loop_backend)
    names = robot.joint_names
    # the nodes' own packers: the bag holds the bytes the nodes publish (zeroed CDR padding; rclpy's
    # serialize_message leaves the padding uninitialised, and the bag would differ from run to run)
    packers = _OfflinePackers(names, *plant.effects.odometry_covariances())  # (covariances as the satellite node's)
    clock_every = packers.clock_every = clock_steps(clock_period, ARM_DT)
    js_cdr, odom_cdr, effort_cdr, wrench_cdr = packers.js, packers.odom, packers.effort, packers.wrench
    contact_cdr, vec3_cdr, pose_cdr = packers.contact, packers.vec3, packers.pose
    pose_cov, twist_cov = packers.pose_cov, packers.twist_cov
    n_steps = round(scenario.duration / ARM_DT)
    ratio = round(SATELLITE_DT / ARM_DT)
    bar = make_progress(strategy, scenario.duration, progress)
    path = Path(bag_dir)
    custom = run_custom_data(scenario, strategy, "offline", controller.gains)
    custom["run.plant"] = "native" if isinstance(plant, NativeSplitPlant) else "python"
    custom["run.control"] = "native" if isinstance(control_step, NativeControlStep) else "python"
    custom["run.estimator"] = "native" if isinstance(estimator, NativeBaseStateEstimator) else "python"
    custom["run.loop"] = "native" if loop is not None else "python"
    writer = BagWriter(path, custom_data=custom)
    for name in RECORDED_TOPICS:
        writer.add_topic(name, TOPIC_TYPES[name])
    write = writer.write
    base_wrench = np.zeros(6)
    wrenches = [c.wrench for c in scenario.contacts]
    nonzero = [bool(w.any()) for w in wrenches]
    no_contact = np.zeros(6)
    contact_table = np.vstack([*wrenches, no_contact])  # row -1: no contact
    contact_nonzero = np.array([*nonzero, False])
    in_contact = False
    target_written = False
    k = 0
    try:
        while k <= n_steps:
            if loop is not None and 0 < k < n_steps and loop.ready():
                # a block of steps in C++, then its messages packed and written at once
                steps = np.arange(k, min(k + loop.block, n_steps), dtype=np.int64)
                active = _active_contacts(scenario, steps * ARM_DT)
                held = np.array(base_wrench, dtype=np.float64)
                block = loop.run(k, contact_table[active], held)
                if block.steps:
                    base_wrench = held
                    in_contact = _record_block(writer, packers, loop, block, robot.mass, contact_table,
                                               contact_nonzero, active[: block.steps], in_contact)
                    k += block.steps
                    bar.update((k - 1) * ARM_DT)
                    if stop is not None and stop():
                        break
                    continue
                # (none taken: the step below raises the estimator's error for its sample)
            t_ns = k * 1_000_000
            t = k * ARM_DT
            sec, nsec = _stamp(t_ns)
            tick = k % ratio == 0
            if k % clock_every == 0:
                write("/clock", serialize_clock(t_ns), t_ns)
            js = plant.joint_state
            write("/arm/joint_states", js_cdr.pack(t_ns, js.position, js.velocity, js.effort), t_ns)
            estimator.add_joints(t, js.position, js.velocity)
            if tick:
                od = plant.odometry
                write("/satellite/odom", odom_cdr.pack_array(
                    sec, nsec, np.concatenate((od.position, od.quaternion, pose_cov, od.twist, twist_cov))), t_ns)
                estimator.add_base(t, od.position, od.quaternion, od.twist)
            q, v = estimator.estimate()
            # between the satellite's steps it holds the last base wrench: the joint torques compensate that one
            out, state = control_step(q, v, None if tick else base_wrench)
            write("/arm/effort_cmd", effort_cdr.pack_array(sec, nsec, out.tau), t_ns)
            if tick:
                base_wrench = out.base_wrench
                estimator.add_wrench(t, base_wrench[:3], base_wrench[3:])
                write("/satellite/wrench_cmd", wrench_cdr.pack_array(sec, nsec, base_wrench), t_ns)
            if not target_written:
                tp, tq = controller.target
                write("/controller/target", pose_cdr.pack_array(sec, nsec, np.concatenate((tp, tq))), t_ns)
                target_written = True
            h = state.momentum
            write("/controller/com", vec3_cdr.pack_array(sec, nsec, state.com_position), t_ns)
            write("/controller/com_velocity", vec3_cdr.pack_array(sec, nsec, state.com_velocity), t_ns)
            write("/controller/linear_momentum", vec3_cdr.pack_array(sec, nsec, h[:3]), t_ns)
            write("/controller/angular_momentum", vec3_cdr.pack_array(sec, nsec, h[3:]), t_ns)
            write("/controller/ee_pose", pose_cdr.pack_array(
                sec, nsec, np.concatenate((state.ee_position, state.ee_quaternion))), t_ns)
            write("/controller/manipulability", serialize_float64(float(state.manipulability)), t_ns)
            i = scenario.active_contact(t)  # (scenario.contact_wrench_at, with each wrench made once)
            contact = no_contact if i is None else wrenches[i]
            active_now = i is not None and nonzero[i]
            if active_now or in_contact:  # while a contact lasts, and one zero wrench when it ends
                write("/contact/wrench", contact_cdr.pack_array(sec, nsec, contact), t_ns)
            in_contact = active_now
            if k < n_steps:
                plant.step(out.tau, base_wrench, contact)
            elif tick:  # the plant ends here; the satellite still takes the last tick's command, as the node does
                plant.command_base(base_wrench)
            if tick:  # the wrench the satellite applies over [t, t + 4 ms): after its delay and saturation
                write("/satellite/wrench_applied", wrench_cdr.pack_array(sec, nsec, plant.base_wrench), t_ns)
            if k == n_steps:
                break
            if k % 10 == 0:
                bar.update(t)
                if stop is not None and stop():
                    break
            k += 1
    finally:
        writer.close()
        bar.done()
    return path


class _OfflinePackers:
    """The CDR packers of the offline loop's topics (the nodes' own), and the odometry's constant covariances."""

    def __init__(self, joint_names: list[str], pose_cov: np.ndarray, twist_cov: np.ndarray) -> None:
        self.js = JointStateCdr("", joint_names)
        self.odom = odometry_cdr("world", "base_link")
        self.effort = effort_command_cdr(joint_names)
        self.wrench = StampedCdr("base_link", 6)
        self.contact = StampedCdr("world", 6)
        self.vec3 = StampedCdr("world", 3)  # PointStamped and Vector3Stamped: the same layout
        self.pose = StampedCdr("world", 7)
        self.pose_cov = np.asarray(pose_cov, dtype=float)
        self.twist_cov = np.asarray(twist_cov, dtype=float)
        self.clock_every = 1  # /clock at the steps that are a multiple of this


def _active_contacts(scenario: Scenario, t: np.ndarray) -> np.ndarray:
    """:meth:`Scenario.active_contact` at each of the times ``t`` (s), with -1 for none."""
    out = np.full(t.size, -1, dtype=np.int64)
    for i in range(len(scenario.contacts) - 1, -1, -1):  # the first active one wins, as there
        c = scenario.contacts[i]
        out[(c.start <= t) & (t < c.end)] = i
    return out


def _record_block(writer: BagWriter, packers: _OfflinePackers, loop: NativeOfflineLoop, block: LoopBlock, mass: float,
                  contact_table: np.ndarray, contact_nonzero: np.ndarray, active: np.ndarray,
                  in_contact: bool) -> bool:
    """Write the messages of ``block``: those the step-by-step loop writes for its steps, in its order.

    ``active``: the contact index of each step (-1: none); ``in_contact``: whether the step before was in contact.
    Returns whether the block's last step was.
    """
    stamps = np.arange(block.k0, block.k0 + block.steps, dtype=np.int64) * 1_000_000
    lay, rows, ticks = loop.layout, block.rows, block.ticks
    tick_stamps = block.tick_steps * 1_000_000
    h = rows[:, lay["h"]]
    m_ticks = ticks.shape[0]
    odom = np.hstack((ticks[:, TICK_LAYOUT["odom"]][:, :7], np.tile(packers.pose_cov, (m_ticks, 1)),
                      ticks[:, TICK_LAYOUT["odom"]][:, 7:], np.tile(packers.twist_cov, (m_ticks, 1))))
    on = contact_nonzero[active]
    was = np.concatenate(([in_contact], on[:-1]))
    sent = on | was  # while a contact lasts, and one zero wrench when it ends
    vec3 = packers.vec3
    clock = stamps % (packers.clock_every * 1_000_000) == 0
    writer.write_batch([
        ("/clock", clock_rows(stamps[clock]), stamps[clock]),
        ("/arm/joint_states", packers.js.pack_rows(stamps, rows[:, lay["q"]], rows[:, lay["qd"]],
                                                   rows[:, lay["effort"]]), stamps),
        ("/satellite/odom", packers.odom.pack_rows(tick_stamps, odom), tick_stamps),
        ("/arm/effort_cmd", packers.effort.pack_rows(stamps, rows[:, lay["tau"]]), stamps),
        ("/satellite/wrench_cmd", packers.wrench.pack_rows(tick_stamps, ticks[:, TICK_LAYOUT["wrench_cmd"]]),
         tick_stamps),
        ("/controller/com", vec3.pack_rows(stamps, rows[:, lay["com"]]), stamps),
        ("/controller/com_velocity", vec3.pack_rows(stamps, h[:, :3] / mass), stamps),
        ("/controller/linear_momentum", vec3.pack_rows(stamps, h[:, :3]), stamps),
        ("/controller/angular_momentum", vec3.pack_rows(stamps, h[:, 3:]), stamps),
        ("/controller/ee_pose", packers.pose.pack_rows(stamps, np.hstack((rows[:, lay["ee_p"]],
                                                                          rows[:, lay["ee_quat"]]))), stamps),
        ("/controller/manipulability", float64_rows(rows[:, lay["manip"].start]), stamps),
        ("/contact/wrench", packers.contact.pack_rows(stamps[sent], contact_table[active[sent]]), stamps[sent]),
        ("/satellite/wrench_applied", packers.wrench.pack_rows(tick_stamps, ticks[:, TICK_LAYOUT["wrench_applied"]]),
         tick_stamps),
    ])
    return bool(on[-1])


# ---------------------------------------------------------------------------------------------------------- summary
SUMMARY_TOPICS = ["/controller/com", "/controller/angular_momentum", "/controller/linear_momentum",
                  "/controller/manipulability", "/controller/ee_pose", "/controller/target", "/contact/wrench"]
"""What the summary reads, besides the base wrench of :func:`_summary_wrench_topic`."""


def _summary_wrench_topic(info: dict[str, Any]) -> str:
    """The base wrench topic the summary integrates, given a bag's :func:`~satellite_sim.bag.bag_info`.

    The wrench the satellite applied (after its delay and saturation), else (a bag without it: of another
    recorder, or older) the command.
    """
    applied = "/satellite/wrench_applied"
    return applied if info["topics"].get(applied, {}).get("count", 0) > 0 else "/satellite/wrench_cmd"


def _window(t: np.ndarray, a: float, b: float) -> np.ndarray:
    return (t >= a - 1e-9) & (t < b - 1e-9)


def summarize_bag(bag: str | os.PathLike[str], scenario: Scenario, settle_s: float = 1.0) -> dict[str, Any]:
    """Per-contact figures of merit of one run, from its bag (see the module docstring).

    Contact ``i`` spans ``[start_i, end_i)``; its *window* runs from ``start_i`` to the next contact's start (or
    the end of the scenario's ``duration``: what a bag holds after it is not read). "Before" is the last sample
    before ``start_i``; "settled" is the last sample of the window; the end-effector error and the angular
    momentum are taken there too. Base impulses integrate the recorded ``/satellite/wrench_applied`` (the wrench the
    satellite applied; ``/satellite/wrench_cmd``, the command, in a bag without it: ``base_wrench_from``) (zero-order
    hold) over the window. ``settle_s``: the first this-many seconds of the run are skipped for nothing; the
    value is recorded for the reader.
    """
    from satellite_sim.bag import bag_info
    from satellite_sim.figures import Series, read_series

    # the controller's d_c (the momentum-dumping displacement J / d_c): the bag's own record of the gains it ran
    # with, else (a bag of another recorder) the default
    info = bag_info(bag)
    recorded_d_c = _positive_float(info["custom_data"].get("controller.d_c"))
    d_c = recorded_d_c if recorded_d_c is not None else ControllerGains().d_c
    wrench_topic = _summary_wrench_topic(info)  # one of the two, read once
    run = read_series(bag, [*SUMMARY_TOPICS, wrench_topic])
    man_series, com_series = run["/controller/manipulability"], run["/controller/com"]
    if len(man_series.t) == len(com_series.t):
        # std_msgs/Float64 has no stamp: its log time is the recorder's time of receipt, which may trail its step
        # by one, differently from run to run. The controller publishes one with each /controller/com, in step
        # order, so the i-th belongs to the step of the i-th (the recorder loses nothing, DDS keeps the order).
        run["/controller/manipulability"] = Series(com_series.t, man_series.y)
    # the run's t = 0: the arm's first joint state (0 in lockstep and offline; in real time the arm's start,
    # after the controller's first messages), else the earliest stamp of any topic
    loops = _loop_stamps(bag)
    starts = [series.t[0] for series in run.values() if len(series.t)]
    if loops["/arm/joint_states"]:
        starts = [min(loops["/arm/joint_states"]) * 1e-9]
    if starts:
        # the scenario's duration only: the suite stops its clock master a few steps after it, a number that
        # varies from run to run, and the last contact's window must not depend on it
        t_last = min(starts) + scenario.duration + 1e-9
        keep = {name: series.t <= t_last for name, series in run.items()}
        run = {name: Series(series.t[keep[name]], series.y[keep[name]]) for name, series in run.items()}
    com_t, com = run["/controller/com"].t, run["/controller/com"].y
    hr_t, hr = run["/controller/angular_momentum"].t, run["/controller/angular_momentum"].y
    man_t, man = run["/controller/manipulability"].t, run["/controller/manipulability"].y[:, 0]
    ee_t, ee = run["/controller/ee_pose"].t, run["/controller/ee_pose"].y[:, :3]
    target = run["/controller/target"].y[-1, :3] if len(run["/controller/target"].t) else ee[0]
    w_t, w = run[wrench_topic].t, run[wrench_topic].y
    if len(com_t) == 0:
        raise ValueError(f"{bag}: no /controller/com messages: not a run of this project's controller?")
    t0 = min(starts)
    ends = [c.start for c in scenario.contacts[1:]] + [com_t[-1] - t0 + 1e-3]

    def base_impulse(a: float, b: float) -> tuple[float, float]:
        if len(w_t) < 2:
            return 0.0, 0.0
        tt = w_t - t0
        dt = np.diff(np.append(tt, tt[-1] + (tt[-1] - tt[-2])))
        sel = _window(tt, a, b)
        return (float(np.sum(np.linalg.norm(w[sel, :3], axis=1) * dt[sel])),
                float(np.sum(np.linalg.norm(w[sel, 3:], axis=1) * dt[sel])))

    def last_before(t: np.ndarray, y: np.ndarray, when: float) -> np.ndarray:
        i = max(int(np.searchsorted(t - t0, when - 1e-9)) - 1, 0)
        return y[i]

    contacts = []
    for i, c in enumerate(scenario.contacts):
        a, b = c.start, ends[i]
        before = last_before(com_t, com, a)
        settled = last_before(com_t, com, b)
        sel = _window(com_t - t0, a, b)
        peak = float(np.max(np.linalg.norm(com[sel] - before, axis=1))) if np.any(sel) else 0.0
        msel = _window(man_t - t0, a, b)
        fb, tb = base_impulse(a, b)
        contacts.append({
            "index": i,
            "start_s": c.start,
            "duration_s": c.duration,
            "impulse_Ns": [float(x) for x in c.impulse],
            "impulse_norm_Ns": float(np.linalg.norm(c.impulse)),
            "com_before_m": before.tolist(),
            "com_settled_m": settled.tolist(),
            "com_displacement_m": float(np.linalg.norm(settled - before)),
            "com_peak_excursion_m": peak,
            "com_offset_from_start_m": float(np.linalg.norm(settled - com[0])),
            "expected_momentum_dumping_displacement_m": float(np.linalg.norm(c.impulse)) / d_c if d_c > 0.0
            else math.nan,
            "min_manipulability": float(np.min(man[msel])) if np.any(msel) else float("nan"),
            "ee_error_settled_m": float(np.linalg.norm(last_before(ee_t, ee, b) - target)),
            "angular_momentum_left_Nms": float(np.linalg.norm(last_before(hr_t, hr, b))),
            "base_force_impulse_Ns": fb,
            "base_torque_impulse_Nms": tb,
        })
    first = scenario.contacts[0].start if scenario.contacts else com_t[-1] - t0
    fb0, tb0 = base_impulse(0.0, first)
    return {
        "loop_coverage": loop_coverage(loops, t0, t0 + scenario.duration),
        "node_health": node_health(bag),
        "bag": str(bag),
        "d_c_Ns_per_m": d_c,
        "d_c_from": "bag" if recorded_d_c is not None else "default",
        "duration_s": float(com_t[-1] - t0),
        "manipulability_start": float(man[0]) if len(man) else float("nan"),
        "manipulability_min": float(np.min(man)) if len(man) else float("nan"),
        "manipulability_end": float(man[-1]) if len(man) else float("nan"),
        "com_final_offset_m": float(np.linalg.norm(com[-1] - com[0])),
        "ee_error_final_m": float(np.linalg.norm(ee[-1] - target)),
        "base_force_impulse_before_first_contact_Ns": fb0,
        "base_torque_impulse_before_first_contact_Nms": tb0,
        "base_wrench_from": wrench_topic,
        "base_force_impulse_total_Ns": base_impulse(0.0, math.inf)[0],
        "base_torque_impulse_total_Nms": base_impulse(0.0, math.inf)[1],
        "contacts": contacts,
    }


#: The facility's loops whose every step the recorded run should hold: topic -> period (ns).
LOOP_PERIODS_NS = {"/arm/joint_states": round(ARM_DT * 1e9), "/satellite/odom": round(SATELLITE_DT * 1e9)}
COVERAGE_WARNING = 0.99
"""A run whose loops hold fewer of their steps than this (a real-time run that missed its deadlines) is flagged."""


def _loop_stamps(bag: str | os.PathLike[str]) -> dict[str, list[int]]:
    """The message times (ns) of the topics of :data:`LOOP_PERIODS_NS` in ``bag`` (header stamps)."""
    tables = read_tables(bag, list(LOOP_PERIODS_NS), data=False)
    stamps: dict[str, list[int]] = {name: t.log_times.tolist() for name, t in tables.items() if t is not None}
    rest = [name for name in LOOP_PERIODS_NS if name not in stamps]
    for name in rest:
        stamps[name] = []
    if rest:  # (a bag read_tables cannot read: message by message)
        for topic, _, t_ns, _ in read_messages(bag, topics=rest, raw=True, log_time_order=False):
            stamps[topic].append(t_ns)
    return stamps


def loop_coverage(stamps: dict[str, list[int]], t_start: float, t_end: float) -> dict[str, dict[str, float]]:
    """How many steps of the arm's and the satellite's loops the bag holds while they ran.

    ``stamps``: the message times (ns) of each topic of :data:`LOOP_PERIODS_NS`. Per topic: ``count`` (distinct
    stamps), ``expected`` (the most steps of its period that fit between the first and the last stamp of either
    loop, within ``[t_start, t_end]``, s, message time) and ``fraction``. Lockstep and offline runs hold every
    step (1.0); a real-time run misses the steps its node was late for (the node counts them and publishes
    nothing for them), so a fraction below 1 means the figures of merit come from a degraded run. A run stopped
    early is not short: the window ends with it.
    """
    lo, hi = round(t_start * 1e9), round(t_end * 1e9)
    stamps = {name: [t for t in stamps.get(name, []) if lo <= t <= hi] for name in LOOP_PERIODS_NS}
    seen = [t for ts in stamps.values() for t in (min(ts), max(ts)) if ts]
    out = {}
    for name, period in LOOP_PERIODS_NS.items():
        n = len(set(stamps[name]))
        expected = (max(seen) - min(seen)) // period + 1 if seen else 0  # grid points of the period that fit
        out[name] = {"count": n, "expected": expected, "fraction": n / expected if expected else 0.0}
    return out


#: Counters of each node that a run following its protocol leaves at zero (besides every ``dropped_*``: malformed
#: input dropped): a lockstep wait that timed out, a step answered with zero commands, a message out of order.
#: In real time the deadline counters (``misses``, ``overruns``) grow on a machine too slow for the suite. Not
#: faults: the satellite's ``overruns`` (its schedule following an arm that is behind, or stopped: the arm counts
#: its own) and, in real time, the controller's zero commands of a stale-input episode still going on at the stop.
FAULT_COUNTERS: dict[str, tuple[str, ...]] = {
    "arm_node": ("misses", "coupling_misses", "command_timeouts", "overruns", "stale_satellite_messages"),
    "satellite_node": ("misses", "interpolated_samples", "command_timeouts", "restarts"),
    "controller_node": ("watchdog_zero_commands", "watchdog_zero_wrenches", "abandoned_steps", "unmatched_odom",
                        "compute_errors", "late_wrench_records", "time_resets", "deadline_misses"),
    "contact_node": (),
    # the recorder writes its own final counts into the bag: samples it could not write, and sequence gaps
    # (samples of a single-publisher topic that DDS never delivered to it)
    "recorder_node": ("lost", "sequence_gaps"),
}


def node_health(bag: str | os.PathLike[str]) -> dict[str, dict[str, Any]]:
    """The fault counters of each node of a run over ROS, from the last ``/diagnostics`` status it recorded.

    Per node of :data:`FAULT_COUNTERS` that published: ``final`` (the status is the one the node publishes when
    told to stop, with its totals; otherwise its last 1 Hz report, which misses up to its last second) and
    ``faults`` (the counters of :data:`FAULT_COUNTERS` and ``dropped_*`` that are not zero). Empty for a bag
    without ``/diagnostics`` (an offline run: no nodes).
    """
    return {name: health for name, (_, health) in _node_health_at(bag).items()}


def _node_health_at(bag: str | os.PathLike[str]) -> dict[str, tuple[int, dict[str, Any]]]:
    """:func:`node_health` with the log time (ns) of the status each node's entry comes from."""
    last: dict[str, tuple[int, dict[str, str]]] = {}
    for _, _, t_ns, msg in read_messages(bag, topics=["/diagnostics"]):
        for st in msg.status:
            name = st.name.rsplit("/", 1)[-1]
            if name in FAULT_COUNTERS:
                last[name] = (t_ns, {kv.key: kv.value for kv in st.values})
    out: dict[str, tuple[int, dict[str, Any]]] = {}
    for name, (t_ns, values) in last.items():
        faults = {}
        for key, value in values.items():
            if key in FAULT_COUNTERS[name] or key.startswith("dropped_"):
                try:
                    n = int(value)
                except ValueError:
                    continue
                if n:
                    faults[key] = n
        out[name] = (t_ns, {"final": values.get("final") == "true", "faults": faults})
    return out


def _faults_text(faults: dict[str, int]) -> str:
    """``key=value, ...`` of a node's faults, sorted by key."""
    return ", ".join(f"{k}={v}" for k, v in sorted(faults.items()))


def fault_findings(bag: str | os.PathLike[str]) -> list[Finding]:
    """``fault`` findings for ``space-robot info --check``: one per node whose last status counts faults."""
    return [Finding("/diagnostics", "fault", t_ns, t_ns,
                    f"{name} counted {_faults_text(h['faults'])}"
                    + ("" if h["final"] else " (not its final status: the counts may be short)"))
            for name, (t_ns, h) in sorted(_node_health_at(bag).items()) if h["faults"]]


def format_summary(summaries: dict[str, dict[str, Any]]) -> str:
    """A table per strategy: one line per contact, after the run's warnings.

    A warning if the run missed steps of its loops, one if its nodes counted faults (``node_health``), and a note
    naming the nodes whose final status is missing.
    """
    lines = []
    for strategy, s in summaries.items():
        cov = s.get("loop_coverage", {})
        short = {name: c for name, c in cov.items() if c["fraction"] < COVERAGE_WARNING}
        if short:
            held = ", ".join(f"{name} {100 * c['fraction']:.1f} % ({c['count']} of {c['expected']})"
                             for name, c in short.items())
            lines.append(f"WARNING: {strategy}: the bag holds only {held} of the loops' steps: the nodes missed "
                         "their deadlines (a real-time run on a machine too slow for the suite?), so the figures "
                         "below are of a degraded run")
        health = s.get("node_health", {})
        faults = "; ".join(f"{name} {_faults_text(h['faults'])}" for name, h in sorted(health.items()) if h["faults"])
        if faults:
            lines.append(f"WARNING: {strategy}: the nodes counted faults ({faults}; their logs say when): the "
                         "figures below are of a run that did not follow its protocol throughout")
        partial = [name for name, h in sorted(health.items()) if not h["final"]]
        if partial:
            lines.append(f"note: {strategy}: no final /diagnostics of {', '.join(partial)} in the bag (stopped "
                         "abruptly?): their counts above end at their last 1 Hz report")
        lines.append(f"== {strategy}: manipulability start {s['manipulability_start']:.4f}, min "
                     f"{s['manipulability_min']:.4f} ({100 * s['manipulability_min'] / s['manipulability_start']:.0f}"
                     f" %), CoM final offset {1000 * s['com_final_offset_m']:.1f} mm, base impulse "
                     f"{s['base_force_impulse_total_Ns']:.1f} N s / {s['base_torque_impulse_total_Nms']:.1f} N m s "
                     f"(before the first contact: {s['base_force_impulse_before_first_contact_Ns']:.2e} N s)")
        lines.append(f"{'#':>3s} {'t [s]':>7s} {'J [N s]':>8s} {'dCoM [mm]':>10s} {'CoM off [mm]':>12s} "
                     f"{'min manip':>10s} {'EE err [mm]':>11s} {'|h_r| [Nms]':>11s} {'int|f_b| [Ns]':>13s} "
                     f"{'int|tau_b| [Nms]':>16s}")
        for c in s["contacts"]:
            lines.append(f"{c['index']:3d} {c['start_s']:7.2f} {c['impulse_norm_Ns']:8.2f} "
                         f"{1000 * c['com_displacement_m']:10.2f} {1000 * c['com_offset_from_start_m']:12.2f} "
                         f"{c['min_manipulability']:10.4f} {1000 * c['ee_error_settled_m']:11.3f} "
                         f"{c['angular_momentum_left_Nms']:11.2e} {c['base_force_impulse_Ns']:13.2f} "
                         f"{c['base_torque_impulse_Nms']:16.2f}")
    return "\n".join(lines)
