"""A controller that dies in lockstep does not freeze the emulator, and a restarted one takes over again.

The satellite and arm nodes in lockstep with the real controller node, composed in one process (the runner's
default; ``_facility`` starts them apart too); the controller is SIGKILLed within its first steps, while the base
still drifts and spins. Without a controller the nodes would wait ``lockstep_timeout`` at every step; after
``free_float_after`` silent misses (or once the controller's publisher has left) they free-float at full speed with
zero commands, counted in ``/diagnostics``. A controller restarted with the first one's targets (its latched
``/controller/target`` and the CoM it held) brings them back to lockstep and resumes control.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from nodeproc import start_node, stop_node
from simnodes import CONFIG, MS, ROOT, Client, LazyMessages, spin, start, stop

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


OBSERVED = ("-p", "min_state_subscribers:=2", "-p", "start_delay:=2.0")
"""The run starts once this test's observer reads the joint states too (with the controller), and 2 s later (its
reader may match a moment after the facility's writer has): it sees every step from t = 0, so the controller is
killed within its first steps, while the base still drifts and spins."""


SLOW_COM = ("-p", "k_c:=7.0", "-p", "d_c:=10.8")
"""The first controller's CoM loop a hundred times slower (eq. 19; the defaults 700 N/m, 1080 N s/m damp the base's
drift within ~0.15 s): the base still drifts when the kill lands, however late a loaded host lets this observer see
the run start. The restarted controller has the defaults (what it is given of the first is the targets)."""


def _facility(layout: str, tmp_path) -> list[subprocess.Popen]:
    """The facility with the drifting base: the satellite and arm nodes apart, or composed in one process."""
    if layout == "split":
        return [start("satellite_node", "satellite.yaml", "-p", f"initial_twist:={TWIST}"),
                start("arm_node", "arm.yaml", *OBSERVED)]
    satellite = tmp_path / "satellite.yaml"  # the facility's --ros-args would reach all three of its nodes
    satellite.write_text((CONFIG / "satellite.yaml").read_text() + f"\n/satellite_node:\n  ros__parameters:\n"
                         f"    initial_twist: {TWIST}\n")
    return [subprocess.Popen([sys.executable, "-m", "satellite_sim.facility_node", "--satellite",
                              str(satellite), "--ros-args", *OBSERVED], cwd=ROOT, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)]


def _base_position(client: Client, t_ns: int) -> np.ndarray:
    """The base position of the odometry sample nearest ``t_ns`` (world frame, m), one within a satellite period."""
    t = min(client.odom, key=lambda k: abs(k - t_ns))
    assert abs(t - t_ns) <= 4 * MS, f"no odometry observed near {t_ns * 1e-9:.3f} s (nearest {t * 1e-9:.3f} s)"
    p = client.odom[t].pose.pose.position
    return np.array([p.x, p.y, p.z])


def _free_floating_span(effort: set[int]) -> tuple[int, int]:
    """The longest stretch of simulated time without a command (ns, its first and last commanded steps).

    The time the facility free-floated between the two controllers, from the stamps of their commands: what this
    observer sees when the run is over, whenever it heard them (its view of the kill and the restart as they
    happen lags on a loaded host).
    """
    stamps = np.array(sorted(effort))
    i = int(np.argmax(np.diff(stamps)))
    return int(stamps[i]), int(stamps[i + 1])


# The composed facility, the runner's default. ("split" runs too: on a loaded CI host its arm once lost the satellite
# node for the 2 s coupling_timeout while free floating, and the restarted control then missed 5 mm; issue 22's note.)
@pytest.mark.parametrize("layout", ["composed"])
def test_a_killed_controller_does_not_freeze_lockstep_and_a_restarted_one_resumes(ros, layout, tmp_path):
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
    # the controller first, matched to this observer, then the facility, which starts the run once both read its
    # joint states: the observer sees the first controller's first commands and telemetry
    ctl = _controller(*SLOW_COM)
    facility: list = []
    ctl2 = None
    try:
        assert spin(ex, 30.0, until=lambda: all(s.get_publisher_count() > 0 for s in subs[:3])), "no controller"
        spin(ex, 2.0)  # (this side has matched the controller's writers; they may match this reader a moment later)
        facility = _facility(layout, tmp_path)
        # killed soon after its first step: the base still drifts and spins (the CoM loop's time constant is 1.4 s)
        # (lockstep: a joint state past the 20th is the controller's 20th answer; the observer's effort readers may
        # lag on a loaded host, and the kill is to land while the base still drifts)
        assert spin(ex, 60.0, until=lambda: len(client.js) > 20), (len(client.js), len(effort))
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
            errs = stop(*facility)
            raise AssertionError(f"the arm did not return to lockstep: {len(effort)} commands, the newest "
                                 f"{max(effort, default=0) * 1e-9:.3f} s, joint states to {max(client.js) * 1e-9:.3f}"
                                 f" s; arm {client.last_diag('arm_node')}; controller: {stop_node(ctl2)[1][-3000:]};"
                                 f" facility: {errs[-1][-2000:]}")
        t_back = max(client.js)
        n_back = len(client.diag["arm_node"])
        # 1.5 s of simulated time under control again
        assert spin(ex, 60.0, until=lambda: max(client.js) >= t_back + 1500 * MS)
        n = len(client.diag["arm_node"])
        spin(ex, 3.0, until=lambda: len(client.diag["arm_node"]) > max(n, n_back + 1))
        # the first report after lockstep resumed, and the last: the misses of the hand-over (a controller that
        # answers one step in time, then is late on its next while it warms up) count before the first
        arm_resumed, arm_back = client.diag["arm_node"][n_back], client.last_diag("arm_node")
        alive = [proc.poll() is None for proc in (*facility, ctl2)]
    finally:
        errs = stop(*facility)
        if ctl2 is not None:
            stop_node(ctl2)
        for s in subs:
            node.destroy_subscription(s)
        client.close()
    assert all(alive), errs
    print(f"dead controller ({layout}): killed at {sim_kill * 1e-9:.3f} s simulated; free floating {detected:.2f} s "
          "of wall time after the kill (for 0.5 s simulated); "
          f"then {free_rate:.2f} s simulated per wall s; arm {arm_free}; satellite {sat_free}; back in lockstep "
          f"{(t_back - t_restart) * 1e-9:.3f} s simulated after the restart; then {arm_back}")
    # free floating: 0.5 s of simulated time within a few seconds of wall time (waiting at every step, 12 ms in 8 s)
    assert detected < 10.0
    assert arm_free["free_floating"] == "True" and sat_free["free_floating"] == "True", (arm_free, sat_free)
    assert int(arm_free["free_floating_steps"]) >= 500 and int(sat_free["free_floating_steps"]) >= 125
    assert int(arm_free["misses"]) <= 2 and int(sat_free["misses"]) <= 2, (arm_free, sat_free)  # one wait, not more
    # back: lockstep again, and the facility's own count says every step of the last 1.5 s was answered by the new
    # controller: no step free floating since, no miss (one at most, a 0.5 s stall of a loaded host). (This
    # observer's view of the commands is not the test: on a loaded host it may lose a sample the arm received.)
    assert arm_back["free_floating"] == "False", arm_back
    assert arm_back["free_floating_steps"] == arm_resumed["free_floating_steps"], (arm_resumed, arm_back)
    assert int(arm_back["misses"]) <= int(arm_resumed["misses"]) + 1, (arm_resumed, arm_back)
    assert int(arm_back["steps"]) > int(arm_resumed["steps"]), (arm_resumed, arm_back)
    # control resumed toward the original target: the end effector, carried away with the base while free floating
    # (3-11 cm), is back within 5 mm after 1.5 s of simulated time (the CoM loop's time constants: 1.4, 0.17 s).
    # Its error at the restart is not measurable here: the new controller talks over UDP and this observer may hear
    # its first telemetry only after it has brought the end effector back
    tp = np.array([p.x, p.y, p.z])
    pos = {t: ee[t].pose.position for t in ee if t > t_restart}
    err = {t: float(np.linalg.norm(np.array([p.x, p.y, p.z]) - tp)) for t, p in pos.items()}
    first, end = err[min(err)], err[max(err)]
    # not a vacuous check: free floating carried the base (and so the end effector) centimetres away
    t_dead, t_alive = _free_floating_span(effort)  # the last command of the first controller, the first of the next
    assert t_alive - t_dead >= 500 * MS, (t_dead, t_alive)
    drift = np.linalg.norm(_base_position(client, t_alive) - _base_position(client, t_dead))
    print(f"free floating from {t_dead * 1e-9:.3f} to {t_alive * 1e-9:.3f} s simulated; base drift "
          f"{drift * 1e3:.1f} mm; end-effector error {first * 1e3:.2f} mm at the new controller's first telemetry, "
          f"{end * 1e3:.2f} mm 1.5 s after lockstep resumed")
    assert drift > 1e-2, f"the base drifted {drift * 1e3:.2f} mm while free floating: the controller was killed late"
    assert end < 5e-3, (first, end)
