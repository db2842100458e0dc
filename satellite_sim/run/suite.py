"""Run a scenario on the node suite over ROS 2: the nodes as processes, a bag recorded by the recorder node.

:func:`run_suite` starts, in a fresh ROS domain with discovery limited to this host:

* ``recorder_node`` (writes the bag), ``controller_node`` (the strategy under test), and the facility emulator:
  ``contact_node`` (the scenario's contacts), ``satellite_node`` and ``arm_node`` (the arm node owns ``/clock``
  in lockstep), composed in one process (``facility_node``, :mod:`satellite_sim.facility_node`;
  ``layout="split"`` or :data:`LAYOUT_ENV`: each node a process of its own; ``"single"``, lockstep's default
  (:func:`default_layout`): the controller node composed in that process too; the same bags in lockstep),

(``options.external``: all but the controller, which is the user's, in the user's domain: :func:`run_suite`),
each as its own console script (``python -m`` when the scripts are not on the interpreter's ``bin``) with its
``config/<node>.yaml`` and a per-run override file ``<bag>/../params/<strategy>/<node>.yaml``, so a run can be
repeated by hand. Child output goes to ``<out>/logs/<strategy>/<node>.log``. It follows the simulated time on
``/clock`` (lockstep) or the wall clock (real time), stops the clock master once the scenario's duration is
reached, then the other nodes (each records its final ``/diagnostics``), and last lets the recorder drain and
finalise the bag (SIGINT). Ctrl-C does the same, so the bag is always finalised, and no child process is left
behind.

The nodes' scheduling policy (:func:`node_scheduling`; the bag's ``run.scheduling`` says which). Real time, where
a node that is woken must run at once: ``SCHED_FIFO`` at :data:`RT_PRIORITY_ENV`'s priority (default
:data:`DEFAULT_RT_PRIORITY`; the recorder and the contact node below it, :data:`RT_PRIORITY_OFFSET`) where the OS
permits it, else the default policy with a warning that says why. Lockstep, where nothing waits on the wall clock
and only the rate changes: a suite that runs alone (fewer suites at once than cores) under ``SCHED_FIFO`` too,
since each hop of the step's chain then runs at once on a free core (under the fair scheduler a woken node is
often queued on the core of the node that woke it), and the recorder, which may lag behind the chain, below it.
Suites that fill the cores (the main job's two on two cores) run under ``SCHED_BATCH``: there the chains would
take every core from the recorders below them, and a woken process that waits for the running one's turn to end
(it is never preempted on waking) finishes what it sends first. docs/performance.md has the figures;
:data:`LOCKSTEP_SCHED_ENV` chooses otherwise.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from satellite_sim.run.config import CONFIG_FILES, config_dir
from satellite_sim.run.options import DEFAULT_RUN_OPTIONS, RunOptions
from satellite_sim.scenario import Scenario
from space_robot_control.ros.dds_shm import DdsShmReaper

if TYPE_CHECKING:
    from satellite_sim.run.progress import ProgressSink

LOCKSTEP_SCHED_ENV = "SPACE_ROBOT_LOCKSTEP_SCHED"
"""Lockstep: the nodes' scheduling policy, ``auto`` (the default), ``fifo``, ``batch`` or ``other`` (the module
docstring; :func:`node_scheduling`)."""
LOCKSTEP_SCHEDS = ("auto", "fifo", "batch", "other")

RT_PRIORITY_ENV = "SPACE_ROBOT_RT_PRIORITY"
"""Real time: the nodes' ``SCHED_FIFO`` priority (1-99); ``0``: the default policy (``space-robot experiment
--rt-priority`` sets it)."""
DEFAULT_RT_PRIORITY = 50
"""The middle of the range: the kernel's threaded interrupt handlers run at 50 too, its watchdog threads at 99."""

RT_PRIORITY_OFFSET = {"recorder_node": -10, "contact_node": -5}
"""Real time: below the loops (arm, satellite, controller), the nodes that only follow them. The recorder's queues
hold seconds of messages, so its turn can wait; a loop's cannot (docs/performance.md: the real-time rows)."""

LAYOUT_ENV = "SPACE_ROBOT_LAYOUT"
"""The facility's layout when none is given (else :func:`default_layout`): ``composed`` (one ``facility_node``
process), ``split`` (``satellite_node``, ``arm_node`` and ``contact_node`` each a process) or ``single`` (the
controller node in the ``facility_node`` process too: ``facility_node --controller``); ``space-robot experiment
--layout`` sets it."""
LAYOUTS = ("composed", "split", "single")


def default_layout(mode: str, external: bool = False) -> str:
    """The layout of a run for which none is given: ``single`` in lockstep with our controller, else ``composed``.

    Lockstep's chain is one step after the other, so one process loses no overlap and saves the controller's
    DDS deliveries and wake-ups: less CPU per simulated second (the main job's two suites on two cores run faster).
    Real time keeps the controller in its own process: in one the facility's and the controller's work share one
    core's period, and a slow host then misses more (docs/performance.md has both).
    """
    return "single" if mode == "lockstep" and not external else "composed"
FACILITY_NODES = ("satellite_node", "arm_node", "contact_node")
"""The nodes the ``facility_node`` process holds (its ``--satellite``, ``--arm`` and ``--contact`` files)."""

NODES = ("recorder_node", "controller_node", "contact_node", "satellite_node", "arm_node")
MODULES = {
    "facility_node": "satellite_sim.facility_node",
    "recorder_node": "satellite_sim.recorder_node",
    "controller_node": "space_robot_control.controller_node",
    "contact_node": "satellite_sim.contact_node",
    "satellite_node": "satellite_sim.satellite_node",
    "arm_node": "satellite_sim.arm_node",
}


SUITE_LOCKSTEP_TIMEOUT = 5.0
"""Wall seconds the suite's lockstep arm and satellite wait for a command (and the arm for the satellite's
message) before a miss: ten times the nodes' default."""


def node_command(node: str) -> list[str]:
    """The console script of ``node`` next to this interpreter, or ``python -m <module>``."""
    script = shutil.which(node, path=str(Path(sys.executable).parent))
    return [script] if script else [sys.executable, "-m", MODULES[node]]


def scenario_parameters(scenario: Scenario, strategy: str, mode: str, bag_dir: Path,
                        layout: str = "composed") -> dict[str, dict[str, Any]]:
    """Per-node parameter overrides for ``scenario`` (what goes into the per-run params files)."""
    lockstep = mode == "lockstep"
    contacts = scenario.contacts

    def col(values: list[float]) -> list[float]:
        return [float(v) for v in values]

    from satellite_sim.scenario import HOME_JOINTS

    joints = list(scenario.initial_joint_positions or HOME_JOINTS)
    # the states' readers over DDS: the recorder, and the controller unless it is in the facility's process
    # (single); the joint states' in real time also the split layout's contact node (its schedule counts from the
    # first joint state, the arm's t = 0)
    state_readers = 1 if layout == "single" else 2
    params: dict[str, dict[str, Any]] = {
        "recorder_node": {"output": str(bag_dir), "use_sim_time": lockstep},
        "controller_node": {"strategy": strategy, "mode": mode, "use_sim_time": lockstep},
        # before t = 0 the satellite and the arm wait until the controller and the recorder are matched to their
        # odometry and joint states (and then start_delay for the other topics' matches), so that the bag holds
        # the run from its first message (seen without the satellite's wait, once in a loaded CI run: the
        # recorder matched the odometry writer after 33 samples had gone out)
        "satellite_node": {"mode": mode, "effects": scenario.effects_name, "use_sim_time": lockstep,
                           "min_state_subscribers": state_readers if lockstep else 0},
        "arm_node": {"mode": mode, "effects": scenario.effects_name, "initial_joint_positions": col(joints),
                     "use_sim_time": False, "start_delay": 1.0,
                     "min_state_subscribers": state_readers + int(layout == "split" and not lockstep)},
        "contact_node": {"use_sim_time": lockstep},
    }
    # the effects: a preset by name; a scenario's own mapping as each effect's parameter on the node applying it
    from satellite_sim.plant.effects import ARM_FIELDS, SATELLITE_FIELDS, parameter_value

    for node, names in (("arm_node", ARM_FIELDS), ("satellite_node", SATELLITE_FIELDS)):
        params[node]["effects_seed"] = int(scenario.effects.seed)
        if scenario.effects_name not in ("ideal", "facility"):
            params[node]["effects"] = "ideal"
            params[node].update({name: parameter_value(scenario.effects, name) for name in names})
    if lockstep:
        # a run of the suite is meant to be the deterministic one, so a load spike must not become a miss (seen
        # with two busy processes on this 2-core machine: the controller's answer later than the default 0.5 s,
        # once in 9 runs); a node that dies is seen by the runner at once, whatever these are
        for node in ("satellite_node", "arm_node"):
            params[node]["lockstep_timeout"] = SUITE_LOCKSTEP_TIMEOUT
        params["arm_node"]["coupling_timeout"] = SUITE_LOCKSTEP_TIMEOUT
    if scenario.targets:
        params["contact_node"].update({
            "target_start": col([m.start for m in scenario.targets]),
            "target_duration": col([m.duration for m in scenario.targets]),
            "target_position_offset": col([x for m in scenario.targets for x in m.position_offset]),
            "target_rotation_offset": col([x for m in scenario.targets for x in m.rotation_offset]),
        })
    if contacts:
        params["contact_node"].update({
            "contact_start": col([c.start for c in contacts]),
            "contact_duration": col([c.duration for c in contacts]),
            "contact_force_x": col([c.force[0] for c in contacts]),
            "contact_force_y": col([c.force[1] for c in contacts]),
            "contact_force_z": col([c.force[2] for c in contacts]),
            "contact_torque_x": col([c.torque[0] for c in contacts]),
            "contact_torque_y": col([c.torque[1] for c in contacts]),
            "contact_torque_z": col([c.torque[2] for c in contacts]),
        })
    return params


def _write_params(path: Path, node: str, values: dict[str, Any]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump({node: {"ros__parameters": values}}, sort_keys=False))
    return path


class _Child:
    """One node process with its log file."""

    def __init__(self, name: str, cmd: list[str], env: dict[str, str], log: Path,
                 sched: tuple[int, int] | None = None) -> None:
        """Start ``cmd``; ``sched``: under that ``(policy, priority)`` (:func:`node_scheduling`).

        The policy is set on its main thread right after the start, before the interpreter has started any other
        thread: the threads it starts inherit it.
        """
        self.name = name
        log.parent.mkdir(parents=True, exist_ok=True)
        self.log_path = log
        self._log = open(log, "wb")  # closed in wait()
        self.proc = subprocess.Popen(cmd, env=env, stdout=self._log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, start_new_session=True)
        if sched is not None:
            os.sched_setscheduler(self.proc.pid, sched[0], os.sched_param(sched[1]))

    def alive(self) -> bool:
        return self.proc.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive():
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                pass

    def wait(self, timeout: float) -> int | None:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None
        finally:
            if not self.alive():
                self._log.close()

    def stop(self, timeout: float = 10.0) -> int:
        """SIGINT, then SIGTERM, then SIGKILL, each after ``timeout`` / 2 s; the exit code."""
        _Child.stop_together([self], timeout)
        code = self.proc.poll()
        return -9 if code is None else code

    @staticmethod
    def stop_together(children: list[_Child], timeout: float = 10.0) -> None:
        """:meth:`stop` for several at once: each signal to all of them, then the wait (they flush in parallel)."""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            for c in children:
                c.signal(sig)
            deadline = time.monotonic() + (timeout / 2 if sig != signal.SIGKILL else timeout)
            children = [c for c in children if c.wait(max(0.0, deadline - time.monotonic())) is None]
            if not children:
                return

    def tail(self, n: int = 20) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


def _may_set(policy: int, priority: int) -> str | None:
    """None if this process may set ``policy`` (tried on this thread, then undone), else the OS's reason."""
    try:
        old, old_param = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, policy, os.sched_param(priority))
        os.sched_setscheduler(0, old, old_param)
    except OSError as exc:
        return exc.strerror or str(exc)
    return None


def node_scheduling(mode: str, layout: str = "composed", side_by_side: int = 1
                    ) -> tuple[tuple[int, int] | None, str]:
    """The nodes' ``(policy, priority)`` for a run in ``mode`` (None: the default policy) and its ``run.scheduling``.

    Real time: ``SCHED_FIFO`` at :data:`RT_PRIORITY_ENV` (default :data:`DEFAULT_RT_PRIORITY`; ``0``: the default
    policy); where the OS refuses it, the default policy, and the text says why (the runner warns). Lockstep
    (:data:`LOCKSTEP_SCHED_ENV`): ``auto`` takes ``SCHED_FIFO`` as real time does when fewer suites run at once
    (``side_by_side``) than this process has cores, else (or where it is refused, or the priority is 0)
    ``SCHED_BATCH``; ``fifo``, ``batch``, ``other`` ask for one. A switch between the non-real-time policies needs
    no privilege, but a sandbox may refuse it: then the default policy. A priority that is not an integer in 0-99,
    or an unknown choice, raises ``ValueError``.
    """
    if not hasattr(os, "sched_setscheduler") or mode not in ("lockstep", "realtime"):
        return None, "other"
    if mode == "realtime":
        return _fifo(layout)
    choice = os.environ.get(LOCKSTEP_SCHED_ENV, "auto")
    if choice not in LOCKSTEP_SCHEDS:
        raise ValueError(f"{LOCKSTEP_SCHED_ENV}={choice!r}: must be one of {', '.join(LOCKSTEP_SCHEDS)}")
    if choice == "other":
        return None, "other"
    refused = ""
    if choice == "fifo" or (choice == "auto" and side_by_side < _cores()):
        sched, text = _fifo(layout)
        if sched is not None:
            return sched, text
        if choice == "fifo":
            refused = text.removeprefix("other")
    if _may_set(os.SCHED_BATCH, 0) is not None:
        return None, "other" + refused
    return (os.SCHED_BATCH, 0), "batch" + refused


def _cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _fifo(layout: str) -> tuple[tuple[int, int] | None, str]:
    """``SCHED_FIFO`` at :data:`RT_PRIORITY_ENV`'s priority, or ``(None, "other ...")`` (0, or refused: why)."""
    text = os.environ.get(RT_PRIORITY_ENV, str(DEFAULT_RT_PRIORITY))
    try:
        priority = int(text)
    except ValueError:
        priority = -1
    if not 0 <= priority <= 99:
        raise ValueError(f"{RT_PRIORITY_ENV}={text!r}: the SCHED_FIFO priority must be an integer in 0-99 "
                         "(0: the default policy)")
    if priority == 0:
        return None, "other"
    refused = _may_set(os.SCHED_FIFO, priority)
    if refused is not None:
        return None, (f"other (SCHED_FIFO {priority} refused: {refused}; allow it with an rtprio limit, "
                      "ulimit -r, or CAP_SYS_NICE)")
    below = ", ".join(f"{n} {max(1, priority + d)}" for n, d in RT_PRIORITY_OFFSET.items()
                      if layout == "split" or n not in FACILITY_NODES)  # (else in the facility's process)
    return (os.SCHED_FIFO, priority), f"fifo {priority} ({below})"


def node_priority(sched: tuple[int, int] | None, node: str) -> tuple[int, int] | None:
    """``node``'s ``(policy, priority)``: under ``SCHED_FIFO`` shifted by :data:`RT_PRIORITY_OFFSET` (at least 1)."""
    if sched is None or sched[0] != getattr(os, "SCHED_FIFO", None):
        return sched
    return sched[0], max(1, sched[1] + RT_PRIORITY_OFFSET.get(node, 0))


def run_suite(scenario: Scenario, strategy: str, bag_dir: str | os.PathLike[str], mode: str = "lockstep",
              progress: bool | ProgressSink = False, startup_timeout: float = 60.0, stall_timeout: float = 60.0,
              domain_id: int | None = None, settle: float = 2.0, controller_backend: str = "auto",
              layout: str | None = None, side_by_side: int = 1,
              options: RunOptions = DEFAULT_RUN_OPTIONS) -> Path:
    """Run ``scenario`` on the node suite and return the finalised bag folder (see the module docstring).

    ``settle``: wall seconds between the controller being up and the simulator starting (discovery matches the
    recorder to the controller's publishers). ``stall_timeout``: wall seconds without simulated-time progress
    after which the run is ended as failed
    (``RuntimeError``, with the tail of each node's log); the bag recorded so far is still finalised.
    ``progress``: draw a bar, or a callable that takes the simulated time (s) (a parallel run's report).
    ``controller_backend``: the controller node's ``compute_backend``; with ``"auto"`` (or ``"native"``) the
    native core is built here first if it is not yet (once per machine, 2-3.5 minutes; the controller node does
    not compile it), and the bag's ``run.control`` and ``run.estimator`` say which ran. ``layout``: the
    facility's, ``composed``, ``split`` or ``single`` (default: :data:`LAYOUT_ENV`, else :func:`default_layout`);
    ``run.layout`` says.
    ``side_by_side``: the suites running at once, this one included (the nodes' scheduling policy depends on it:
    :func:`node_scheduling`; ``run.scheduling`` says which). ``options``: the recorder's chunk compression and
    the controller's parameter overrides (:mod:`satellite_sim.run.options`; each recorded in the bag's
    ``custom_data`` as ``run.param.<name>``).

    ``options.external`` (:class:`~satellite_sim.run.options.ExternalController`): the controller is the user's,
    in its ROS domain (the environment's discovery settings kept, as the user's own shell has them). Nothing is
    started, nor written, until its publishers of ``/arm/effort_cmd`` and ``/satellite/wrench_cmd`` are in the
    graph (:class:`ControllerNotFoundError` after ``wait`` s); then the recorder (discovering every topic, so
    whatever else the controller publishes is recorded) and the facility, as for ours. A controller that dies
    mid-run is the facility's to handle (``free_float_after``): the run goes on, free floating.
    """
    if mode not in ("lockstep", "realtime"):
        raise ValueError(f"mode must be 'lockstep' or 'realtime', got {mode!r}")
    external = options.external
    layout = layout or os.environ.get(LAYOUT_ENV) or default_layout(mode, external is not None)
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if layout == "single" and external is not None:
        raise ValueError("layout 'single' composes our controller into the facility's process: a controller of "
                         "your own runs with the 'composed' or 'split' layout")
    from space_robot_control.controller_loop import COMPUTE_BACKENDS

    if controller_backend not in COMPUTE_BACKENDS:
        raise ValueError(f"controller_backend must be one of {COMPUTE_BACKENDS}, got {controller_backend!r}")
    from satellite_sim.run.progress import make_progress

    bag = Path(bag_dir).resolve()
    if bag.exists():
        raise ValueError(f"{bag} exists; choose another output folder")
    root = bag.parent
    params = scenario_parameters(scenario, strategy, mode, bag, layout)
    params["controller_node"]["compute_backend"] = controller_backend
    params["controller_node"].update(options.controller)
    core = "python"
    if external is not None:
        params["recorder_node"]["discover"] = True  # what else the user's controller publishes, recorded too
    elif controller_backend != "python":
        from space_robot_control.native.cores import CONTROLLER_CORE

        core = "native" if CONTROLLER_CORE.available()[0] else "python"  # (built here if need be: the node does not)
    cfg = config_dir()
    # the bag records what produced it (rosbag2 custom data): the run, and the gains the controller runs with
    from satellite_sim.run.config import configured_controller_gains, run_custom_data

    gains = configured_controller_gains(params["controller_node"])
    custom = run_custom_data(scenario, strategy, mode, gains, options.controller)
    custom["run.control"] = custom["run.estimator"] = core  # the controller node's compute_backend
    if external is not None:  # (not our controller: no gains, no backend of ours)
        custom = {k: v for k, v in custom.items() if not k.startswith(("controller.", "run.control", "run.estimator"))}
        custom["run.controller"] = "external"
    custom["run.layout"] = layout
    sched, custom["run.scheduling"] = node_scheduling(mode, layout, side_by_side)
    if "refused" in custom["run.scheduling"]:
        print(f"{strategy} ({mode}): the nodes run under {custom['run.scheduling']}", file=sys.stderr)
    params["recorder_node"]["custom_data"] = [f"{k}={v}" for k, v in custom.items()]
    params["recorder_node"]["compression"] = options.compression.name
    params["recorder_node"]["compression_level"] = options.compression.level
    # a domain no other run of the project holds (space_robot_control.ros.domains), held until the end of the run
    from space_robot_control.ros.domains import reserve_domain

    if external is not None:  # the user's domain, reserved if it can be (a test session may hold it for its run)
        try:
            reservation = reserve_domain([external.domain_id])
        except RuntimeError:
            from space_robot_control.ros.domains import DomainReservation

            reservation = DomainReservation(external.domain_id, None)
    else:
        reservation = reserve_domain(None if domain_id is None else [domain_id])
    domain = reservation.domain
    from space_robot_control.ros.shutdown import PARENT_ENV

    # the nodes end with this process even if it is killed outright (space_robot_control.ros.shutdown.die_with_parent)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1", **{PARENT_ENV: str(os.getpid())})
    if external is not None:  # discovered as the user's controller discovers: with the environment's settings
        env.pop("ROS_AUTOMATIC_DISCOVERY_RANGE")
        if "ROS_AUTOMATIC_DISCOVERY_RANGE" in os.environ:
            env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"]
    else:
        env.pop("ROS_LOCALHOST_ONLY", None)
    children: dict[str, _Child] = {}
    reaper = DdsShmReaper().snapshot()  # a node that had to be killed leaves its Fast DDS files: removed at the end
    bar = make_progress(f"{strategy} ({mode})", scenario.duration, progress)

    def override(node: str) -> Path:
        return _write_params(root / "params" / strategy / f"{node}.yaml", node, params[node])

    def start(node: str) -> None:
        if node == "facility_node":  # each of its nodes with its files, as when it runs alone
            cmd = [*node_command(node)]
            for name in FACILITY_NODES + (("controller_node",) if layout == "single" else ()):
                cmd += [f"--{name.removesuffix('_node')}", str(cfg / CONFIG_FILES[name]), str(override(name))]
        else:
            cmd = [*node_command(node), "--ros-args", "-r", f"__node:={node}", "--params-file",
                   str(cfg / CONFIG_FILES[node]), "--params-file", str(override(node))]
        children[node] = _Child(node, cmd, env, root / "logs" / strategy / f"{node}.log",
                                sched=node_priority(sched, node))

    def failed(what: str) -> RuntimeError:
        logs = "\n".join(f"--- {c.name} (exit {c.proc.poll()}) {c.log_path}:\n{c.tail()}" for c in children.values())
        return RuntimeError(f"{what}\n{logs}")

    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock

    from space_robot_control.ros.dds_profile import use_dds_profile

    use_dds_profile()  # the nodes load config/fastdds.xml themselves; this is for the runner's own node
    old_domain = os.environ.get("ROS_DOMAIN_ID")
    context = rclpy.Context()
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    try:
        rclpy.init(context=context, domain_id=domain)
    finally:
        if old_domain is None:
            os.environ.pop("ROS_DOMAIN_ID", None)
        else:
            os.environ["ROS_DOMAIN_ID"] = old_domain
    node = Node("experiment_runner", context=context)
    from space_robot_control.ros.executor import LeanExecutor

    executor = LeanExecutor(context=context)
    executor.add_node(node)
    sim_time = [-1.0]

    def on_clock(msg: Clock) -> None:
        sim_time[0] = msg.clock.sec + msg.clock.nanosec * 1e-9

    def on_odom(msg: Odometry) -> None:  # real time: the first odometry marks the start of the run
        sim_time[0] = max(sim_time[0], 0.0)

    # Lockstep: follow /clock (the arm node's, every clock_period: 4 ms). Real time: no /clock; the 250 Hz odometry
    # marks the start. Best effort, depth 1: the runner only needs the newest sample and must not slow the publishers.
    best_effort = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
    if mode == "lockstep":
        node.create_subscription(Clock, "/clock", on_clock, best_effort)
    else:
        node.create_subscription(Odometry, "/satellite/odom", on_odom, best_effort)

    def spin_for(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=min(0.05, max(end - time.monotonic(), 0.0)))

    def poll(seconds: float) -> None:
        # sleep, then take what is there: a best-effort depth-1 /clock reader holds the newest sample, so the
        # runner costs one take per poll, not a wake-up (~0.2 CPU ms) per simulated ms
        time.sleep(seconds)
        executor.spin_once(timeout_sec=0.0)

    error: Exception | None = None
    try:
        if external is not None:
            _wait_for_controller(node, spin_for, domain, external.wait)
        start("recorder_node")
        deadline = time.monotonic() + startup_timeout
        while node.count_publishers("/rosout") == 0 or not _recorder_ready(node):
            spin_for(0.1)
            if not children["recorder_node"].alive():
                raise failed("the recorder node exited at start-up")
            if time.monotonic() > deadline:
                raise failed("the recorder node did not subscribe within the start-up timeout")
        # the controller and the contact node first; the simulator only once their publishers are in the graph
        # and have had time to be matched by the recorder (its readers must hold t = 0 of every topic)
        if external is None and layout != "single":  # (single: in the facility's process)
            start("controller_node")
        if layout == "split":
            start("contact_node")
        while (external is None and layout != "single" and node.count_publishers("/controller/com") == 0) or (
                layout == "split" and node.count_publishers("/sim/contact_schedule") == 0):
            spin_for(0.1)
            for c in children.values():
                if not c.alive():
                    raise failed(f"{c.name} exited at start-up")
            if time.monotonic() > deadline:
                raise failed("the controller or the contact node did not come up within the start-up timeout")
        spin_for(settle)
        if layout == "split":
            start("satellite_node")
            start("arm_node")
        else:  # the facility's nodes wait for their readers before t = 0, as the arm and the satellite do alone
            start("facility_node")
        wall_start: float | None = None
        last_progress, last_t = time.monotonic(), -1.0
        while True:
            poll(0.05)
            for c in children.values():
                if not c.alive():
                    raise failed(f"{c.name} exited early with code {c.proc.poll()}")
            t = sim_time[0]
            if mode == "realtime" and t >= 0.0:
                wall_start = wall_start or time.monotonic()
                t = time.monotonic() - wall_start
            if t > last_t:
                last_t, last_progress = t, time.monotonic()
            elif time.monotonic() - last_progress > (stall_timeout if t >= 0 else startup_timeout):
                raise failed(f"no progress of the simulated time for {stall_timeout:g} s (t = {t:.3f} s)")
            bar.update(max(t, 0.0))
            if t >= scenario.duration:
                break
    except KeyboardInterrupt:
        error = KeyboardInterrupt()
    except Exception as exc:  # noqa: BLE001 - re-raised below after the bag is finalised
        error = exc
    finally:
        # stop the clock master first (the simulation stops advancing), then the other nodes together, each of
        # which publishes its final /diagnostics (its totals) and waits for the recorder to have everything; last,
        # let the recorder drain and finalise the bag
        for master in ("arm_node", "facility_node"):
            if master in children:
                children[master].stop()
        _Child.stop_together([children[name] for name in ("satellite_node", "controller_node", "contact_node")
                              if name in children])
        if "recorder_node" in children:
            code = children["recorder_node"].stop(timeout=120.0)
            if code not in (0, None) and error is None:
                error = failed(f"the recorder exited with code {code} (1: messages lost, see its log)")
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
        reaper.reap()
        reservation.release()
        bar.done()
    if error is not None:
        raise error
    return bag


class ControllerNotFoundError(RuntimeError):
    """``--controller external``: no controller's command publishers in the domain within the wait."""


COMMAND_TOPICS = ("/arm/effort_cmd", "/satellite/wrench_cmd")
"""The topics a controller publishes (docs/protocol.md): the runner waits for a publisher of each."""


def _wait_for_controller(node: Any, spin_for: Any, domain: int, wait: float) -> None:
    """Return once a publisher of each of :data:`COMMAND_TOPICS` is in the graph.

    :class:`ControllerNotFoundError` after ``wait`` wall seconds, naming what is missing.
    """
    deadline = time.monotonic() + wait
    while True:
        missing = [t for t in COMMAND_TOPICS if node.count_publishers(t) == 0]
        if not missing:
            return
        if time.monotonic() > deadline:
            raise ControllerNotFoundError(
                f"no controller in ROS domain {domain}: nothing published {' and '.join(missing)} within "
                f"{wait:g} s (start yours with ROS_DOMAIN_ID={domain}, and the same ROS_AUTOMATIC_DISCOVERY_RANGE, "
                "or give --wait more time; docs/protocol.md)")
        spin_for(0.1)


def _recorder_ready(node: Any) -> bool:
    """True once the recorder node has its subscriptions (the joint states are a topic it always records)."""
    names = {n for n, _ in node.get_node_names_and_namespaces()}
    return "recorder_node" in names and node.count_subscribers("/arm/joint_states") >= 1
