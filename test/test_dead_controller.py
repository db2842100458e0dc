"""A controller that dies in lockstep does not freeze the emulator, and a restarted one takes over again.

The satellite and arm nodes in lockstep with the real controller node; the controller is SIGKILLed mid-run. Without
a controller the nodes would wait ``lockstep_timeout`` at every step; after ``free_float_after`` silent misses (or
once the controller's publisher has left) they free-float at full speed with zero commands, counted in
``/diagnostics``. A controller restarted with the first one's targets (its latched ``/controller/target`` and the
CoM it held) brings them back to lockstep and resumes control.
"""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest
from nodeproc import start_node, stop_node
from simnodes import CONFIG, MS, Client, LazyMessages, spin, start, stop

from satellite_sim.bag.schemas import cdr_leading_stamp_ns

pytestmark = pytest.mark.ros

# a base that drifts and spins: free floating carries the end effector away from its target, control brings it back
TWIST = "[0.02, -0.01, 0.0, 0.0, 0.0, 0.03]"


def _controller(*args: str, env: dict[str, str] | None = None):
    return start_node("space_robot_control.controller_node", CONFIG / "controller.yaml", "-p",
                      "compute_backend:=python", "-p", "telemetry_every:=1", *args, sim_time=True, env=env)


RESTART_ENV = {"FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}
"""The restarted controller without Fast DDS's shared-memory transport. The killed one's shared-memory port stays
behind (``space_robot_control.ros.dds_shm``: not removable while others map it), a new participant may be given
the same port number, and the arm and the satellite, which keep that port open by number, then write to the dead
one: in some runs the new controller never received a joint state (60 s free floating). Over UDP it is reached at
its own address. (The README's restart instructions say so.)"""


def test_a_killed_controller_does_not_freeze_lockstep_and_a_restarted_one_resumes(ros):
    from geometry_msgs.msg import PointStamped, PoseStamped
    from sensor_msgs.msg import JointState

    from space_robot_control.ros.qos import QOS_LATCHED, QOS_RECORD

    node, ex = ros
    client = Client(node, answer=False)  # an observer: joint states, odometry, diagnostics
    # the 1 kHz topics taken raw, deserialized only when read: an observer that falls more than its readers'
    # 1000-sample history behind (a deserialized message per sample, on a loaded host) loses samples
    effort: set[int] = set()
    ee, com = LazyMessages(PoseStamped), LazyMessages(PointStamped)
    target: list[PoseStamped] = []
    subs = [
        node.create_subscription(JointState, "/arm/effort_cmd", lambda raw: effort.add(cdr_leading_stamp_ns(raw)),
                                 QOS_RECORD, raw=True),
        node.create_subscription(PoseStamped, "/controller/ee_pose",
                                 lambda raw: ee.put(cdr_leading_stamp_ns(raw), raw), QOS_RECORD, raw=True),
        node.create_subscription(PointStamped, "/controller/com",
                                 lambda raw: com.put(cdr_leading_stamp_ns(raw), raw), QOS_RECORD, raw=True),
        node.create_subscription(PoseStamped, "/controller/target", target.append, QOS_LATCHED),
    ]
    sat = start("satellite_node", "satellite.yaml", "-p", f"initial_twist:={TWIST}")
    arm = start("arm_node", "arm.yaml")
    ctl = _controller()
    ctl2 = None
    try:
        # killed soon after its first step: the base still drifts and spins (the CoM loop's time constant is 1.4 s)
        assert spin(ex, 60.0, until=lambda: len(effort) > 20 and len(client.js) > 20), (len(client.js), len(effort))
        # ------------------------------------------------------------------ the controller dies
        ctl.send_signal(signal.SIGKILL)
        ctl.wait()
        wall_kill, sim_kill = time.monotonic(), max(client.js)
        assert spin(ex, 20.0, until=lambda: max(client.js) - sim_kill >= 500 * MS), max(client.js) - sim_kill
        detected = time.monotonic() - wall_kill  # 0.5 s of simulated time free floating
        spin(ex, 1.0)
        wall_free, sim_free = time.monotonic(), max(client.js)
        spin(ex, 2.0)
        free_rate = (max(client.js) - sim_free) * 1e-9 / (time.monotonic() - wall_free)  # sim s per wall s
        n = len(client.diag["arm_node"])
        spin(ex, 3.0, until=lambda: len(client.diag["arm_node"]) > n and client.last_diag("satellite_node"))
        arm_free, sat_free = client.last_diag("arm_node"), client.last_diag("satellite_node")
        # ------------------------------------------------------------------ a new controller, the same targets
        # the CoM set point is the CoM of the first computed step: the first telemetry, at most a satellite period
        # after the first (zero) answers, which wait for a base sample
        assert target and min(com) - min(effort) <= 4 * MS, ("the latched target, the CoM of the first step",
                                                             min(com), min(effort))
        p, q = target[-1].pose.position, target[-1].pose.orientation
        first_com = com[min(com)].point
        c0 = [first_com.x, first_com.y, first_com.z]  # the first controller's CoM set point: the CoM at its first step
        ctl2 = _controller("-p", f"target_position:=[{p.x!r}, {p.y!r}, {p.z!r}]",
                           "-p", f"target_orientation:=[{q.x!r}, {q.y!r}, {q.z!r}, {q.w!r}]",
                           "-p", f"com_setpoint:=[{c0[0]!r}, {c0[1]!r}, {c0[2]!r}]", env=RESTART_ENV)
        t_restart = max(client.js)

        def back_in_lockstep() -> bool:
            # 200 consecutive steps answered since the restart, up to within 50 ms of the newest joint state (the
            # newest answers may still be on their way to this observer: the new controller talks over UDP, the
            # arm's joint states come through shared memory, so "the newest joint states answered" races)
            last = max(effort, default=0)
            return (last > t_restart + 200 * MS and max(client.js) - last <= 50 * MS
                    and all(last - k * MS in effort for k in range(200)))

        if not spin(ex, 60.0, until=back_in_lockstep):
            errs = stop(sat, arm)
            raise AssertionError(f"the arm did not return to lockstep: {len(effort)} commands, the newest "
                                 f"{max(effort, default=0) * 1e-9:.3f} s, joint states to {max(client.js) * 1e-9:.3f}"
                                 f" s; arm {client.last_diag('arm_node')}; controller: {stop_node(ctl2)[1][-3000:]};"
                                 f" arm: {errs[1][-2000:]}")
        t_back = max(client.js)
        n_back = len(client.diag["arm_node"])
        # 1.5 s of simulated time under control again
        assert spin(ex, 60.0, until=lambda: max(client.js) >= t_back + 1500 * MS)
        n = len(client.diag["arm_node"])
        spin(ex, 3.0, until=lambda: len(client.diag["arm_node"]) > max(n, n_back + 1))
        # the first report after lockstep resumed, and the last: the misses of the hand-over (a controller that
        # answers one step in time, then is late on its next while it warms up) count before the first
        arm_resumed, arm_back = client.diag["arm_node"][n_back], client.last_diag("arm_node")
        alive = [proc.poll() is None for proc in (sat, arm, ctl2)]
    finally:
        errs = stop(sat, arm)
        if ctl2 is not None:
            stop_node(ctl2)
        for s in subs:
            node.destroy_subscription(s)
        client.close()
    assert all(alive), errs
    print(f"dead controller: free floating {detected:.2f} s of wall time after the kill (for 0.5 s simulated); "
          f"then {free_rate:.2f} s simulated per wall s; arm {arm_free}; satellite {sat_free}; back in lockstep "
          f"{(t_back - t_restart) * 1e-9:.3f} s simulated after the restart; then {arm_back}")
    # free floating: 0.5 s of simulated time within a few seconds of wall time (waiting at every step, 12 ms in 8 s)
    assert detected < 10.0
    assert arm_free["free_floating"] == "True" and sat_free["free_floating"] == "True", (arm_free, sat_free)
    assert int(arm_free["free_floating_steps"]) >= 500 and int(sat_free["free_floating_steps"]) >= 125
    assert int(arm_free["misses"]) <= 2 and int(sat_free["misses"]) <= 2, (arm_free, sat_free)  # one wait, not more
    # back: lockstep again, no miss since (one at most, a 0.5 s stall of a loaded host), and every step of the last
    # 1.5 s answered by the new controller
    assert arm_back["free_floating"] == "False", arm_back
    assert int(arm_back["misses"]) <= int(arm_resumed["misses"]) + 1, (arm_resumed, arm_back)
    last = max(t for t in client.js if t <= t_back + 1500 * MS)
    assert all(t in effort for t in range(t_back, last, MS))
    # control resumed toward the original target: the end effector, carried away while free floating (by up to
    # 7 cm here), is back within 5 mm after 1.5 s of simulated time (the CoM loop's time constants: 1.4, 0.17 s)
    tp = np.array([p.x, p.y, p.z])
    pos = {t: ee[t].pose.position for t in ee if t >= t_restart}
    err = {t: float(np.linalg.norm(np.array([p.x, p.y, p.z]) - tp)) for t, p in pos.items()}
    first, end = err[min(err)], err[max(err)]
    print(f"end-effector error: {first * 1e3:.2f} mm at the restart, {end * 1e3:.2f} mm 1.5 s after lockstep resumed")
    assert end < 5e-3 and end <= first + 1e-4, (first, end)
