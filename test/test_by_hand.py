"""The node suite started by hand, as the README tells a user: each node with its shipped params file only.

The facility composed (``facility_node``, its contacts in a file of the user's after the packaged one), as the
README shows it first. The same test runs the split layout (``layout="split"``), but not in the suite: run right
after the composed one in the same ROS domain, its recorder missed the new nodes' samples in some runs (likely the dead
participants of the run before were still in the discovery caches, with the same participant ids); alone it passes.

Every other test sets ``use_sim_time`` (and more) on the command line, as the experiment runner does; a user
who starts the five nodes with ``--ros-args --params-file config/<node>.yaml`` gets only what the files say.
In their default mode (lockstep) the simulator publishes ``/clock`` and every other node must run on it
(DESIGN.md "Time"): a recorder or a contact node on the wall clock writes a bag whose log times mix simulated
seconds with seconds since 1970 (seen before the files said ``use_sim_time: true``: ``space-robot info`` gave a
duration of 1.8e9 s and rates of 0.00 Hz).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from nodeproc import start_node, stop_node
from rosgraph_msgs.msg import Clock

from satellite_sim.bag.check import check_bag
from satellite_sim.bag.info import bag_info
from satellite_sim.bag.reader import read_messages
from space_robot_control.ros.clock import time_source_mismatch
from space_robot_control.ros.qos import QOS_CLOCK

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config"
NS = 1_000_000_000
CONTACT = (0.3, 0.2, 10.0)  # start (s), duration (s), force along x (N)

# node, module, arguments beyond the params file (the recorder's output; the contact of the schedule)
NODES = [
    ("recorder", "satellite_sim.recorder_node", ()),
    ("contact", "satellite_sim.contact_node", ("-p", f"contact_start:=[{CONTACT[0]}]", "-p",
                                                f"contact_duration:=[{CONTACT[1]}]", "-p",
                                                f"contact_force_x:=[{CONTACT[2]}]", "-p", "contact_force_y:=[0.0]",
                                                "-p", "contact_force_z:=[0.0]")),
    ("controller", "space_robot_control.controller_node", ()),
    ("satellite", "satellite_sim.satellite_node", ()),
    ("arm", "satellite_sim.arm_node", ()),
]


def _start(name: str, module: str, extra: tuple[str, ...], bag: Path) -> subprocess.Popen:
    if name == "facility":  # facility_node --contact config/contact.yaml CONTACTS (extra: the user's file)
        args = [sys.executable, "-m", module, "--contact", str(CONFIG / "contact.yaml"), *extra]
    else:
        args = [sys.executable, "-m", module, "--ros-args", "--params-file", str(CONFIG / f"{name}.yaml"), *extra]
    if name == "recorder":
        args += ["-p", f"output:={bag}"]
    return subprocess.Popen(args, cwd=ROOT, env=dict(os.environ), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


@pytest.mark.ros
@pytest.mark.parametrize("layout", ["composed"])  # "split" works too: the module docstring says why not here
def test_shipped_params_files_give_one_time_base(ros, tmp_path, layout):
    """Lockstep with the shipped files: every log time in the bag is simulated time, the contact where scheduled."""
    node, executor = ros
    nodes = NODES
    if layout == "composed":
        contacts = tmp_path / "my_contacts.yaml"
        contacts.write_text("/**:\n  ros__parameters:\n" + "".join(
            f"    {name}: [{value}]\n" for name, value in (("contact_start", CONTACT[0]),
                                                          ("contact_duration", CONTACT[1]),
                                                          ("contact_force_x", CONTACT[2]),
                                                          ("contact_force_y", 0.0), ("contact_force_z", 0.0))))
        # start_delay 2 s (the README's advice on a loaded machine): the recorder must match the writers the
        # facility makes at its start before the contact at 0.3 s (with 0.5 s, a loaded CI host recorded none)
        nodes = [NODES[0], NODES[2], ("facility", "satellite_sim.facility_node",
                                      (str(contacts), "--ros-args", "-p", "start_delay:=2.0"))]
    newest = [-1]
    sub = node.create_subscription(Clock, "/clock", lambda m: newest.__setitem__(
        0, m.clock.sec * NS + m.clock.nanosec), QOS_CLOCK)
    bag = tmp_path / "bag"
    # as the README says: the recorder and the controller first, the facility once they are up (it waits for the
    # controller); a node per process: the recorder and the contact node first (the arm waits only for the
    # satellite and the controller), the others once the contact's writer and the recorder's reader are in the graph
    procs = {name: _start(name, module, extra, bag) for name, module, extra in nodes[:2]}
    try:
        up = time.monotonic() + 60.0
        while layout == "split" and (
                node.count_publishers("/contact/wrench") < 1 or node.count_subscribers("/contact/wrench") < 1
                or node.count_publishers("/sim/contact_schedule") < 1) and time.monotonic() < up:
            executor.spin_once(timeout_sec=0.1)
        while layout == "composed" and (node.count_subscribers("/arm/joint_states") < 2
                                        or node.count_publishers("/controller/com") < 1) and time.monotonic() < up:
            executor.spin_once(timeout_sec=0.1)
        time.sleep(1.0)  # discovery settles: the recorder matched to the contact's (the controller's) writers
        procs.update({name: _start(name, module, extra, bag) for name, module, extra in nodes[2:]})
        deadline = time.monotonic() + 120.0
        while newest[0] < 1.0 * NS and time.monotonic() < deadline:  # 1 s simulated, however slow the machine
            executor.spin_once(timeout_sec=0.1)
            for name, p in procs.items():
                assert p.poll() is None, f"{name} exited: {p.stderr.read() if p.stderr else ''}"
        assert newest[0] >= 1.0 * NS, f"the simulation reached only {newest[0] / NS:.3f} s in 120 s"
    finally:
        node.destroy_subscription(sub)
        for name in ("arm", "facility", "satellite", "controller", "contact", "recorder"):  # the recorder last
            p = procs.get(name)
            if p is None:
                continue
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
                if name in ("arm", "facility"):
                    time.sleep(1.0)  # a user's time to reach the next terminal: longer than lockstep_timeout
    logs = {name: p.stderr.read() if p.stderr else "" for name, p in procs.items()}
    assert procs["recorder"].returncode == 0, logs["recorder"]
    # the nodes' own check of their clock (space_robot_control.ros.clock.warn_time_source, the recorder's and the
    # contact node's)
    assert not {name: log for name, log in logs.items() if "use_sim_time" in log}

    info = bag_info(bag)
    clock = [t for topic, _, t, _ in read_messages(bag, raw=True, topics=["/clock"])]
    assert clock, ("no /clock in the bag", {n: t["count"] for n, t in info["topics"].items()}, logs["recorder"][-3000:])
    t_end = max(clock)
    assert t_end >= 1.0 * NS
    late = {}
    for topic, _, t, _ in read_messages(bag, raw=True):
        if not 0 <= t <= t_end + NS // 10:  # a 1 Hz /diagnostics may trail the last step by its period only
            late.setdefault(topic, t)
    assert not late, f"log times outside the simulated 0..{t_end / NS:.3f} s: {late}"
    assert info["duration_ns"] <= t_end + NS // 10
    assert not [f for f in check_bag(bag) if f.kind == "time_base"]
    # and the whole check is clean, faults included: stopping the arm first ended the run between two steps (the
    # satellite counted no miss for a step whose joint state the arm never sent)
    from satellite_sim.cli import main

    assert main(["info", "--check", str(bag)]) == 0, logs.get("satellite", logs.get("facility", ""))[-2000:]

    # the contact node ran on /clock: its record holds the scheduled contact at the scheduled simulated time
    stamps, forces = [], []
    for _, _, _, msg in read_messages(bag, topics=["/contact/wrench"]):
        stamps.append(msg.header.stamp.sec * NS + msg.header.stamp.nanosec)
        forces.append(msg.wrench.force.x)
    start, duration, fx = CONTACT
    on = [s for s, f in zip(stamps, forces, strict=True) if f != 0.0]
    assert on, "no contact recorded"
    assert min(on) == round(start * NS) and max(on) == round((start + duration) * NS) - NS // 1000
    assert all(f == fx for f in forces if f != 0.0)


@pytest.mark.unit
def test_time_source_mismatch_rules():
    """DESIGN.md "Time": lockstep nodes on /clock, the clock master and real-time nodes on the wall clock."""
    assert time_source_mismatch(lockstep=True, use_sim_time=True) is None
    assert time_source_mismatch(lockstep=False, use_sim_time=False) is None
    assert time_source_mismatch(lockstep=True, use_sim_time=False, clock_master=True) is None
    assert time_source_mismatch(lockstep=False, use_sim_time=False, clock_master=True) is None
    assert "set use_sim_time: true" in time_source_mismatch(lockstep=True, use_sim_time=False)
    assert "stands still" in time_source_mismatch(lockstep=False, use_sim_time=True)
    for lockstep in (True, False):
        assert "clock master" in time_source_mismatch(lockstep=lockstep, use_sim_time=True, clock_master=True)


@pytest.mark.ros
def test_wall_clock_recorder_and_contact_node_warn_when_clock_is_published(ros, tmp_path):
    """A recorder or contact node left on the wall clock while /clock runs says so (once) in its log."""
    node, executor = ros
    procs = {"recorder": start_node("satellite_sim.recorder_node", CONFIG / "recorder.yaml", "-p",
                                    f"output:={tmp_path / 'bag'}", sim_time=False),
             "contact": start_node("satellite_sim.contact_node", CONFIG / "contact.yaml", sim_time=False)}
    pub = node.create_publisher(Clock, "/clock", QOS_CLOCK)
    try:
        msg = Clock()
        # until both are up (the recorder matched to this /clock writer, the contact node's schedule seen) and
        # have run their 1 Hz checks three times (at most 60 s, however slow the machine)
        t_end = time.monotonic() + 60.0
        seen = time.monotonic()
        k = 0
        while time.monotonic() < t_end:
            k += 1
            msg.clock.sec, msg.clock.nanosec = divmod(k * 10_000_000, NS)
            pub.publish(msg)
            executor.spin_once(timeout_sec=0.01)
            if pub.get_subscription_count() < 1 or node.count_publishers("/sim/contact_schedule") < 1:
                seen = time.monotonic()
            elif time.monotonic() - seen > 3.5:
                break
    finally:
        node.destroy_publisher(pub)
        logs = {name: stop_node(p) for name, p in procs.items()}
    assert logs["recorder"][1].count("recording /clock with use_sim_time false") == 1
    assert logs["contact"][1].count("/clock is published (a lockstep simulation)") == 1
