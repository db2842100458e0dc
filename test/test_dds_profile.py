"""The project's Fast DDS profile (``config/fastdds.xml``) does what its comments say, in the processes that load it.

Its 100 ms heartbeat is tested by the stop of a node (``test_shutdown_flush.py``). Here: ``nackSupressionDuration``.
With Fast DDS's default (0) every reliable write arms the writer's NACK-suppression timer anew, and arming it wakes
Fast DDS's event thread (``dds.ev``): two to two and a half context switches of that thread per message on this
machine (``python bench/dds.py --wakes``), a cost every node of the lockstep suite paid with each of its messages.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

from space_robot_control.paths import DDS_PROFILE_ENV, find_config_file

READER = r'''
import sys, time
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
rclpy.init()
node = rclpy.create_node("profile_test_reader")
got = [0]
node.create_subscription(JointState, "/profile_test", lambda _m: got.__setitem__(0, got[0] + 1),
                         QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE), raw=True)
end = time.monotonic() + float(sys.argv[1])
while time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.05)
'''

PUBLISHER = r'''
import time
from pathlib import Path
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState

def event_thread_switches() -> int:
    total = 0
    for task in Path("/proc/self/task").iterdir():
        if task.joinpath("comm").read_text().startswith("dds.ev"):
            total += int(task.joinpath("status").read_text().split("voluntary_ctxt_switches:")[1].split()[0])
    return total

rclpy.init()
node = rclpy.create_node("profile_test_publisher")
pub = node.create_publisher(JointState, "/profile_test", QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
end = time.monotonic() + 30.0
while pub.get_subscription_count() < 1:
    assert time.monotonic() < end, "no reader matched"
    time.sleep(0.05)
time.sleep(0.3)
data = serialize_message(JointState(position=[0.1] * 7, velocity=[0.2] * 7, effort=[0.3] * 7))
n = 500
before, t0 = event_thread_switches(), time.monotonic()
for _ in range(n):
    pub.publish(data)
    time.sleep(0.001)
print(f"SWITCHES {event_thread_switches() - before} MESSAGES {n} SECONDS {time.monotonic() - t0:.4f}", flush=True)
'''


def _publish_and_count(profile: str) -> tuple[int, int, float]:
    """(event-thread context switches, messages, seconds) of reliable publishes from a fresh process loading
    ``profile``, 1 ms apart, to one reader process."""
    env = dict(os.environ, **{DDS_PROFILE_ENV: profile})
    reader = subprocess.Popen([sys.executable, "-c", READER, "40"], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        out = subprocess.run([sys.executable, "-c", PUBLISHER], env=env, capture_output=True, text=True,
                             timeout=120)
    finally:
        reader.kill()
        reader.wait()
    found = re.findall(r"SWITCHES (\d+) MESSAGES (\d+) SECONDS ([0-9.]+)", out.stdout)
    assert out.returncode == 0 and found, (out.returncode, out.stdout[-2000:], out.stderr[-2000:])
    switches, messages, seconds = found[-1]
    return int(switches), int(messages), float(seconds)


def test_a_reliable_publish_does_not_wake_the_event_thread_each_time(tmp_path: Path) -> None:
    """500 reliable publishes 1 ms apart to one reader process. With the project's profile the timer is armed at
    most once per 20 ms, so the event thread switches a few times per 20 ms of publishing, however the machine
    paces the loop (the bound below allows 3 switches per 20 ms and per 100 ms heartbeat, and 20 more; measured
    0.16-0.19 switches per message, about 90 in 0.6-1 s). With the same profile but Fast DDS's default
    suppression (0) each write arms it: measured 2.1-2.5 per message. That second run is what makes the first
    mean something: the element, not the load of the machine, makes the difference."""
    project = str(find_config_file("fastdds.xml"))
    text = Path(project).read_text()
    without, n = re.subn(r"\s*<nackSupressionDuration>.*?</nackSupressionDuration>", "", text, flags=re.S)
    assert n == 1, f"{project}: expected one nackSupressionDuration element, found {n}"
    default = tmp_path / "fastdds_default_nack_suppression.xml"
    default.write_text(without)
    switches, messages, seconds = _publish_and_count(project)
    base_switches, base_messages, base_seconds = _publish_and_count(str(default))
    report = (switches, messages, seconds, base_switches, base_messages, base_seconds)
    assert switches <= 3 * (seconds / 0.020 + seconds / 0.100) + 20, report
    assert base_switches >= 0.5 * base_messages, report
    assert base_switches / base_messages >= 2.0 * switches / messages, report
