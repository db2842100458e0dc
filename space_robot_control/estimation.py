"""Base-state propagation between 250 Hz base updates by momentum conservation.

Giordano et al., "Workspace fixation for free-floating space robot operations": the CoM and momentum laws (19),
(20) need ``v_c = h_t / m`` and ``h_r`` (eqs. 5, 9), i.e. the base twist together with the joint rates. The base
state (``/satellite/odom``) arrives at 250 Hz, the joints at 1 kHz. Combining a base twist up to 3 ms old with
fresh joint velocities gives a momentum that the system does not have (the base reacts to the arm within those
3 ms), and the CoM law turns it into false thrust (``d_c = 1080 N s/m`` times the false ``v_c``).

The estimator instead propagates what is conserved. At a base sample (stamp ``t_b``, with the joint sample of
the same stamp) it computes the total momentum about the *world origin* with world axes,
``h_O = [h_t; h_r + p_c x h_t]``. Between base samples ``h_O`` changes only by the external wrench; the
controller knows only the base wrench it commanded (the contact wrench is unknown to it), so

    d h_t / dt = R_wb f_b,        d h_O,r / dt = p_b x (R_wb f_b) + R_wb tau_b          (world axes)

is integrated with the recorded base-wrench history (trapezoidal over each joint interval). At every joint
sample the base twist is then the one that, with the fresh joint rates, gives exactly that momentum:

    A_g,b(q) nu_b = [h_t; h_O,r - p_c x h_t] - A_g,m(q) qdot            (A_g: centroidal momentum matrix)

and the base pose is integrated on SE(3) with ``pin.integrate`` (Heun: predict with the old twist, solve the
twist at the predicted pose, correct with the mean twist, solve again), so the returned ``(q, v)`` reproduce
the propagated momentum exactly (to round-off) and the base pose to O(dt^3) per step. An unknown contact
between two base samples is seen only at the next base sample (at most 4 ms later), as for any estimator.

Times are in seconds (the message stamps). The wrench history must be what the plant *applies*: if the
satellite holds each command for its 4 ms step, record only the commands it takes.
"""

from __future__ import annotations

import bisect
import itertools
from collections import deque

import numpy as np
import pinocchio as pin

from space_robot_control.control import cross3
from space_robot_control.model import SpaceRobotModel


class BaseStateEstimator:
    """Propagates the base pose and twist between base samples with momentum conservation.

    Feed it :meth:`add_joints` (1 kHz), :meth:`add_base` (250 Hz) and :meth:`add_wrench` (each applied base
    wrench with the time from which it is applied); read :meth:`estimate` for the ``(q, v)`` at the newest
    joint sample. Private Pinocchio data, so it does not disturb other users of ``robot.data``.
    """

    def __init__(self, robot: SpaceRobotModel, history: int = 64, stamp_tolerance: float = 2.5e-4) -> None:
        """Keep ``history`` joint samples and wrenches (covers late base samples).

        ``stamp_tolerance`` (s): how close a joint stamp must be to a base stamp to count as simultaneous.
        """
        if history < 2:
            raise ValueError(f"history must be >= 2, got {history}")
        self.robot = robot
        self.model = robot.model
        self.data = robot.model.createData()
        self.n = robot.n
        self.tolerance = float(stamp_tolerance)
        self._joints: deque[tuple[float, np.ndarray, np.ndarray]] = deque(maxlen=history)
        self._wt: list[float] = []
        self._ww: list[np.ndarray] = []
        self._history = history
        self._pending: tuple[float, np.ndarray, np.ndarray] | None = None
        self._t: float | None = None
        self._q: np.ndarray | None = None
        self._v: np.ndarray | None = None
        self._h: np.ndarray | None = None
        self.unmatched_base_samples = 0
        """Base samples anchored to a joint sample more than ``stamp_tolerance`` away (counted, still used)."""

    # ------------------------------------------------------------------ inputs
    def add_wrench(self, t: float, f_b: np.ndarray, tau_b: np.ndarray) -> None:
        """Record that the base wrench ``[f_b; tau_b]`` (``base_link``, N, N m) is applied from time ``t`` on."""
        w = np.concatenate((np.asarray(f_b, dtype=float), np.asarray(tau_b, dtype=float)))
        if w.shape != (6,) or not np.all(np.isfinite(w)):
            raise ValueError(f"base wrench must be 3 + 3 finite numbers, got {f_b!r}, {tau_b!r}")
        t = float(t)
        if self._wt and t < self._wt[-1]:
            raise ValueError(f"wrench time {t} is older than the last one {self._wt[-1]}")
        if self._wt and t == self._wt[-1]:
            self._ww[-1] = w
        else:
            self._wt.append(t)
            self._ww.append(w)
        if len(self._wt) > self._history:
            del self._wt[0], self._ww[0]

    def add_joints(self, t: float, q_joints: np.ndarray, qdot_joints: np.ndarray) -> None:
        """A joint sample (rad, rad/s) stamped ``t``; propagates the estimate to it."""
        qj = np.asarray(q_joints, dtype=float)
        vj = np.asarray(qdot_joints, dtype=float)
        if qj.shape != (self.n,) or vj.shape != (self.n,) or not (np.all(np.isfinite(qj)) and np.all(np.isfinite(vj))):
            raise ValueError(f"joint sample must be {self.n} finite positions and {self.n} finite velocities")
        t = float(t)
        if self._joints and t <= self._joints[-1][0]:
            raise ValueError(f"joint stamp {t} is not newer than the last one {self._joints[-1][0]}")
        self._joints.append((t, qj.copy(), vj.copy()))
        if self._pending is not None and t >= self._pending[0] - self.tolerance:
            self._anchor()
        elif self._t is not None:
            self._propagate_to(t, qj, vj)

    def add_base(self, t: float, position: np.ndarray, quaternion_xyzw: np.ndarray, twist: np.ndarray) -> None:
        """A base sample stamped ``t``: position (world, m), attitude (x, y, z, w), body twist ``[v_b; w_b]``."""
        p = np.asarray(position, dtype=float)
        quat = np.asarray(quaternion_xyzw, dtype=float)
        tw = np.asarray(twist, dtype=float)
        if p.shape != (3,) or quat.shape != (4,) or tw.shape != (6,):
            raise ValueError("base sample needs position (3), quaternion (4) and twist (6)")
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(quat)) and np.all(np.isfinite(tw))):
            raise ValueError("base sample has non-finite entries")
        norm = float(np.linalg.norm(quat))
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"base quaternion must be unit, its norm is {norm:.6g}")
        self._pending = (float(t), np.concatenate((p, quat / norm)), tw.copy())
        if self._joints and self._joints[-1][0] >= float(t) - self.tolerance:
            self._anchor()

    # ------------------------------------------------------------------ output
    @property
    def ready(self) -> bool:
        """True once a base sample has been anchored to a joint sample."""
        return self._t is not None

    @property
    def time(self) -> float | None:
        """Stamp (s) of the current estimate (the newest joint sample), or ``None``."""
        return self._t

    def estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """``(q, v)`` at :attr:`time`: base pose and twist propagated, joints as sampled (copies)."""
        if self._q is None or self._v is None:
            raise RuntimeError("no estimate yet: needs a base sample and a joint sample")
        return self._q.copy(), self._v.copy()

    @property
    def momentum_origin(self) -> np.ndarray | None:
        """The propagated momentum about the world origin, world axes ``[h_t; h_O,r]`` (N s, N m s)."""
        return None if self._h is None else self._h.copy()

    # ------------------------------------------------------------------ internals
    def _anchor(self) -> None:
        assert self._pending is not None
        tb, base_q, base_v = self._pending
        self._pending = None
        stamps = [s[0] for s in self._joints]
        i = min(range(len(stamps)), key=lambda k: abs(stamps[k] - tb))
        if abs(stamps[i] - tb) > self.tolerance:
            self.unmatched_base_samples += 1
        t0, qj, vj = self._joints[i]
        q = np.concatenate((base_q, qj))
        v = np.concatenate((base_v, vj))
        pin.ccrba(self.model, self.data, q, v)
        hg = self.data.hg.vector
        com = self.data.com[0]
        h = hg.copy()
        h[3:] += cross3(com, hg[:3])
        self._t, self._q, self._v, self._h = t0, q, v, h
        for k in range(i + 1, len(self._joints)):
            tk, qk, vk = self._joints[k]
            self._propagate_to(tk, qk, vk)

    def _wrench_at(self, t: float) -> np.ndarray | None:
        i = bisect.bisect_right(self._wt, t) - 1
        return None if i < 0 else self._ww[i]

    def _world_wrench(self, q: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Base wrench ``w`` (base_link, at the base origin) as force and moment about the world origin."""
        rot = pin.Quaternion(q[3:7]).toRotationMatrix()
        f = rot @ w[:3]
        out = np.empty(6)
        out[:3] = f
        out[3:] = cross3(q[:3], f) + rot @ w[3:]
        return out

    def _impulse(self, t0: float, t1: float, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
        """World-origin impulse of the recorded base wrench over ``[t0, t1)``, pose linear in time (trapezoid)."""
        total = np.zeros(6)
        cuts = [t0] + [t for t in self._wt if t0 < t < t1] + [t1]
        dt = t1 - t0
        for a, b in itertools.pairwise(cuts):
            w = self._wrench_at(a)
            if w is None or not np.any(w):
                continue
            # the pose at a and b by linear interpolation in the chart (q0 -> q1); orders beyond dt^2 ignored
            qa = pin.interpolate(self.model, q0, q1, (a - t0) / dt)
            qb = pin.interpolate(self.model, q0, q1, (b - t0) / dt)
            total += 0.5 * (b - a) * (self._world_wrench(qa, w) + self._world_wrench(qb, w))
        return total

    def _solve_twist(self, q: np.ndarray, vj: np.ndarray, h: np.ndarray) -> np.ndarray:
        """The base twist for which ``(q, [nu_b; vj])`` has the world-origin momentum ``h``."""
        ag = pin.computeCentroidalMap(self.model, self.data, q)
        com = self.data.com[0]  # updated by computeCentroidalMap
        hg = h.copy()
        hg[3:] -= cross3(com, h[:3])
        rhs = hg - ag[:, 6:] @ vj
        v = np.empty(6 + self.n)
        v[:6] = np.linalg.solve(ag[:, :6], rhs)
        v[6:] = vj
        return v

    def _propagate_to(self, t1: float, qj1: np.ndarray, vj1: np.ndarray) -> None:
        assert self._q is not None and self._v is not None and self._h is not None and self._t is not None
        t0, q0, v0, h0 = self._t, self._q, self._v, self._h
        dt = t1 - t0
        if dt <= 0.0:
            return
        # predictor: base pose with the old twist, joints as sampled
        qp = pin.integrate(self.model, q0, np.concatenate((v0[:6], np.zeros(self.n))) * dt)
        qp[7:] = qj1
        h1 = h0 + self._impulse(t0, t1, q0, qp)
        vp = self._solve_twist(qp, vj1, h1)
        # corrector: mean base twist
        q1 = pin.integrate(self.model, q0, np.concatenate((0.5 * (v0[:6] + vp[:6]), np.zeros(self.n))) * dt)
        q1[7:] = qj1
        h1 = h0 + self._impulse(t0, t1, q0, q1)
        v1 = self._solve_twist(q1, vj1, h1)
        self._t, self._q, self._v, self._h = t1, q1, v1, h1
