"""Benchmark: microseconds per control step of each strategy (paper Sec. IV laws), median and p99.

Run: ``/tmp/venv/bin/python bench/control.py``. Reported separately:

* ``state``: ``robot.state(q, v)`` plus the model quantities the laws read (J_m*, M_m*, M_e*^-1, J_v_bar,
  J_w_bar, p_bc, twists, quaternion): the model helper's cost, not the laws';
* ``laws``: ``controller.compute(state)`` on a state whose quantities are already evaluated (eqs. 15-27, the
  damping design, null space, saturation, Lyapunov function);
* ``total``: both, from ``(q, v)`` to commands;
* ``estimator``: ``BaseStateEstimator.add_joints`` (the 1 kHz propagation between base samples).
"""

from __future__ import annotations

import time

import numpy as np

from space_robot_control.control import STRATEGIES, WorkspaceFixationController
from space_robot_control.estimation import BaseStateEstimator
from space_robot_control.model import SpaceRobotModel

HOME = np.array([0.2, -0.6, 0.3, 1.4, -0.2, -0.9, 0.1])
N = 5000


def touch(s):
    """Evaluate every lazy model quantity the controller reads."""
    return (s.generalized_jacobian, s.M_m_star, s.M_e_star_inv, s.J_v_bar, s.J_w_bar, s.p_bc, s.ee_twist,
            s.ee_twist_internal, s.ee_quaternion)


def stats(samples):
    a = np.array(samples) * 1e6
    return f"median {np.median(a):7.1f} us   p99 {np.percentile(a, 99):7.1f} us"


def main():
    robot = SpaceRobotModel.default()
    rng = np.random.default_rng(0)
    qs = [robot.configuration(HOME + rng.normal(scale=0.05, size=7)) for _ in range(50)]
    vs = [rng.normal(scale=0.1, size=robot.nv) for _ in range(50)]
    clock = time.perf_counter
    st, tot = [], []
    for i in range(N):
        q, v = qs[i % 50], vs[i % 50]
        t0 = clock()
        s = robot.state(q, v, check=False)
        touch(s)
        st.append(clock() - t0)
    print(f"state evaluation (model.state + quantities): {stats(st)}")
    for name in STRATEGIES:
        ctl = WorkspaceFixationController(robot, strategy=name)
        states = []
        for i in range(50):
            s = robot.state(qs[i], vs[i])
            touch(s)
            states.append(s)
        ctl.compute(states[0])
        law = []
        for i in range(N):
            s = states[i % 50]
            t0 = clock()
            ctl.compute(s)
            law.append(clock() - t0)
        tot = []
        for i in range(N):
            t0 = clock()
            s = robot.state(qs[i % 50], vs[i % 50], check=False)
            ctl.compute(s)
            tot.append(clock() - t0)
        print(f"{name:17s} laws: {stats(law)}    total (q, v -> commands): {stats(tot)}")
    est = BaseStateEstimator(robot)
    q0 = robot.configuration(HOME)
    est.add_joints(0.0, q0[7:], np.zeros(7))
    est.add_base(0.0, q0[:3], q0[3:7], np.zeros(6))
    est.add_wrench(0.0, np.array([1.0, 0.0, 0.0]), np.zeros(3))
    ts = []
    for i in range(1, N):
        qd = rng.normal(scale=0.1, size=7)
        t0 = clock()
        est.add_joints(i * 1e-3, q0[7:] + 1e-4 * i, qd)
        if i % 4 == 0:
            qe, ve = est.estimate()
            est.add_base(i * 1e-3, qe[:3], qe[3:7], ve[:6])
        ts.append(clock() - t0)
    print(f"estimator add_joints (+ add_base every 4th): {stats(ts)}")


if __name__ == "__main__":
    main()
