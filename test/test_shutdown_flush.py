"""A node stopped with SIGINT first lets its reliable readers acknowledge what it published (ros_util.run_node).

The failure it prevents: the experiment runner stops the arm node (the clock master) at the end of a run, then
the recorder. A recorder a few ms behind on a loaded machine had not yet received the last joint states when the
arm node's process, and its DDS writer with the samples in flight, went away: a lockstep bag of quick.yaml ended
40 ms early. Here the reader is a process of its own, frozen with SIGSTOP, so its DDS threads cannot acknowledge
anything; the arm node gets SIGINT while the reader is frozen, and the reader is let go 0.5 s later. Measured
without the flush: the reader never gets the last 300 ms of joint states (the whole time it was frozen).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager

from nodeproc import ROOT, start_node, stop_node

CONFIG = ROOT / "config"

READER = r'''
import json, signal, sys, time
import rclpy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState
from space_robot_control.ros_util import QOS_RECORD, LeanExecutor

rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
stop = []
signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
node = rclpy.create_node("flush_reader")
stamps = []
node.create_subscription(JointState, "/arm/joint_states",
                         lambda m: stamps.append(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec), QOS_RECORD)
ex = LeanExecutor()
ex.add_node(node)
while not stop and len(stamps) < 500:
    ex.spin_once(0.05)
print("receiving", flush=True)
while not stop:
    ex.spin_once(0.05)
end = time.monotonic() + 1.0  # take what is still queued
while time.monotonic() < end:
    ex.spin_once(0.05)
print(json.dumps(stamps), flush=True)
'''


@contextmanager
def frozen_reader_setup() -> Iterator[tuple[subprocess.Popen, subprocess.Popen]]:
    """The reader process (receiving) and the satellite + arm nodes in real time; ``(reader, arm)``. Cleans up."""
    reader = subprocess.Popen([sys.executable, "-c", READER], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    procs = [start_node("satellite_sim.satellite_node", CONFIG / "satellite.yaml", "-p", "mode:=realtime",
                        sim_time=False),
             start_node("satellite_sim.arm_node", CONFIG / "arm.yaml", "-p", "mode:=realtime",
                        "-p", "wait_for:=[satellite]", sim_time=False)]
    try:
        assert reader.stdout is not None
        assert reader.stdout.readline().strip() == "receiving"  # 500 joint states arrived: matched and running
        yield reader, procs[1]
    finally:
        reader.send_signal(signal.SIGCONT)
        reader.kill()
        reader.wait()
        for p in procs:
            stop_node(p)


def test_sigint_waits_for_a_frozen_reader_to_acknowledge():
    with frozen_reader_setup() as (reader, arm):
        reader.send_signal(signal.SIGSTOP)
        t_freeze = time.time_ns()
        time.sleep(0.3)  # the arm publishes ~300 joint states the frozen reader does not acknowledge
        t_signal = time.time_ns()
        arm.send_signal(signal.SIGINT)
        time.sleep(0.5)
        assert arm.poll() is None, "the arm node exited with samples unacknowledged"
        reader.send_signal(signal.SIGCONT)
        code = arm.wait(timeout=10)
        t_exit = time.time_ns()
        err = arm.stderr.read() if arm.stderr else ""
        reader.send_signal(signal.SIGTERM)
        stamps = json.loads(reader.stdout.readline())
    assert code == 0, err[-2000:]
    assert "not acknowledged" not in err, err[-2000:]
    # real time: stamps are the system clock on the 1 ms grid, each step once
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    # what the arm published while the reader was frozen reached it: without the flush none of it does (measured:
    # the last stamp received is the one at the freeze). The arm publishes no joint state for a step it is late
    # for, and a loaded machine makes it late often, so the check is on the last stamp, not on a count: it must
    # lie in the second half of the frozen window or later (and not after the arm's exit)
    assert stamps[-1] >= t_freeze + (t_signal - t_freeze) // 2, ((stamps[-1] - t_signal) / 1e6, err[-2000:])
    assert stamps[-1] <= t_exit


def test_a_second_sigint_cuts_the_wait_short():
    """With the reader frozen for good, a second SIGINT ends the wait at once (else it lasts FLUSH_TIMEOUT, 5 s)."""
    with frozen_reader_setup() as (reader, arm):
        reader.send_signal(signal.SIGSTOP)
        time.sleep(0.2)
        arm.send_signal(signal.SIGINT)
        time.sleep(0.3)
        assert arm.poll() is None, "the arm node did not wait for the frozen reader"
        t_second = time.monotonic()
        arm.send_signal(signal.SIGINT)
        code = arm.wait(timeout=10)
        after_second = time.monotonic() - t_second
    assert code == 0
    # the flush had 4.7 s left; the exit itself (destroying the node, rclpy shutdown) takes a few 100 ms
    assert after_second < 1.2, after_second


BUSY_NODE = r'''
import sys
from rclpy.node import Node
from space_robot_control.ros_util import run_node

class Busy(Node):
    def __init__(self):
        super().__init__("busy_ok_loop")

    def run(self):
        print("running", flush=True)
        while self.context.ok():  # the main thread is inside Context.ok() (holding its lock) most of the time
            pass

sys.exit(run_node(Busy, sys.argv))
'''


def test_sigint_inside_context_ok_does_not_hang():
    """The stop handler runs between two Python steps, often inside ``Context.ok()``, which holds the lock that
    ``try_shutdown`` takes: calling it from the handler hung the node for good (seen in CI). Each of these nodes
    spends its time in ``ok()``; each must exit promptly on SIGINT."""
    for _ in range(5):
        proc = subprocess.Popen([sys.executable, "-c", BUSY_NODE], cwd=ROOT, stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout is not None
            assert proc.stdout.readline().strip() == "running"
            time.sleep(0.2)
            proc.send_signal(signal.SIGINT)
            assert proc.wait(timeout=10) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
