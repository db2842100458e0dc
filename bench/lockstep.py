"""Lockstep and real-time speed of the node suite over ROS (run by hand; numbers in its output).

    python bench/lockstep.py [--modes sim,suite,realtime] [--sim-seconds 4] [--suite-seconds 6]
                             [--repeats 3] [--pyspy DIR] [--controller-backends auto] [--clock-periods ...]
                             [--decodes fast] [--telemetry-every 1,4]

Modes (each repeated ``--repeats`` times; the median and the spread are printed):

* ``sim``: arm_node, satellite_node and contact_node (a contact during the run) and a trivial controller client
  (joint PD, zero base wrench, message objects), each in its own process; the client spins either rclpy's
  SingleThreadedExecutor (``rclpy``, what a user's script does) or
  :class:`space_robot_control.ros.executor.LeanExecutor` (``lean``).
  The client times itself (wall clock from its answer to t = 0.1 s to its answer to the last step) and exits;
  no observer process takes part, so nothing but the protocol's own traffic is measured. The client also reports
  the median wall time of one step (answer to answer) for the steps that end at a satellite tick (the
  satellite's advance and its odometry/wrench round trip are in them) and for the others, and the tick steps'
  share of the wall time.
* ``suite``: the whole suite as the main job runs it (:func:`satellite_sim.run.suite.run_suite`: recorder_node,
  controller_node, contact_node, satellite_node, arm_node and the runner; ``--controller-backends python,auto``
  compares the controller node's ``compute_backend`` values, ``--clock-periods 0.001,0.004`` the arm node's
  ``/clock`` period, ``--decodes full,fast`` the nodes' reading of their inputs (deserialized, or the simulator's
  own layouts read without a message object: ``space_robot_control.ros.cdr.TemplateDecoder``), ``--telemetry-every
  1,4`` the controller node's telemetry rate (every step, or every 4th), ``--scheds fifo,batch,other`` the nodes'
  scheduling policy (``satellite_sim.run.suite.LOCKSTEP_SCHED_ENV``: ``auto``, the suite's default, is FIFO for
  one suite where permitted); every combination
  is run in turn in each repeat; ``--layouts composed,split,single`` the facility in one process or three (or
  the controller in its process too), with the ratio of each repeat's pair), on ``config/scenarios/quick.yaml``
  cut to ``--suite-seconds``, strategy com_control. The rate is read from the bag afterwards: simulated time of
  the recorded ``/clock`` samples against their DDS source timestamps (MCAP publish time, system clock), from
  t = 0.5 s to the end; also the wall time of the whole run_suite() call (start-up and bag finalisation included),
  the CPU seconds per simulated second of the node processes (all five, start-up included), of the runner (this
  process, which follows ``/clock``) and of each node in the steady state (4 wall s, 8 s after the start; and
  ``steady_*``: from simulated 1 s to the end, sampled as the runner follows the simulated time), and
  the message counts of a few topics in the bag (one per simulated
  ms, one odometry per 4 ms: fewer means the recorder lost samples).
* ``realtime``: arm_node and satellite_node alone in real-time mode: the achieved step rate, misses, and the
  arrival period jitter seen by an observer subscriber.

``--pyspy DIR``: in the first ``sim`` repeat, record each node with py-spy (collapsed stacks, ``DIR/<node>.txt``)
for 5 wall seconds once the run is going; ``--pyspy-suite`` does the same in the first ``suite`` repeat.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config"

CLIENT = r'''
import json, sys, time
import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from geometry_msgs.msg import WrenchStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import JointState
from space_robot_control.ros.clock import stamp_to_ns
from space_robot_control.ros.qos import QOS_PUB, QOS_SUB
HOME = np.array([0.2, -0.6, 0.3, 1.4, -0.2, -0.9, 0.1])
END = round(float(sys.argv[1]) * 1e9)
T0 = 100_000_000  # ns: time from the answer to t = 0.1 s (start-up transients excluded)
rclpy.init()
node = rclpy.create_node("bench_controller")
ep = node.create_publisher(JointState, "/arm/effort_cmd", QOS_PUB)
wp = node.create_publisher(WrenchStamped, "/satellite/wrench_cmd", QOS_PUB)
js, od, done = {}, set(), set()
wall = {}
def answer(t):
    if t in done or t not in js or (t % 4000000 == 0 and t not in od):
        return
    done.add(t)
    m = js.pop(t)
    c = JointState(); c.header.stamp = m.header.stamp; c.name = list(m.name)
    c.effort = (40.0 * (HOME - np.asarray(m.position)) - 4.0 * np.asarray(m.velocity)).tolist()
    if t % 4000000 == 0:
        w = WrenchStamped(); w.header.stamp = m.header.stamp; w.header.frame_id = "base_link"; wp.publish(w)
        od.discard(t)
    ep.publish(c)
    if T0 <= t <= END:
        wall[t] = time.monotonic()
    if len(done) > 100:
        done.clear()
def on_js(m):
    t = stamp_to_ns(m.header.stamp); js[t] = m; answer(t)
def on_od(m):
    t = stamp_to_ns(m.header.stamp); od.add(t); answer(t)
node.create_subscription(JointState, "/arm/joint_states", on_js, QOS_SUB)
node.create_subscription(Odometry, "/satellite/odom", on_od, QOS_SUB)
if sys.argv[2] == "lean":
    from space_robot_control.ros.executor import LeanExecutor
    ex = LeanExecutor()
else:
    ex = SingleThreadedExecutor()
ex.add_node(node)
deadline = time.monotonic() + 600
try:
    while END not in wall and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.1)
except BaseException:
    pass
if END in wall and T0 in wall:
    # wall time from the answer to t - 1 ms to the answer to t: steps that end at a satellite tick (the
    # satellite's round trip is in them) and the others
    gaps = {True: [], False: []}
    for t in range(T0 + 1000000, END + 1, 1000000):
        if t in wall and t - 1000000 in wall:
            gaps[t % 4000000 == 0].append(wall[t] - wall[t - 1000000])
    print("RESULT " + json.dumps({"sim": (END - T0) * 1e-9, "wall": wall[END] - wall[T0],
                                  "tick_step_us": float(np.median(gaps[True])) * 1e6,
                                  "other_step_us": float(np.median(gaps[False])) * 1e6,
                                  "tick_share": sum(gaps[True]) / (wall[END] - wall[T0])}), flush=True)
'''

CONTACT_ARGS = ("-p", "contact_start:=[0.5]", "-p", "contact_duration:=[0.2]", "-p", "contact_force_x:=[20.0]",
                "-p", "contact_force_y:=[0.0]", "-p", "contact_force_z:=[0.0]")


def rss_mb(pid: int) -> float:
    """Resident set size of a process (MB)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def start(module: str, config: str, *args: str) -> subprocess.Popen:
    """A simulator node as its own process (output discarded)."""
    cmd = [sys.executable, "-m", f"satellite_sim.{module}", "--ros-args", "--params-file", str(CONFIG / config),
           *args]
    return subprocess.Popen(cmd, cwd=ROOT, env=dict(os.environ), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


def stop(procs: list[subprocess.Popen]) -> None:
    """SIGINT, then kill after 15 s."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(2)
    for p in procs:
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def pyspy(pids: dict[str, int], out: Path, seconds: float = 5.0) -> list[subprocess.Popen]:
    """py-spy record (collapsed stacks) of each pid for ``seconds``, in the background."""
    exe = Path(sys.executable).parent / "py-spy"
    out.mkdir(parents=True, exist_ok=True)
    return [subprocess.Popen([str(exe), "record", "--pid", str(pid), "-d", str(int(seconds)), "-r", "250", "--format",
                              "raw", "--nonblocking", "-o", str(out / f"{name}.txt")],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for name, pid in pids.items()]


def cpu_s(pid: int) -> float:
    """CPU seconds (user + system, all threads) used so far by a process."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def summarize_pyspy(path: Path, top: int = 12) -> str:
    """The functions with the most samples (self) of a py-spy raw file, in percent of the busy samples."""
    import collections

    self_t: collections.Counter[str] = collections.Counter()
    total = 0
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        stack, n = line.rsplit(" ", 1)
        total += int(n)
        self_t[stack.split(";")[-1]] += int(n)
    rows = [f"  {100 * n / max(total, 1):5.1f}% {f}" for f, n in self_t.most_common(top)]
    return f"{path.stem}: {total} samples\n" + "\n".join(rows)


# ------------------------------------------------------------------------------------------------ modes
def run_sim(sim_seconds: float, profile: Path | None, client_kind: str = "rclpy") -> dict[str, float]:
    """One lockstep run of the three simulator nodes and the trivial client; sim s per wall s."""
    procs = [start("contact_node", "contact.yaml", "-p", "use_sim_time:=true", *CONTACT_ARGS),
             start("satellite_node", "satellite.yaml"),
             start("arm_node", "arm.yaml", "-p", "wait_for:=[satellite, controller, contact]")]
    client = subprocess.Popen([sys.executable, "-c", CLIENT, str(sim_seconds), client_kind], cwd=ROOT,
                              env=dict(os.environ), stdout=subprocess.PIPE, text=True)
    names = ("contact", "satellite", "arm", "client")
    rss: dict[str, float] = {}
    spies: list[subprocess.Popen] = []
    try:
        t_start = time.monotonic()
        while client.poll() is None and time.monotonic() - t_start < 600:
            time.sleep(0.2)
            if not rss and time.monotonic() - t_start > 6.0:
                rss = {n: rss_mb(p.pid) for n, p in zip(names, [*procs, client], strict=True)}
                if profile is not None:
                    spies = pyspy({n: p.pid for n, p in zip(names, [*procs, client], strict=True)}, profile)
        out = client.communicate(timeout=30)[0]
    finally:
        stop([*procs, client])
        for s in spies:
            s.wait()
    line = [x for x in out.splitlines() if x.startswith("RESULT ")]
    if not line:
        raise RuntimeError(f"the client did not finish: {out[-2000:]}")
    r = json.loads(line[0][7:])
    return {"rate": r["sim"] / r["wall"], "sim": r["sim"], "wall": r["wall"], "tick_step_us": r["tick_step_us"],
            "other_step_us": r["other_step_us"], "tick_share": r["tick_share"],
            **{f"rss_{k}": v for k, v in rss.items()}}


def _node_pids(tmp: Path) -> dict[str, int]:
    """The suite's node processes (found by their command lines, which name the run's folder ``tmp``)."""
    pids: dict[str, int] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if str(tmp) in cmd:
            for n in ("recorder_node", "controller_node", "contact_node", "satellite_node", "arm_node"):
                if f"__node:={n}" in cmd:
                    pids[n] = int(d.name)
            if "facility_node" in cmd and "__node:=" not in cmd:  # the composed facility (its three nodes)
                pids["facility_node"] = int(d.name)
    return pids


def run_suite_once(suite_seconds: float, profile: Path | None, controller_backend: str = "auto",
                   clock_period: float | None = None, decode: str = "fast",
                   telemetry_every: int | None = None, sched: str = "auto",
                   layout: str = "composed") -> dict[str, float]:
    """One run of the whole suite (run_suite, as the main job); rate from the bag's /clock samples.

    ``clock_period``: the arm node's (None: its default); ``decode``: ``fast`` (the nodes read the simulator's own
    layouts without a message object) or ``full`` (``SPACE_ROBOT_FAST_DECODE=0``: every input deserialized);
    ``telemetry_every``: the controller node's (None: the suite's); ``sched``: the nodes' scheduling policy,
    ``batch`` (the suite's default in lockstep) or ``other`` (``satellite_sim.run.suite.SCHED_ENV``); ``layout``:
    the facility's, ``composed`` (one ``facility_node`` process, the default) or ``split`` (a process per node).
    Besides the fixed window below, the CPU of each node from simulated 1 s to the end, sampled as the runner
    follows the simulated time (``steady_*``, CPU s per simulated s, and their sum ``steady_total``).
    """
    import dataclasses
    import threading

    from mcap.reader import make_reader

    import satellite_sim.run.suite as suite_module
    from satellite_sim.run.suite import run_suite
    from satellite_sim.scenario import load_scenario

    scenario = dataclasses.replace(load_scenario(CONFIG / "scenarios" / "quick.yaml"), duration=suite_seconds)
    tmp = Path(tempfile.mkdtemp(prefix="bench_lockstep_"))
    bag = tmp / "bag"
    spies: list[subprocess.Popen] = []
    stop_watch = threading.Event()

    def watch() -> None:  # py-spy the node processes once they run (found by their command lines)
        time.sleep(8.0)
        pids = _node_pids(tmp)
        if profile is not None and not stop_watch.is_set():
            print(f"py-spy on {sorted(pids)}", flush=True)
            spies.extend(pyspy(pids, profile))
        c0, w0 = {n: cpu_s(p) for n, p in pids.items()}, time.monotonic()
        time.sleep(4.0)
        c1, w1 = {n: cpu_s(p) for n, p in pids.items()}, time.monotonic()
        if not stop_watch.is_set():
            busy.update({n: (c1[n] - c0[n]) / (w1 - w0) for n in pids})

    busy: dict[str, float] = {}
    th = threading.Thread(target=watch, daemon=True)
    th.start()
    import resource

    steady: dict[str, tuple[float, dict[str, float]]] = {}
    steady_pids: dict[str, int] = {}

    def progress(t: float) -> None:  # the runner's report of the simulated time: sample the nodes' CPU
        if t < 1.0:
            return
        if not steady_pids:
            steady_pids.update(_node_pids(tmp))
        try:
            snap = (t, {n: cpu_s(p) for n, p in steady_pids.items()})
        except OSError:  # a node already gone (the end)
            return
        steady.setdefault("first", snap)
        steady["last"] = snap

    original = suite_module.scenario_parameters

    def parameters(*args: object, **kwargs: object) -> dict:
        params = original(*args, **kwargs)  # type: ignore[arg-type]
        if clock_period is not None:
            params["arm_node"]["clock_period"] = float(clock_period)
        if telemetry_every is not None:
            params["controller_node"]["telemetry_every"] = int(telemetry_every)
        return params

    old_decode = os.environ.get("SPACE_ROBOT_FAST_DECODE")
    os.environ["SPACE_ROBOT_FAST_DECODE"] = "0" if decode == "full" else "1"  # the nodes inherit it
    old_sched = os.environ.get(suite_module.LOCKSTEP_SCHED_ENV)
    os.environ[suite_module.LOCKSTEP_SCHED_ENV] = sched
    suite_module.scenario_parameters = parameters
    r0s, r0c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    w0 = time.monotonic()
    try:
        run_suite(scenario, "com_control", bag, controller_backend=controller_backend, progress=progress,
                  layout=layout)
    finally:
        suite_module.scenario_parameters = original
        for key, old in (("SPACE_ROBOT_FAST_DECODE", old_decode), (suite_module.LOCKSTEP_SCHED_ENV, old_sched)):
            if old is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = old
    total_wall = time.monotonic() - w0
    r1s, r1c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_runner = (r1s.ru_utime + r1s.ru_stime) - (r0s.ru_utime + r0s.ru_stime)
    cpu_nodes = (r1c.ru_utime + r1c.ru_stime) - (r0c.ru_utime + r0c.ru_stime)
    stop_watch.set()
    for s in spies:
        s.wait()
    clock: list[tuple[int, int]] = []
    counted = ("/arm/joint_states", "/arm/effort_cmd", "/controller/com", "/controller/manipulability",
               "/satellite/odom")
    counts = dict.fromkeys(counted, 0)
    for f in sorted(bag.glob("*.mcap")):
        with open(f, "rb") as fh:
            for _, channel, message in make_reader(fh).iter_messages(topics=["/clock", *counted]):
                if channel.topic == "/clock":
                    clock.append((message.log_time, message.publish_time))
                else:
                    counts[channel.topic] += 1
    clock.sort()
    sim = np.array([c[0] for c in clock], dtype=np.int64)
    pub = np.array([c[1] for c in clock], dtype=np.int64)
    sel = sim >= 500_000_000
    rate = (sim[sel][-1] - sim[sel][0]) / (pub[sel][-1] - pub[sel][0])
    last_ms = int(sim[-1] // 1_000_000)
    # in the bag: one joint state, effort command and telemetry sample per simulated ms (t = 0 .. last), one
    # odometry per 4 ms; fewer means the recorder lost samples (a reader that fell more than a history behind)
    (t0, c0), (t1, c1) = steady.get("first", (0.0, {})), steady.get("last", (0.0, {}))
    per_node = {n: (c1[n] - c0[n]) / (t1 - t0) for n in c0 if n in c1} if t1 > t0 else {}
    return {"rate": float(rate), "sim": float(sim[-1]) * 1e-9, "wall_total": total_wall,
            "steady_total": sum(per_node.values()), **{f"steady_{n}": v for n, v in sorted(per_node.items())},
            "cpu_s_per_sim_s_nodes": cpu_nodes / (sim[-1] * 1e-9),
            "cpu_s_per_sim_s_runner": cpu_runner / (sim[-1] * 1e-9),
            **{f"cpu_s_per_sim_s_{n}": v / rate for n, v in sorted(busy.items())}, "expected_per_ms": last_ms + 1,
            **{f"count{k}": v for k, v in counts.items()}, "bag": str(bag)}


def run_realtime(seconds: float) -> None:
    """Arm and satellite nodes in real time; an observer measures rates and jitter."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState

    from space_robot_control.ros.clock import stamp_to_ns
    from space_robot_control.ros.qos import QOS_RECORD

    rclpy.init()
    node = rclpy.create_node("bench_observer")
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    arrivals: list[tuple[int, float]] = []
    node.create_subscription(JointState, "/arm/joint_states",
                             lambda m: arrivals.append((stamp_to_ns(m.header.stamp), time.monotonic())), QOS_RECORD)
    procs = [start("satellite_node", "satellite.yaml", "-p", "mode:=realtime", "-p", "use_sim_time:=false"),
             start("arm_node", "arm.yaml", "-p", "mode:=realtime", "-p", "wait_for:=[satellite]")]
    end = time.monotonic() + 30
    while time.monotonic() < end and not arrivals:
        ex.spin_once(timeout_sec=0.01)
    t0 = time.monotonic()
    while time.monotonic() < t0 + seconds + 1.0:
        ex.spin_once(timeout_sec=0.005)
    rss = {n: rss_mb(p.pid) for n, p in zip(("satellite", "arm"), procs, strict=True)}
    stop(procs)
    arr = [(s, w) for s, w in arrivals if w > t0 + 1.0]  # skip the first second
    stamps = np.array([s for s, _ in arr], dtype=np.int64)
    walls = np.array([w for _, w in arr])
    steps = (stamps[-1] - stamps[0]) / 1e6
    span = walls[-1] - walls[0]
    print(f"real time, arm: {steps / span:.1f} steps/s (stamps), {len(stamps) / span:.1f} "
          f"published/s, misses {int(steps + 1 - len(stamps))}")
    periods = np.diff(walls) * 1e3
    print(f"real time, arm: arrival period median {np.median(periods):.3f} ms, p99 {np.percentile(periods, 99):.3f} "
          f"ms, max {periods.max():.3f} ms (receiver side, includes the observer's own jitter)")
    print("RSS (MB, real time): " + ", ".join(f"{k} {v:.0f}" for k, v in rss.items()))
    rclpy.try_shutdown()


def _report(name: str, runs: list[dict[str, float]]) -> None:
    rates = [r["rate"] for r in runs]
    print(f"{name}: median {statistics.median(rates):.3f} sim s / wall s over {len(rates)} runs "
          f"(min {min(rates):.3f}, max {max(rates):.3f}; each: {', '.join(f'{x:.3f}' for x in rates)})")
    extra = {k: v for k, v in runs[-1].items() if k != "rate"}
    print(f"  last run: {json.dumps(extra)}")


def main() -> None:
    """Command line: see the module docstring (a node killed on the way leaves no Fast DDS shared memory)."""
    from space_robot_control.ros.dds_shm import DdsShmReaper

    with DdsShmReaper():
        _main()


def _main() -> None:
    """Command line: see the module docstring."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--modes", default="sim,suite")
    ap.add_argument("--sim-seconds", type=float, default=4.0)
    ap.add_argument("--suite-seconds", type=float, default=6.0)
    ap.add_argument("--realtime-seconds", type=float, default=5.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--clients", default="rclpy,lean", help="trivial client executors (sim mode): rclpy "
                    "(SingleThreadedExecutor) and/or lean (space_robot_control.ros.executor.LeanExecutor)")
    ap.add_argument("--pyspy", type=Path, default=None, help="py-spy the nodes of the first sim run into DIR")
    ap.add_argument("--pyspy-suite", type=Path, default=None, help="py-spy the nodes of the first suite run")
    ap.add_argument("--controller-backends", default="auto", help="suite mode: the controller node's "
                    "compute_backend, or several (e.g. python,auto) taken in turn in each repeat")
    ap.add_argument("--clock-periods", default=None, help="suite mode: the arm node's clock_period (s), or "
                    "several (e.g. 0.001,0.004) taken in turn; default: the node's")
    ap.add_argument("--decodes", default="fast", help="suite mode: fast (the nodes read the simulator's own "
                    "layouts without a message object) and/or full (SPACE_ROBOT_FAST_DECODE=0), in turn")
    ap.add_argument("--telemetry-every", default=None, help="suite mode: the controller node's telemetry_every, "
                    "or several (e.g. 1,4) taken in turn; default: the suite's")
    ap.add_argument("--scheds", default="auto", help="suite mode: the nodes' scheduling policy, auto (the "
                    "suite's default), fifo, batch and/or other, in turn")
    ap.add_argument("--layouts", default="composed", help="suite mode: the facility's layout, composed (one "
                    "facility_node process), split (a process per node) and/or single (the controller node in the "
                    "facility_node process too, lockstep's default), in turn")
    a = ap.parse_args()
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    modes = a.modes.split(",")
    print(f"load average at start: {os.getloadavg()[0]:.2f} ({os.cpu_count()} cores)")
    if "sim" in modes:
        for kind in a.clients.split(","):
            runs = [run_sim(a.sim_seconds, a.pyspy / kind if i == 0 and a.pyspy else None, kind)
                    for i in range(a.repeats)]
            _report(f"lockstep, 3 sim nodes + trivial client ({kind}), {a.sim_seconds:g} sim s", runs)
        if a.pyspy is not None:
            for f in sorted(a.pyspy.glob("*/*.txt")):
                print(summarize_pyspy(f))
    if "suite" in modes:
        variants = [(b, c, d, t, sc, lay) for b in a.controller_backends.split(",")
                    for c in ([None] if a.clock_periods is None else [float(x) for x in a.clock_periods.split(",")])
                    for d in a.decodes.split(",")
                    for t in ([None] if a.telemetry_every is None else [int(x) for x in a.telemetry_every.split(",")])
                    for sc in a.scheds.split(",") for lay in a.layouts.split(",")]
        by_variant: dict[tuple, list[dict[str, float]]] = {v: [] for v in variants}
        for i in range(a.repeats):
            for v in variants:  # in turn: only numbers taken side by side compare
                by_variant[v].append(run_suite_once(a.suite_seconds, a.pyspy_suite if i == 0 else None, *v))
        for (b, c, d, t, sc, lay), runs in by_variant.items():
            steady = sorted(r["steady_total"] for r in runs)
            _report(f"lockstep, full suite (recorder, controller, contact, satellite, arm), {a.suite_seconds:g} "
                    f"sim s, layout {lay}, controller compute_backend {b}, clock_period "
                    f"{c if c is not None else 'default'}, decode {d}, telemetry_every "
                    f"{t if t is not None else 'default'}, sched {sc}; all nodes from 1 s on, "
                    f"CPU s per sim s: median {statistics.median(steady):.3f} "
                    f"(each: {', '.join(f'{x:.3f}' for x in steady)})", runs)
        if len(a.layouts.split(",")) > 1:  # the ratio of each repeat's pair, taken side by side
            for v in variants:
                if v[-1] != "composed":
                    continue
                other = [w for w in variants if w[:-1] == v[:-1] and w[-1] != "composed"]
                for w in other:
                    ratios = [x["rate"] / y["rate"] for x, y in zip(by_variant[v], by_variant[w], strict=True)]
                    print(f"rate ratio composed / {w[-1]} per repeat: median {statistics.median(ratios):.3f} "
                          f"(each: {', '.join(f'{r:.3f}' for r in ratios)})")
        if a.pyspy_suite is not None:
            for f in sorted(a.pyspy_suite.glob("*.txt")):
                print(summarize_pyspy(f))
    if "realtime" in modes:
        run_realtime(a.realtime_seconds)
    print(f"load average at end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    from space_robot_control.ros.dds_profile import use_dds_profile

    use_dds_profile()  # config/fastdds.xml, as the nodes load it (the children inherit it)
    main()
