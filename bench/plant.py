"""Benchmark of the offline plants: simulated seconds per wall second, per-part step cost, a profile.

Run: ``/tmp/venv/bin/python bench/plant.py [--seconds 5]``. Measures, on the 10 s-style scenario of the tests
(3-D pose, PD joint motion, base damping, 20 N s contact impulse):

* the offline :class:`SplitPlant` (ideal and with ``FacilityEffects.facility()``) and the :class:`ReferencePlant`,
  in simulated seconds per wall second (the loop includes the trivial PD controller, as a user's loop would);
* median / p99 microseconds of ``ArmPart.step`` and ``SatellitePart.advance + command`` (per call);
* a cProfile summary of the split plant run (top functions by own time).
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import time

import numpy as np
import pinocchio as pin

from satellite_sim.effects import FacilityEffects
from satellite_sim.plant import SplitPlant
from satellite_sim.reference import ReferencePlant
from space_robot_control.model import SpaceRobotModel

HOME = np.array([0.2, -0.6, 0.3, 1.4, -0.2, -0.9, 0.1])
AMP = 0.5 * np.array([0.6, 0.5, 0.6, 0.5, 0.7, 0.6, 0.8])
OMEGA = np.array([1.3, 1.7, 2.1, 2.9, 3.3, 4.1, 5.0])
KP = np.array([300.0, 300.0, 200.0, 200.0, 100.0, 50.0, 50.0])
KD = 0.1 * KP
PUSH = np.array([40.0, 0.0, 0.0, 0.0, 0.0, 0.0])


def start(robot: SpaceRobotModel) -> np.ndarray:
    quat = pin.Quaternion(pin.rpy.rpyToMatrix(0.3, -0.2, 0.5)).coeffs()
    return robot.configuration(HOME, np.array([0.1, 0.2, 0.3]), quat)


def run_split(robot: SpaceRobotModel, seconds: float, effects: FacilityEffects | None = None) -> float:
    sp = SplitPlant(robot, start(robot), effects=effects)
    wb = np.zeros(6)
    n = round(seconds * 1000)
    t0 = time.perf_counter()
    for k in range(n):
        t = k * 1e-3
        if k % 4 == 0:
            tw = sp.odometry.twist
            wb = np.concatenate([-50.0 * tw[:3], -20.0 * tw[3:]])
        js = sp.joint_state
        tau = KP * (HOME + AMP * np.sin(OMEGA * t) - js.position) + KD * (AMP * OMEGA * np.cos(OMEGA * t) - js.velocity)
        sp.step(tau, wb, PUSH if 2.0 <= t % 5.0 < 2.5 else None)
    return time.perf_counter() - t0


def run_reference(robot: SpaceRobotModel, seconds: float) -> float:
    ref = ReferencePlant(robot, 1e-3, start(robot))
    wb = np.zeros(6)
    n = round(seconds * 1000)
    t0 = time.perf_counter()
    for k in range(n):
        t = k * 1e-3
        if k % 4 == 0:
            v = ref.v
            wb = np.concatenate([-50.0 * v[:3], -20.0 * v[3:6]])
        q, v = ref.q, ref.v
        tau = KP * (HOME + AMP * np.sin(OMEGA * t) - q[7:]) + KD * (AMP * OMEGA * np.cos(OMEGA * t) - v[6:])
        ref.step(tau, wb, PUSH if 2.0 <= t % 5.0 < 2.5 else None)
    return time.perf_counter() - t0


def part_timings(robot: SpaceRobotModel, seconds: float) -> dict[str, np.ndarray]:
    """Per-call wall time (us) of each part, stepping the parts by hand exactly as SplitPlant does."""
    sp = SplitPlant(robot, start(robot))
    arm, sat = sp.arm, sp.satellite
    ta, ta_c, ts = [], [], []
    wb = np.zeros(6)
    for k in range(round(seconds * 1000)):
        t = k * 1e-3
        contact = PUSH if 2.0 <= t % 5.0 < 2.5 else None
        tau = KP * (HOME + AMP * np.sin(OMEGA * t) - arm.q[7:]) + KD * (AMP * OMEGA * np.cos(OMEGA * t) - arm.v[6:])
        if k % 4 == 0:
            c0 = time.perf_counter()
            msg = sat.command(wb)
            c1 = time.perf_counter()
            arm.receive(msg)
            c2 = time.perf_counter()
            ts.append(c1 - c0)
            ta_c.append(c2 - c1)
        a0 = time.perf_counter()
        out = arm.step(tau, contact)
        a1 = time.perf_counter()
        (ta if contact is None else ta_c).append(a1 - a0)
        sat.receive(out)
        if k % 4 == 3:
            s0 = time.perf_counter()
            od = sat.advance()
            ts[-1] += time.perf_counter() - s0
            wb = np.concatenate([-50.0 * od.twist[:3], -20.0 * od.twist[3:]])
    return {"arm.step (no contact)": np.array(ta) * 1e6, "arm.step (contact) + arm.receive": np.array(ta_c) * 1e6,
            "satellite.command + advance": np.array(ts) * 1e6}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per run")
    args = parser.parse_args()
    robot = SpaceRobotModel.default()
    s = args.seconds
    run_split(robot, 0.2)  # warm up
    for name, fn in (
        ("split plant (ideal)", lambda: run_split(robot, s)),
        ("split plant (facility effects)", lambda: run_split(robot, s, FacilityEffects.facility())),
        ("reference plant", lambda: run_reference(robot, s)),
    ):
        wall = min(fn() for _ in range(2))
        print(f"{name:34s} {s / wall:6.1f} x real time  ({wall / s * 1e3:6.1f} us per simulated ms, controller incl.)")
    for name, us in part_timings(robot, s).items():
        print(f"{name:34s} median {np.median(us):6.1f} us  p99 {np.percentile(us, 99):6.1f} us  (n={us.size})")
    prof = cProfile.Profile()
    prof.enable()
    run_split(robot, min(s, 2.0))
    prof.disable()
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(14)
    print("\ncProfile of the split plant run, top functions by own time:")
    print("\n".join(line for line in out.getvalue().splitlines() if line.strip())[:4000])


if __name__ == "__main__":
    main()
