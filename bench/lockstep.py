"""Lockstep and real-time speed of the simulator nodes over ROS (run by hand; numbers in its output).

    /tmp/venv/bin/python bench/lockstep.py [--sim-seconds 3] [--realtime-seconds 5]

Lockstep: arm_node, satellite_node and contact_node, and a trivial controller client (joint PD, zero base
wrench), each in its own process; reports simulated seconds per wall second. Real time: arm_node and
satellite_node alone; the achieved step rates, the p99 period jitter of the published stamps' arrival
(receiver side), misses, and RSS per node. ``--profile`` runs the arm node under cProfile (lockstep) and prints
where its time goes.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config"
NAMES = [f"lwr_joint_{i}" for i in range(1, 8)]
HOME = np.array([0.2, -0.6, 0.3, 1.4, -0.2, -0.9, 0.1])

CONTROLLER = r'''
import sys, time
import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from geometry_msgs.msg import WrenchStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import JointState
from space_robot_control.ros_util import QOS_PUB, QOS_SUB, stamp_to_ns
HOME = np.array([0.2, -0.6, 0.3, 1.4, -0.2, -0.9, 0.1])
rclpy.init()
node = rclpy.create_node("bench_controller")
ep = node.create_publisher(JointState, "/arm/effort_cmd", QOS_PUB)
wp = node.create_publisher(WrenchStamped, "/satellite/wrench_cmd", QOS_PUB)
js, od, done = {}, set(), set()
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
    if len(done) > 100:
        done.clear()
def on_js(m):
    t = stamp_to_ns(m.header.stamp); js[t] = m; answer(t)
def on_od(m):
    t = stamp_to_ns(m.header.stamp); od.add(t); answer(t)
node.create_subscription(JointState, "/arm/joint_states", on_js, QOS_SUB)
node.create_subscription(Odometry, "/satellite/odom", on_od, QOS_SUB)
ex = SingleThreadedExecutor(); ex.add_node(node)
try:
    ex.spin()
except BaseException:
    pass
'''


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def start(module: str, config: str, *args: str, profile: str | None = None) -> subprocess.Popen:
    cmd = [sys.executable]
    if profile:
        cmd += ["-m", "cProfile", "-o", profile]
        cmd += ["-m", f"satellite_sim.{module}"]
    else:
        cmd += ["-m", f"satellite_sim.{module}"]
    cmd += ["--ros-args", "--params-file", str(CONFIG / config), *args]
    return subprocess.Popen(cmd, cwd=ROOT, env=dict(os.environ), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


def stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(2)  # SIGINT: lets cProfile write its file
    for p in procs:
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sim-seconds", type=float, default=3.0)
    ap.add_argument("--realtime-seconds", type=float, default=5.0)
    ap.add_argument("--profile", action="store_true")
    a = ap.parse_args()
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState

    from space_robot_control.ros_util import QOS_RECORD, stamp_to_ns

    rclpy.init()
    node = rclpy.create_node("bench_observer")
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    arrivals: list[tuple[int, float]] = []
    node.create_subscription(JointState, "/arm/joint_states",
                             lambda m: arrivals.append((stamp_to_ns(m.header.stamp), time.monotonic())), QOS_RECORD)

    # ---------------------------------------------------------------- lockstep
    prof = "/tmp/arm_node.prof" if a.profile else None
    procs = [start("contact_node", "contact.yaml", "-p", "use_sim_time:=true"),
             start("satellite_node", "satellite.yaml"),
             start("arm_node", "arm.yaml", profile=prof)]
    procs.append(subprocess.Popen([sys.executable, "-c", CONTROLLER], cwd=ROOT, env=dict(os.environ)))
    end = time.monotonic() + 60
    while time.monotonic() < end and not arrivals:
        ex.spin_once(timeout_sec=0.01)
    target = round(a.sim_seconds * 1e9)
    t_first = arrivals[0][1] if arrivals else time.monotonic()
    rss = {}
    while time.monotonic() < end + 120 and (not arrivals or arrivals[-1][0] < target):
        ex.spin_once(timeout_sec=0.01)
        if arrivals and not rss and arrivals[-1][0] > target // 2:
            rss = {n: rss_mb(p.pid) for n, p in zip(("contact", "satellite", "arm", "controller"), procs,
                                                     strict=True)}
    wall = arrivals[-1][1] - t_first
    sim = (arrivals[-1][0] - arrivals[0][0]) * 1e-9
    stop(procs)
    print(f"lockstep: {sim:.3f} sim s in {wall:.3f} wall s = {sim / wall:.2f}x real time "
          f"({len(arrivals)} joint states)")
    print("RSS (MB, lockstep): " + ", ".join(f"{k} {v:.0f}" for k, v in rss.items()))
    if prof:
        import pstats

        pstats.Stats(prof).sort_stats("tottime").print_stats(15)

    # ---------------------------------------------------------------- real time
    arrivals.clear()
    procs = [start("satellite_node", "satellite.yaml", "-p", "mode:=realtime", "-p", "use_sim_time:=false"),
             start("arm_node", "arm.yaml", "-p", "mode:=realtime", "-p", "wait_for:=[satellite]")]
    end = time.monotonic() + 30
    while time.monotonic() < end and not arrivals:
        ex.spin_once(timeout_sec=0.01)
    t0 = time.monotonic()
    while time.monotonic() < t0 + a.realtime_seconds + 1.0:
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


if __name__ == "__main__":
    main()
