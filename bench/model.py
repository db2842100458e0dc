"""Benchmark of ``SpaceRobotModel.state`` and of its heavy quantities (issue 2, Speed).

Run: ``python bench/model.py [--n 10000]``. Prints the median and p99 microseconds, over N random states, of
``model.state(q, v)`` (the Pinocchio passes), of each derived quantity on a fresh state, and of the whole set the
controller reads. Timings on a shared 2-core machine are noisy: compare medians and ratios, not single runs.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from space_robot_control.model import SpaceRobotModel

CONTROLLER_SET = ("com_position", "com_velocity", "momentum", "I_C_inv", "generalized_jacobian", "M_e_star_inv",
                  "ee_twist", "ee_position", "ee_rotation", "manipulability", "Ag")
QUANTITIES = ("M", "M_m_star", "p_bc", "J_v_bar", "J_w_bar", "G_r", "Gamma", "A_cb", "ee_quaternion")


def stats(samples: list[float]) -> tuple[float, float]:
    a = np.array(samples) * 1e6
    return float(np.median(a)), float(np.percentile(a, 99))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=10000)
    args = parser.parse_args()
    robot = SpaceRobotModel.default()
    rng = np.random.default_rng(0)
    states = [(robot.random_configuration(rng), rng.normal(size=robot.nv)) for _ in range(args.n)]
    clock = time.perf_counter
    rows: list[tuple[str, float, float]] = []

    samples = []
    for q, v in states:
        t0 = clock()
        robot.state(q, v)
        samples.append(clock() - t0)
    rows.append(("state(q, v) [Pinocchio passes + checks]", *stats(samples)))

    samples = []
    for q, v in states:
        t0 = clock()
        robot.state(q, v, check=False)
        samples.append(clock() - t0)
    rows.append(("state(q, v, check=False)", *stats(samples)))

    for name in QUANTITIES:
        samples = []
        for q, v in states[: max(1, args.n // 5)]:
            s = robot.state(q, v, check=False)
            t0 = clock()
            getattr(s, name)
            samples.append(clock() - t0)
        rows.append((f"  .{name} (first access, incl. what it depends on)", *stats(samples)))

    samples = []
    for q, v in states:
        t0 = clock()
        s = robot.state(q, v, check=False)
        for name in CONTROLLER_SET:
            getattr(s, name)
        samples.append(clock() - t0)
    rows.append(("state + the controller's whole set", *stats(samples)))

    print(f"{'what':60s} {'median us':>10s} {'p99 us':>10s}   (N = {args.n})")
    for name, med, p99 in rows:
        print(f"{name:60s} {med:10.1f} {p99:10.1f}")
    print("controller set:", ", ".join(CONTROLLER_SET))


if __name__ == "__main__":
    main()
