"""The split plant: a satellite part at 250 Hz and an arm part at 1 kHz, coupled by time-stamped messages.

The facility (DLR OOS-Sim) runs the satellite dynamics every 4 ms on one computer and the arm at 1 kHz on
another. This module emulates that split with the **momentum split** of ``docs/DESIGN.md`` ("Coupling"),
measured there (and in ``test/test_split_plant.py``, ``bench/plant.py``) against the monolithic reference of
:mod:`satellite_sim.reference`. Frames and units as in DESIGN.md: base twist ``[v_b; w_b]`` in ``base_link``;
``H = [P; L_O]`` is the total spatial momentum of the robot with ``world`` axes about the ``world`` origin
(N s, N m s); it changes only by external wrenches (the paper's eq. (5) momentum about the CoM is
``L_C = L_O - p_c x P``).

Who owns what
-------------
* :class:`SatellitePart` (every ``dt_s`` = 4 ms) owns the base pose ``g_b`` (position in ``world``, attitude
  quaternion) and the total momentum ``H``. Over its step it integrates ``g_b' = g_b nu_b`` and
  ``H' = Ad*(g_b) w_b`` (Heun's trapezoid on SE(3) on each 1 ms interval between the arm's joint samples),
  rebuilding the base twist at every stage from the momentum and the arm's joint state::

      nu_b = M_b(q_m)^-1 (h_b - M_bm(q_m) qdot),    h_b = Ad*(g_b)^-1 H   (eq. 4, about B in base_link)

  It adds the contact impulses the arm reports. It needs the arm's joint samples of the step it integrates,
  so it integrates the step *ending* at its tick: ``advance()`` at ``t_k+1`` covers ``[t_k, t_k+1]`` with the
  base wrench commanded at ``t_k``.
* :class:`ArmPart` (every ``dt_a`` = 1 ms) integrates the coupled 13-DoF model (``pin.aba`` on the full model,
  RK4) under the joint torques, the contact wrench and the base wrench the satellite says it is applying. Each
  time a :class:`SatelliteToArm` message arrives it *re-anchors*: its base pose becomes the satellite's and its
  base twist is rebuilt from the satellite's momentum and its own joint state (with message latency, the
  satellite's correction at the message stamp is carried forward to the present through the arm's history).
  Total momentum is therefore the satellite's, exact by construction.

Who applies each input (each exactly once)
------------------------------------------
* **Joint torques** (``/arm/effort_cmd``): the arm part (after delay and saturation, see
  :mod:`satellite_sim.effects`); the applied value is the ``effort`` of ``/arm/joint_states``.
* **Base wrench** ``[f_b; tau_b]`` in ``base_link`` at the base origin (``/satellite/wrench_cmd``): the
  satellite part, held over its 4 ms step (after delay and saturation); it integrates the wrench's impulse into
  ``H``. It sends the wrench in effect in :class:`SatelliteToArm` so that the arm's joint accelerations feel the
  base being pushed; the arm does not add its impulse to the momentum (its momentum is overwritten by ``H``).
* **Contact wrench** ``[f; tau]`` at the ``ee_link`` origin, ``world`` axes (``/contact/wrench``): the arm part,
  at 1 kHz, in its dynamics (``J^T w``, Jacobian re-evaluated per RK4 stage). It reports the exact impulse it
  delivered (world axes, about the world origin) in every :class:`ArmToSatellite`; the satellite adds these
  impulses to ``H`` (also when they arrive late). The satellite never samples ``/contact/wrench`` itself: at
  250 Hz it would lose up to 4 ms of a contact's edges (0.16 N s of a 40 N push, 1 cm of CoM in 10 s).

Messages (the ``/sim/`` coupling)
---------------------------------
:class:`SatelliteToArm` (every 4 ms) and :class:`ArmToSatellite` (one per 1 ms arm step; in lockstep the arm node
sends the four samples of a satellite period together in one ``/sim/arm_to_satellite`` message at the tick, the
only moment the satellite needs them) are plain dataclasses with a
stamp ``t`` (s) and ``to_array()``/``from_array()`` to a flat float64 array (``std_msgs/Float64MultiArray``).
The true state travels in them (physics coupling, no noise); noise is added only to the measurements
:class:`JointStateMeasurement` (``/arm/joint_states``) and :class:`BaseOdometry` (``/satellite/odom``).

Protocol of one 4 ms satellite period (what :class:`SplitPlant` does, and what the nodes do over ROS)::

    t_k:       satellite.command(w_b(t_k))      -> SatelliteToArm(t_k)   -> arm.receive()
    t_k..+3ms: arm.step(tau, contact) x 4        -> ArmToSatellite(t+1ms) -> satellite.receive()
    t_k+4ms:   satellite.advance()               -> BaseOdometry(t_k+4ms) (publish /satellite/odom)

With message latency ``L`` (at most half a satellite step) the same messages are delivered ``L`` later. The
satellite then integrates only up to its newest joint sample (its frontier, ``SatelliteToArm.state_t``) and
*predicts* the rest of the step for the published odometry (joints extrapolated at constant acceleration, the
newest contact impulse held); the arm applies the satellite's correction at ``state_t`` to its present state.
Measured against the reference (10 s, test scenario): ee 3e-5 mm / CoM 1.3e-5 mm with no latency, 0.009 mm /
0.0005 mm with 1 ms, 0.020 mm / 0.0011 mm with 2 ms.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from satellite_sim.effects import FacilityEffects
from space_robot_control.model import SpaceRobotModel, SpaceRobotState

_EPS_T = 1e-9  # s: stamps are compared to this (they are multiples of 1 ms)
_RK4_WEIGHTS = np.array([1.0, 2.0, 2.0, 1.0]) / 6.0
# aba in the WORLD convention: the same v' as LOCAL (to rounding, ~1e-15 relative), ~10 % faster (Pinocchio 4.1)
_WORLD = pin.Convention.WORLD


# ====================================================================== messages
def _take(a: np.ndarray, i: int, n: int) -> tuple[np.ndarray, int]:
    return a[i : i + n].copy(), i + n


@dataclass
class SatelliteToArm:
    """Satellite -> arm coupling message, sent every satellite step (``/sim/satellite_to_arm``).

    Flat layout (22 float64): ``[t, state_t, base_position(3), base_quaternion(4) x y z w, momentum(6) = [P; L_O],
    base_wrench(6) = [f_b; tau_b], period]``.
    """

    t: float
    """Stamp (s): the satellite tick; the base wrench below is held over ``[t, t + period)``."""
    state_t: float
    """Time of the pose and momentum below (s): ``t`` itself unless message latency kept the satellite's
    frontier behind (see :class:`SatellitePart`)."""
    base_position: np.ndarray
    """Base origin in ``world`` (m)."""
    base_quaternion: np.ndarray
    """Base attitude, unit quaternion x, y, z, w (``base_link`` -> ``world``)."""
    momentum: np.ndarray
    """Total momentum ``H = [P; L_O]``, ``world`` axes, about the ``world`` origin (N s, N m s)."""
    base_wrench: np.ndarray
    """Base wrench applied over ``[t, t + period)``, ``base_link``, at the base origin (N, N m)."""
    period: float
    """Satellite step (s)."""

    SIZE = 22

    def to_array(self) -> np.ndarray:
        """The flat float64 layout of the class docstring."""
        return np.concatenate(
            ([self.t, self.state_t], self.base_position, self.base_quaternion, self.momentum, self.base_wrench,
             [self.period])
        )

    @classmethod
    def from_array(cls, a: np.ndarray) -> SatelliteToArm:
        """Parse the flat layout; ``ValueError`` on a wrong size or non-finite entries."""
        a = _check_flat(a, cls.SIZE, cls.__name__)
        p, i = _take(a, 2, 3)
        q, i = _take(a, i, 4)
        h, i = _take(a, i, 6)
        w, i = _take(a, i, 6)
        return cls(float(a[0]), float(a[1]), p, q, h, w, float(a[i]))


@dataclass
class ArmToSatellite:
    """Arm -> satellite coupling message, one per arm step (``/sim/arm_to_satellite``; batched per tick in lockstep).

    Flat layout (22 float64): ``[t, joint_position(7), joint_velocity(7), contact_impulse(6), dt]``.
    """

    t: float
    """Stamp (s) of the joint state."""
    joint_position: np.ndarray
    """True joint angles (rad)."""
    joint_velocity: np.ndarray
    """True joint rates (rad/s)."""
    contact_impulse: np.ndarray
    """Impulse of the contact wrench over ``(t - dt, t]``, ``world`` axes about the ``world`` origin (N s, N m s)."""
    dt: float
    """Arm step (s)."""

    SIZE = 22

    def to_array(self) -> np.ndarray:
        """The flat float64 layout of the class docstring."""
        return np.concatenate(([self.t], self.joint_position, self.joint_velocity, self.contact_impulse, [self.dt]))

    @classmethod
    def from_array(cls, a: np.ndarray) -> ArmToSatellite:
        """Parse the flat layout; ``ValueError`` on a wrong size or non-finite entries."""
        a = _check_flat(a, cls.SIZE, cls.__name__)
        qm, i = _take(a, 1, 7)
        qd, i = _take(a, i, 7)
        imp, i = _take(a, i, 6)
        return cls(float(a[0]), qm, qd, imp, float(a[i]))


def _check_flat(a: np.ndarray, size: int, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64).ravel()
    if a.shape != (size,):
        raise ValueError(f"{name}: expected {size} values, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: non-finite entries at {np.flatnonzero(~np.isfinite(a)).tolist()}")
    return a


@dataclass
class JointStateMeasurement:
    """What ``/arm/joint_states`` publishes: measured (possibly noisy) joint state and the applied torque."""

    t: float
    """Stamp (s)."""
    position: np.ndarray
    """Measured joint angles (rad)."""
    velocity: np.ndarray
    """Measured joint rates (rad/s)."""
    effort: np.ndarray
    """Joint torque applied over the step that ends at ``t`` (N m; after delay and saturation, before friction)."""


@dataclass
class BaseOdometry:
    """What ``/satellite/odom`` publishes: pose in ``world``, twist in ``base_link`` (possibly noisy)."""

    t: float
    """Stamp (s)."""
    position: np.ndarray
    """Base origin in ``world`` (m)."""
    quaternion: np.ndarray
    """Base attitude x, y, z, w."""
    twist: np.ndarray
    """Base twist ``[v_b; w_b]`` in ``base_link`` (m/s, rad/s)."""


# ====================================================================== helpers
def _check_vec(x: np.ndarray | None, size: int, name: str) -> np.ndarray | None:
    """``x`` as a float64 vector of ``size`` finite entries (``None`` passes); ``ValueError`` naming ``name``.

    This is the public boundary's check; the parts' inner paths (``_step``, ``_command``) take checked input.
    Finiteness is tested through the Python-float sum of the entries (NaN or inf if any entry is, no numpy
    warning); only if that is not finite (also when a huge but finite input overflows it) are the entries tested
    one by one.
    """
    if x is None:
        return None
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {a.shape}")
    if not math.isfinite(sum(a.tolist())) and not np.isfinite(a).all():
        raise ValueError(f"{name} has non-finite entries")
    return a


def steps_per_satellite_step(satellite_dt: float, arm_dt: float) -> int:
    """Arm steps per satellite step; ``ValueError`` unless ``satellite_dt`` is a whole multiple (>= 1) of ``arm_dt``."""
    ratio = satellite_dt / arm_dt if arm_dt > 0 else float("nan")
    if not (np.isfinite(ratio) and abs(ratio - round(ratio)) < 1e-9 and ratio >= 1):
        raise ValueError(f"satellite dt {satellite_dt} s must be a whole multiple of the arm dt {arm_dt} s")
    return round(ratio)


def initial_momentum(robot: SpaceRobotModel, q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Total momentum ``H = [P; L_O]`` (world axes, about the world origin) at ``(q, v)``."""
    m = robot.model.createData()
    M = pin.crba(robot.model, m, q)
    g = pin.XYZQUATToSE3(q[:7])
    return g.act(pin.Force(M[:6] @ v)).vector


# ====================================================================== arm part
class ArmPart:
    """The arm computer: coupled 13-DoF dynamics at 1 kHz, re-anchored to the satellite's base pose and momentum.

    Inputs per step: joint torques (ZOH over the step) and the contact wrench (``ee_link`` origin, ``world``
    axes, ZOH). The base wrench comes from the last :class:`SatelliteToArm`. Outputs: :class:`ArmToSatellite`
    (return value of :meth:`step`) and :meth:`measure` (``/arm/joint_states``). The effects are read once, at
    construction.
    """

    HISTORY = 1000
    """Arm steps of own state kept for re-anchoring late satellite messages (1 s): a real-time satellite node that
    stalled (a loaded machine, a debugger) sends the state of a past tick when it resumes. Anchored with the arm's
    state of that time it is exact. An older one (seen: an arm process stopped for 3 s got four satellite
    messages 1 s after it resumed, the ones sent to it while it was stopped: DDS's reliable repair, as far as
    measured) is counted (``stale_messages``) and its base pose and momentum are not used: anchored as if
    current they would set the base back by that much of its motion; the next message on time re-anchors
    exactly. Its base wrench is taken (it is the satellite's newest command: DDS delivers in order)."""

    def __init__(
        self,
        robot: SpaceRobotModel,
        q0: np.ndarray,
        v0: np.ndarray | None = None,
        dt: float = 1e-3,
        effects: FacilityEffects | None = None,
        t0: float = 0.0,
    ) -> None:
        """Start at the full state ``(q0, v0)`` (base pose included) at time ``t0``; ``dt`` is the arm step (s)."""
        if not (np.isfinite(dt) and dt > 0.0):
            raise ValueError(f"arm dt must be positive and finite, got {dt}")
        self.robot = robot
        self.model = robot.model
        self.data = robot.model.createData()
        self._ycrb = self.data.Ycrb  # live: after crba, Ycrb[1] is M_b (whole robot about B, base_link axes)
        self.dt = float(dt)
        self.effects = effects if effects is not None else FacilityEffects()
        # _q and _v are never changed in place (every step makes new arrays): messages and history share them
        self._q = robot.check_configuration(q0).copy()
        self._v = np.zeros(robot.nv) if v0 is None else robot.check_velocity(v0).copy()
        self._t0 = float(t0)
        self.steps = 0
        self._fid = robot.ee_frame_id
        self._gen = np.zeros(robot.nv)  # [base wrench (from the satellite); applied joint torques]
        self._fbuf = np.zeros(robot.nv)  # stage generalized force (contact, friction)
        self._ee_stage = np.zeros((4, 3))
        self._wts = _RK4_WEIGHTS * self.dt
        self._wb = np.zeros(6)
        self._tau_applied = np.zeros(robot.n)
        delay = self.effects.delay_steps("torque_delay", self.dt)
        self._tau_fifo: deque[np.ndarray] = deque(np.zeros(robot.n) for _ in range(delay))
        self._clip = self.effects.torque_limit is not None
        self._tau_max = self.effects.torque_limit if self._clip else None
        self._tau_min = -self.effects.torque_limit if self._clip else None
        self._friction = self.effects.has_friction
        self._stiction = bool(np.any(self.effects.friction_static > 0.0))
        self._neg_b = -self.effects.friction_viscous
        self._sigma1 = self.effects.friction_damping  # per joint
        # linear part of the friction torque on [qdot; z]: -b qdot - sigma0 z
        sigma0 = float(self.effects.friction_stiffness)
        self._friction_lin = np.hstack((np.diag(self._neg_b), -sigma0 * np.eye(robot.n)))
        self._z = np.zeros(robot.n)
        self._zmax = self.effects.friction_static / self.effects.friction_stiffness
        self._joint_noise = self.effects.has_joint_noise
        self._rng = self.effects.rng(0)
        self._noise_p = np.zeros(robot.n)
        self._noise_v = np.zeros(robot.n)
        self._draw_noise()
        self._hist: list[tuple[np.ndarray, np.ndarray]] = [(self._q, self._v)] * self.HISTORY
        self.stale_messages = 0
        """Satellite messages older than the history (only their base wrench taken); counted for diagnostics."""

    # ------------------------------------------------------------------ state
    @property
    def t(self) -> float:
        """Arm time (s)."""
        return self._t0 + self.steps * self.dt

    @property
    def q(self) -> np.ndarray:
        """True configuration (base pose as last anchored and propagated, joints); a copy."""
        return self._q.copy()

    @property
    def v(self) -> np.ndarray:
        """True velocity ``[nu_b; qdot]``; a copy."""
        return self._v.copy()

    @property
    def friction_state(self) -> np.ndarray:
        """Bristle deflections ``z`` of the stiction model (rad); a copy."""
        return self._z.copy()

    @property
    def base_wrench(self) -> np.ndarray:
        """Base wrench ``[f_b; tau_b]`` the arm applies (``base_link``, N, N m; the last satellite message's)."""
        return self._wb.copy()

    def message(self) -> ArmToSatellite:
        """The coupling message of the current state with no contact impulse (used at start-up)."""
        return ArmToSatellite(self.t, self._q[7:].copy(), self._v[6:].copy(), np.zeros(6), self.dt)

    def measure(self) -> JointStateMeasurement:
        """The measured joint state at ``t`` (noise only here), with the torque applied over the last step."""
        return JointStateMeasurement(
            self.t, self._q[7:] + self._noise_p, self._v[6:] + self._noise_v, self._tau_applied.copy()
        )

    def _draw_noise(self) -> None:
        e = self.effects
        if e.joint_position_noise > 0.0:
            self._noise_p = self._rng.normal(0.0, e.joint_position_noise, self.robot.n)
        if e.joint_velocity_noise > 0.0:
            self._noise_v = self._rng.normal(0.0, e.joint_velocity_noise, self.robot.n)

    # ------------------------------------------------------------------ coupling
    def receive(self, msg: SatelliteToArm) -> None:
        """Take the satellite's base pose, momentum and base wrench; re-anchor the base state.

        The satellite's correction at the message stamp ``t_s`` (pose ``g_s g_a(t_s)^-1``, momentum
        ``H_s - H_a(t_s)``, with ``a`` the arm's own state then) is applied to the present state, and the base
        twist is rebuilt from the corrected momentum and the present joint state: ``nu_b = M_b^-1 (h_b - M_bm
        qdot)``. With no latency (``t_s = t``) that is simply: base pose := satellite's, twist from ``H_s``.
        ``M_b^-1`` is the closed-form inverse of the composite spatial inertia ``Ycrb[1]`` (= ``M[:6, :6]``);
        ``Ad*(g)^-1 H = Ad(g)^T H``. A message older than :attr:`HISTORY` (or than the arm's start) gives its
        base wrench only (counted in ``stale_messages``).
        """
        wb = np.array(msg.base_wrench, dtype=np.float64)
        model, data = self.model, self.data
        lag = round((self.t - msg.state_t) / self.dt)
        if lag > 0 and (lag >= self.HISTORY or lag > self.steps):  # older than the history: the wrench only
            self.stale_messages += 1
            self._wb = wb
            self._gen[:6] = wb
            return
        g_s = pin.XYZQUATToSE3(np.concatenate((msg.base_position, msg.base_quaternion)))
        M = pin.crba(model, data, self._q)
        mb_inv = self._ycrb[1].inverse()
        if lag <= 0:
            g_new = g_s
            h_new = np.asarray(msg.momentum, dtype=np.float64)
        else:
            qa, va = self._hist[(self.steps - lag) % self.HISTORY]
            g_a = pin.XYZQUATToSE3(qa[:7])
            h_own = pin.XYZQUATToSE3(self._q[:7]).act(pin.Force(M[:6].dot(self._v))).vector
            h_a = g_a.act(pin.Force(pin.crba(model, data, qa)[:6].dot(va))).vector
            g_new = g_s * g_a.inverse() * pin.XYZQUATToSE3(self._q[:7])
            h_new = h_own + (np.asarray(msg.momentum, dtype=np.float64) - h_a)
        q = self._q.copy()
        pose = pin.SE3ToXYZQUAT(g_new)
        quat = pose[3:7]
        pose[3:7] = quat / math.sqrt(quat.dot(quat))
        q[:7] = pose
        v = self._v.copy()
        v[:6] = mb_inv.dot(h_new.dot(g_new.toActionMatrix()) - M[:6, 6:].dot(v[6:]))
        self._wb = wb
        self._gen[:6] = wb
        self._q, self._v = q, v
        self._hist[self.steps % self.HISTORY] = (q, v)

    # ------------------------------------------------------------------ dynamics
    def step(self, tau: np.ndarray | None = None, contact_wrench: np.ndarray | None = None) -> ArmToSatellite:
        """Advance one arm step under ``tau`` (7, N m) and ``contact_wrench`` (``world``, at ``ee_link``).

        Returns the :class:`ArmToSatellite` message for the new time. Bad input raises ``ValueError`` and
        changes nothing.
        """
        return self._step(_check_vec(tau, self.robot.n, "tau"), _check_vec(contact_wrench, 6, "contact_wrench"))

    def _step(self, tau: np.ndarray | None, w: np.ndarray | None) -> ArmToSatellite:
        """:meth:`step` on checked input (float64 vectors of the right size, finite, or ``None``)."""
        if w is not None and not w.any():
            w = None
        if self._tau_fifo:
            self._tau_fifo.append(np.zeros(self.robot.n) if tau is None else tau.copy())
            tau = self._tau_fifo.popleft()
        if tau is None:
            applied = np.zeros(self.robot.n)
        elif self._clip:
            applied = np.minimum(np.maximum(tau, self._tau_min), self._tau_max)  # = effects.clip_torque(tau)
        else:
            applied = tau.copy()
        self._tau_applied = applied
        gen = self._gen
        gen[6:] = applied
        if not self._friction:
            impulse = self._rk4(gen) if w is None else self._rk4_contact(gen, w)
        else:
            impulse = self._rk4_general(gen, w)
        self.steps += 1
        q, v = self._q, self._v
        self._hist[self.steps % self.HISTORY] = (q, v)
        if self._joint_noise:
            self._draw_noise()
        return ArmToSatellite(self._t0 + self.steps * self.dt, q[7:], v[6:], impulse, self.dt)

    def _rk4(self, gen: np.ndarray) -> np.ndarray:
        """RK4 of the full model under the constant generalized force ``gen``; returns the (zero) contact impulse.

        The base pose is integrated with the plain stage rule (``integrate(q, k dt)``): the arm's base pose is
        re-anchored to the satellite's every 4 ms, and the joint dynamics do not depend on it (zero gravity), so
        the Munthe-Kaas correction of the reference is not needed here (it is in the satellite part).
        """
        model, data, dt, world = self.model, self.data, self.dt, _WORLD
        aba, integrate = pin.aba, pin.integrate
        q, v = self._q, self._v
        h2 = 0.5 * dt
        k1 = aba(model, data, q, v, gen, world)
        v2 = v + h2 * k1
        k2 = aba(model, data, integrate(model, q, h2 * v), v2, gen, world)
        v3 = v + h2 * k2
        k3 = aba(model, data, integrate(model, q, h2 * v2), v3, gen, world)
        v4 = v + dt * k3
        k4 = aba(model, data, integrate(model, q, dt * v3), v4, gen, world)
        wts = self._wts
        self._q = integrate(model, q, wts.dot((v, v2, v3, v4)))
        self._v = v + wts.dot((k1, k2, k3, k4))
        return np.zeros(6)

    def _rk4_contact(self, gen: np.ndarray, w: np.ndarray) -> np.ndarray:
        """:meth:`_rk4` with the contact wrench ``w`` (no friction); returns the contact impulse over the step.

        The contact's generalized force ``J^T w`` (``LOCAL_WORLD_ALIGNED`` ``ee_link`` Jacobian) is re-evaluated
        at every stage; its impulse about the world origin uses the RK4-weighted mean of the stage ``ee_link``
        positions: ``[f; pbar x f + tau] dt``.
        """
        model, data, dt, world, fid = self.model, self.data, self.dt, _WORLD, self._fid
        aba, integrate, jacobian, lwa = pin.aba, pin.integrate, pin.computeFrameJacobian, pin.LOCAL_WORLD_ALIGNED
        oMf = data.oMf
        q, v = self._q, self._v
        h2 = 0.5 * dt
        ee = self._ee_stage  # ee_link position (world) at each stage; oMf[fid] is set by computeFrameJacobian
        k1 = aba(model, data, q, v, gen + w.dot(jacobian(model, data, q, fid, lwa)), world)
        ee[0] = oMf[fid].translation  # (a view into data: copied here)
        v2 = v + h2 * k1
        qs = integrate(model, q, h2 * v)
        k2 = aba(model, data, qs, v2, gen + w.dot(jacobian(model, data, qs, fid, lwa)), world)
        ee[1] = oMf[fid].translation
        v3 = v + h2 * k2
        qs = integrate(model, q, h2 * v2)
        k3 = aba(model, data, qs, v3, gen + w.dot(jacobian(model, data, qs, fid, lwa)), world)
        ee[2] = oMf[fid].translation
        v4 = v + dt * k3
        qs = integrate(model, q, dt * v3)
        k4 = aba(model, data, qs, v4, gen + w.dot(jacobian(model, data, qs, fid, lwa)), world)
        ee[3] = oMf[fid].translation
        wts = self._wts
        self._q = integrate(model, q, wts.dot((v, v2, v3, v4)))
        self._v = v + wts.dot((k1, k2, k3, k4))
        imp = w * dt
        imp[3:] += pin.skew(_RK4_WEIGHTS.dot(ee)).dot(imp[:3])
        return imp

    def _rk4_general(self, gen: np.ndarray, w: np.ndarray | None) -> np.ndarray:
        """:meth:`_rk4` with joint friction and possibly the contact wrench ``w``; returns the contact impulse.

        Contact as in :meth:`_rk4_contact`. Friction (:meth:`FacilityEffects.friction_torque`, inlined: its
        linear part ``-b qdot - sigma0 z`` is one product with ``[qdot; z]``) is evaluated at every stage; with
        stiction the bristle deflections ``z`` are integrated with the velocities as one state ``[v; z]``.
        """
        model, data, dt, fid, world = self.model, self.data, self.dt, self._fid, _WORLD
        aba, integrate, jacobian, lwa = pin.aba, pin.integrate, pin.computeFrameJacobian, pin.LOCAL_WORLD_ALIGNED
        oMf = data.oMf
        q = self._q
        h2 = 0.5 * dt
        nv = model.nv
        stiction = self._stiction
        neg_b, zmax, sigma1, lin = self._neg_b, self._zmax, self._sigma1, self._friction_lin
        f = self._fbuf
        f_joints = f[6:]
        base = f_joints if w is not None else gen[6:]
        if w is None:
            f[:6] = gen[:6]
        ee = self._ee_stage  # ee_link position (world) at each stage
        stage = [0]
        x0 = np.concatenate((self._v, self._z)) if stiction else self._v

        def acc(qs: np.ndarray, xs: np.ndarray) -> np.ndarray:
            """Stage derivative of ``x`` (``[v'; z']`` with stiction, else ``v'``)."""
            if w is not None:
                np.add(gen, w.dot(jacobian(model, data, qs, fid, lwa)), out=f)  # the Jacobian call sets oMf[fid]
                ee[stage[0]] = oMf[fid].translation  # (a view into data: copied here)
                stage[0] += 1
            if stiction:
                zs = xs[nv:]
                qd = xs[6:nv]
                zd = np.where((np.abs(zs) >= zmax) & (zs * qd >= 0.0), 0.0, qd)  # saturated bristles: z' = 0
                np.subtract(base + lin.dot(xs[6:]), sigma1 * zd, out=f_joints)
                return np.concatenate((aba(model, data, qs, xs[:nv], f, world), zd))
            np.add(base, neg_b * xs[6:], out=f_joints)
            return aba(model, data, qs, xs, f, world)

        v0 = x0[:nv]
        k1 = acc(q, x0)
        x2 = x0 + h2 * k1
        k2 = acc(integrate(model, q, h2 * v0), x2)
        x3 = x0 + h2 * k2
        k3 = acc(integrate(model, q, h2 * x2[:nv]), x3)
        x4 = x0 + dt * k3
        k4 = acc(integrate(model, q, dt * x3[:nv]), x4)
        wts = self._wts
        self._q = integrate(model, q, wts.dot((v0, x2[:nv], x3[:nv], x4[:nv])))
        x_new = x0 + wts.dot((k1, k2, k3, k4))
        if stiction:
            self._v = x_new[:nv]
            self._z = np.minimum(np.maximum(x_new[nv:], -zmax), zmax)
        else:
            self._v = x_new
        if w is None:
            return np.zeros(6)
        imp = w * dt
        imp[3:] += pin.skew(_RK4_WEIGHTS.dot(ee)).dot(imp[:3])
        return imp


# ====================================================================== satellite part
class SatellitePart:
    """The satellite computer: base pose and total momentum at 250 Hz (see the module docstring).

    Call :meth:`command` at each tick ``t_k`` (base wrench for ``[t_k, t_k + dt)``; returns the
    :class:`SatelliteToArm` message), feed the arm's messages with :meth:`receive` as they come, and call
    :meth:`advance` at ``t_k + dt`` (integrates the step, returns the measured :class:`BaseOdometry`).

    The satellite integrates only as far as it has the arm's joint samples (its *frontier*); with no message
    latency that is always its own time. With latency the frontier trails by the latency, the rest of the step
    is *predicted* (joints extrapolated) for the published odometry only, and integrated for real at the next
    step once the samples are in: nothing the satellite commits is ever extrapolated.
    """

    def __init__(
        self,
        robot: SpaceRobotModel,
        q0: np.ndarray,
        v0: np.ndarray | None = None,
        dt: float = 4e-3,
        arm_dt: float = 1e-3,
        effects: FacilityEffects | None = None,
        t0: float = 0.0,
    ) -> None:
        """Start from the full state ``(q0, v0)``; ``dt`` must be a whole multiple of ``arm_dt``."""
        ratio = steps_per_satellite_step(dt, arm_dt)
        self.robot = robot
        self.model = robot.model
        self.data = robot.model.createData()
        self._ycrb = self.data.Ycrb  # live: after crba, Ycrb[1] is M_b (whole robot about B, base_link axes)
        self.dt = float(dt)
        self.arm_dt = float(arm_dt)
        self.ratio = ratio
        self.effects = effects if effects is not None else FacilityEffects()
        q0 = robot.check_configuration(q0)
        v0 = np.zeros(robot.nv) if v0 is None else robot.check_velocity(v0)
        self._t0 = float(t0)
        self.steps = 0
        # committed state at the frontier (arm-sample index jf)
        self._jf = 0
        self._pose_f = q0[:7].copy()
        self._h_f = initial_momentum(robot, q0, v0)
        # published state at the tick (= committed when the frontier is at the tick)
        self._pose = self._pose_f.copy()
        self._h = self._h_f.copy()
        self._twist = v0[:6].copy()
        self._wb = np.zeros(6)
        # (first arm sample index, base wrench, its pin.Force or None if zero): the wrench held from that sample on
        self._wsched: list[tuple[int, np.ndarray, pin.Force | None]] = [(0, self._wb, None)]
        delay = self.effects.delay_steps("wrench_delay", self.dt)
        self._wb_fifo: deque[np.ndarray] = deque(np.zeros(6) for _ in range(delay))
        e = self.effects
        lim = np.repeat([np.inf if e.base_force_limit is None else e.base_force_limit,
                         np.inf if e.base_torque_limit is None else e.base_torque_limit], 3)
        self._wb_min, self._wb_max = -lim, lim
        self._base_noise = e.has_base_noise
        self._odom_std = np.repeat([e.base_position_noise, e.base_attitude_noise, e.base_linear_velocity_noise,
                                    e.base_angular_velocity_noise], 3)
        self._qbuf = robot.neutral()
        self._samples: dict[int, tuple[np.ndarray, np.ndarray]] = {0: (q0[7:].copy(), v0[6:].copy())}
        self._newest = 0
        self._impulses: dict[int, np.ndarray] = {}
        self._newest_impulse: np.ndarray | None = None
        self._mcache: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # mass blocks of received samples
        self._pcache: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # ... of predicted ones (this advance only)
        self._rng = self.effects.rng(1)
        self._odom_noise = np.zeros(12)
        self._draw_noise()
        self.predicted_samples = 0
        """Joint samples not yet received at a tick and extrapolated for the published state (latency)."""
        self.late_impulses = 0
        """Contact impulses that arrived after their interval was integrated (added then; momentum stays exact)."""

    # ------------------------------------------------------------------ state
    @property
    def t(self) -> float:
        """Satellite time (s)."""
        return self._t0 + self.steps * self.dt

    @property
    def frontier_t(self) -> float:
        """Time up to which the satellite has integrated with received joint samples (s); ``<= t``."""
        return self._t0 + self._jf * self.arm_dt

    @property
    def newest_sample_t(self) -> float:
        """Time of the newest arm sample received (s); the arm's own time as far as the satellite knows it."""
        return self._t0 + self._newest * self.arm_dt

    @property
    def base_pose(self) -> np.ndarray:
        """Base pose ``[p (world, m), quat x y z w]`` at ``t`` (true; predicted beyond the frontier); a copy."""
        return self._pose.copy()

    @property
    def momentum(self) -> np.ndarray:
        """Total momentum ``H = [P; L_O]`` (world axes, about the world origin) at ``t``; a copy."""
        return self._h.copy()

    @property
    def base_twist(self) -> np.ndarray:
        """Base twist ``[v_b; w_b]`` in ``base_link`` at ``t``, rebuilt from ``H`` and the arm's joints (true)."""
        return self._twist.copy()

    @property
    def base_wrench(self) -> np.ndarray:
        """The base wrench applied over ``[t, t + dt)`` (after delay and saturation); a copy."""
        return self._wb.copy()

    def odometry(self) -> BaseOdometry:
        """The measured base state at ``t`` (``/satellite/odom``; noise only here)."""
        n = self._odom_noise
        pos = self._pose[:3] + n[:3]
        quat = self._pose[3:7]
        if self.effects.base_attitude_noise > 0.0:
            quat = (pin.Quaternion(quat) * pin.Quaternion(pin.exp3(n[3:6]))).coeffs().copy()
        else:
            quat = quat.copy()
        return BaseOdometry(self.t, pos, quat, self._twist + n[6:])

    def message(self) -> SatelliteToArm:
        """The coupling message: committed state at the frontier, wrench for ``[t, t + dt)``."""
        return SatelliteToArm(
            self.t, self.frontier_t, self._pose_f[:3].copy(), self._pose_f[3:7].copy(), self._h_f.copy(),
            self._wb.copy(), self.dt,
        )

    def _draw_noise(self) -> None:
        if self._base_noise:
            self._odom_noise = self._rng.normal(0.0, 1.0, 12) * self._odom_std

    # ------------------------------------------------------------------ coupling
    def receive(self, msg: ArmToSatellite) -> None:
        """Store one arm sample (joint state) and the contact impulse of its interval ``(t - dt, t]``."""
        j = round((msg.t - self._t0) / self.arm_dt)
        self._samples[j] = (np.asarray(msg.joint_position, dtype=float), np.asarray(msg.joint_velocity, dtype=float))
        if j > self._newest:
            self._newest = j
        imp = np.asarray(msg.contact_impulse, dtype=float)
        has = imp.any()
        if j == self._newest:
            self._newest_impulse = imp if has else None
        if has:
            if j <= self._jf:  # its interval is already integrated (out-of-order delivery): add it now
                self._h_f = self._h_f + imp
                self.late_impulses += 1
            else:
                self._impulses[j] = self._impulses.get(j, 0.0) + imp

    def command(self, base_wrench: np.ndarray | None = None) -> SatelliteToArm:
        """Set the base wrench ``[f_b; tau_b]`` (``base_link``) for ``[t, t + dt)``; returns the arm's message.

        The command goes through the delay FIFO and the saturation of the effects. Bad input raises
        ``ValueError`` and changes nothing.
        """
        return self._command(_check_vec(base_wrench, 6, "base_wrench"))

    def _command(self, w: np.ndarray | None) -> SatelliteToArm:
        """:meth:`command` on a checked wrench (a finite float64 6-vector or ``None``)."""
        cmd = np.zeros(6) if w is None else w.copy()
        if self._wb_fifo:
            self._wb_fifo.append(cmd)
            cmd = self._wb_fifo.popleft()
        self._wb = np.minimum(np.maximum(cmd, self._wb_min), self._wb_max)  # = effects.clip_wrench(cmd)
        j = self.steps * self.ratio
        # keep the one older entry the trailing frontier may still need
        self._wsched = [e for e in self._wsched if e[0] < j][-1:]
        self._wsched.append((j, self._wb, pin.Force(self._wb) if self._wb.any() else None))
        return self.message()

    # ------------------------------------------------------------------ dynamics
    def _sample(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        s = self._samples.get(j)
        if s is not None:
            return s
        self.predicted_samples += 1
        jn = max(k for k in self._samples if k <= j)
        qm, qd = self._samples[jn]
        tau = (j - jn) * self.arm_dt
        prev = self._samples.get(jn - 1)
        if prev is None:
            return qm + qd * tau, qd
        # constant joint acceleration from the last two samples: error ~ q''' L^2 instead of q'' L
        acc = (qd - prev[1]) / self.arm_dt
        return qm + tau * qd + (0.5 * tau * tau) * acc, qd + tau * acc

    def _mass_blocks(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        """``(M_b^-1, M_b^-1 M_bm qdot)`` at arm sample ``j`` (they do not depend on the base pose).

        One ``crba`` per sample; ``M_b^-1`` is the closed-form inverse of the composite spatial inertia
        ``Ycrb[1]`` (= ``M[:6, :6]``). Cached per received sample; a predicted (extrapolated) sample's blocks are
        kept for the current :meth:`advance` only.
        """
        c = self._mcache.get(j)
        if c is None:
            c = self._pcache.get(j)
            if c is not None:
                return c
            s = self._samples.get(j)
            received = s is not None
            qm, qd = s if received else self._sample(j)
            self._qbuf[7:] = qm
            M = pin.crba(self.model, self.data, self._qbuf)
            mb_inv = self._ycrb[1].inverse()
            c = (mb_inv, mb_inv.dot(M[:6, 6:].dot(qd)))
            (self._mcache if received else self._pcache)[j] = c
        return c

    def _twist_at(self, j: int, g: pin.SE3, h: np.ndarray) -> np.ndarray:
        """``nu_b = M_b^-1 (Ad*(g)^-1 H - M_bm qdot)`` at sample ``j`` (eq. 4 solved for the base twist).

        ``Ad*(g)^-1 = Ad(g)^T``, so ``Ad*(g)^-1 H = H^T Ad(g)`` (one 6x6 product, no pin.Force).
        """
        mb_inv, c = self._mass_blocks(j)
        return mb_inv.dot(h.dot(g.toActionMatrix())) - c

    def _wrench_for(self, j: int) -> tuple[int, np.ndarray, pin.Force | None]:
        sched = self._wsched
        e = sched[-1]
        if e[0] <= j:
            return e
        for e in reversed(sched):
            if e[0] <= j:
                return e
        return sched[0]

    def _interval(self, j: int, g: pin.SE3, h: np.ndarray, imp: np.ndarray | None) -> tuple[pin.SE3, np.ndarray]:
        """One arm-sample interval ``[j, j+1]``: Heun's trapezoid on SE(3) x R^6 (see :meth:`advance`)."""
        step = self.arm_dt
        fw = self._wrench_for(j)[2]
        k_a = self._twist_at(j, g, h)
        g_p = g * pin.exp6(step * k_a)
        if fw is not None:
            w_a = g.act(fw).vector
            h_p = h + step * w_a
        else:
            h_p = h
        if imp is not None:
            h_p = h_p + imp
        k_p = self._twist_at(j + 1, g_p, h_p)
        g_new = g * pin.exp6((0.5 * step) * (k_a + k_p))
        if fw is not None:
            h = h + (0.5 * step) * (w_a + g_p.act(fw).vector)
        if imp is not None:
            h = h + imp
        return g_new, h

    def advance(self) -> BaseOdometry:
        """Integrate up to the next tick (base pose and momentum); return the measured odometry at the new ``t``.

        One sub-step per arm sample interval (1 ms): Heun's trapezoid on SE(3) x R^6, the base twist rebuilt
        from the momentum at both ends (predicted pose, then corrected). The joint torques are held over each
        arm step, so the base twist is smooth inside an interval but its derivative jumps at the samples: a
        rule that spans two intervals (RK4/Simpson with the odd sample as midpoint) makes an O(h^2) error at
        every kink (measured: 6e-10 m per 4 ms, 3e-8 m in 0.2 s); the trapezoid on each interval does not.
        The thruster impulse ``Ad*(g) w_b`` is integrated with the pose; each contact impulse enters ``H`` at
        the end of its interval (it is the exact impulse of that interval).
        """
        j_tick = (self.steps + 1) * self.ratio
        self._pcache.clear()  # predictions depend on the samples received since the last tick
        g = pin.XYZQUATToSE3(self._pose_f)
        h = self._h_f
        jf = self._jf
        while jf < j_tick and (jf + 1) in self._samples:
            g, h = self._interval(jf, g, h, self._impulses.pop(jf + 1, None))
            jf += 1
        self._jf = jf
        self._pose_f = _normalised_pose(g)
        self._h_f = h
        if jf < j_tick:  # predict the rest (latency): extrapolated joints, the newest contact impulse held
            gp, hp = pin.XYZQUATToSE3(self._pose_f), h
            held = self._newest_impulse
            for j in range(jf, j_tick):
                gp, hp = self._interval(j, gp, hp, held)
            self._pose, self._h = _normalised_pose(gp), hp
            self._twist = self._twist_at(j_tick, gp, hp)
        else:
            self._pose, self._h = self._pose_f.copy(), h.copy()
            self._twist = self._twist_at(j_tick, g, h)
        self.steps += 1
        # forget what is no longer needed (keep the newest two samples for extrapolation)
        newest = self._newest
        for k in [k for k in self._samples if k < jf and k < newest - 1]:
            del self._samples[k]
        for k in [k for k in self._mcache if k < jf]:
            del self._mcache[k]
        self._draw_noise()
        return self.odometry()


def _normalised_pose(g: pin.SE3) -> np.ndarray:
    """``[p, quat]`` of ``g`` with the quaternion re-normalised.

    Products of SE3 drift off SO(3) by ~1e-16 each; left alone, the round trip through a non-unit quaternion
    feeds that back and grows (measured: 1e-8 -> 0.15 rad within 0.3 s at 0.5 rad/s of base rotation).
    """
    pose = pin.SE3ToXYZQUAT(g)
    pose[3:7] /= np.sqrt(pose[3:7] @ pose[3:7])
    return pose


# ====================================================================== both parts in one loop
@dataclass
class _Transport:
    """A FIFO of messages delivered ``latency`` seconds after their stamp."""

    latency: float
    queue: deque = field(default_factory=deque)

    def send(self, msg: SatelliteToArm | ArmToSatellite) -> None:
        self.queue.append(msg)

    def due(self, t: float) -> list:
        out = []
        while self.queue and self.queue[0].t + self.latency <= t + _EPS_T:
            out.append(self.queue.popleft())
        return out


class SplitPlant:
    """Both parts in one Python loop, exchanging exactly the ``/sim/`` messages (offline mode, sweeps, tests).

    :meth:`step` advances 1 arm step. ``base_wrench`` is latched by the satellite only at its ticks
    (``satellite_tick`` is True when ``t`` is a multiple of the satellite step): it is the command for the next
    4 ms, as a controller would answer ``odometry`` stamped ``t``. Messages can be delayed by ``latency_ms``.
    """

    def __init__(
        self,
        robot: SpaceRobotModel,
        q0: np.ndarray | None = None,
        v0: np.ndarray | None = None,
        effects: FacilityEffects | None = None,
        arm_dt: float = 1e-3,
        satellite_dt: float = 4e-3,
        latency_ms: float = 0.0,
    ) -> None:
        """Start both parts from the same full state ``(q0, v0)`` (default: neutral, rest)."""
        if not (np.isfinite(latency_ms) and 0.0 <= latency_ms * 1e-3 <= 0.5 * satellite_dt + _EPS_T):
            # The arm carries each satellite correction (stamped at the satellite's frontier, which trails by the
            # latency) forward through its history. The previous correction must have arrived before the next
            # one's stamp, or it would be counted twice: 2 x latency <= one satellite step.
            raise ValueError(f"latency_ms must be in [0, {0.5 * satellite_dt * 1e3:g}] ms, got {latency_ms}")
        q0 = robot.neutral() if q0 is None else robot.check_configuration(q0)
        v0 = np.zeros(robot.nv) if v0 is None else robot.check_velocity(v0)
        self.robot = robot
        self.effects = effects if effects is not None else FacilityEffects()
        self.arm = ArmPart(robot, q0, v0, arm_dt, self.effects)
        self.satellite = SatellitePart(robot, q0, v0, satellite_dt, arm_dt, self.effects)
        self.ratio = self.satellite.ratio
        self.latency = latency_ms * 1e-3
        self._to_arm = _Transport(self.latency)
        self._to_sat = _Transport(self.latency)
        self.odometry: BaseOdometry = self.satellite.odometry()
        """Latest measured base state (``/satellite/odom``), updated every satellite step."""

    @property
    def t(self) -> float:
        """Simulated time (s)."""
        return self.arm.t

    @property
    def satellite_tick(self) -> bool:
        """True if the next :meth:`step` latches ``base_wrench`` (``t`` is a multiple of the satellite step)."""
        return self.arm.steps % self.ratio == 0

    @property
    def joint_state(self) -> JointStateMeasurement:
        """Latest measured joint state (``/arm/joint_states``), 1 kHz."""
        return self.arm.measure()

    def true_state(self) -> SpaceRobotState:
        """The true state at ``t`` (the arm part's full state; its base equals the satellite's at each tick)."""
        return self.robot.state(self.arm.q, self.arm.v, check=False)

    @property
    def q(self) -> np.ndarray:
        """True configuration (copy)."""
        return self.arm.q

    @property
    def v(self) -> np.ndarray:
        """True velocity (copy)."""
        return self.arm.v

    @property
    def momentum(self) -> np.ndarray:
        """Total momentum ``H = [P; L_O]`` (world axes, about the world origin) at the last tick; a copy."""
        return self.satellite.momentum

    @property
    def friction_state(self) -> np.ndarray:
        """Bristle deflections ``z`` of the stiction model (rad); a copy."""
        return self.arm.friction_state

    @property
    def base_wrench(self) -> np.ndarray:
        """The base wrench the satellite applies from its last tick (after delay and saturation); a copy."""
        return self.satellite.base_wrench

    def command_base(self, base_wrench: np.ndarray | None = None) -> None:
        """The satellite's command at a tick after which no step follows (the end of a run)."""
        self.satellite.command(base_wrench)

    def step(
        self,
        tau: np.ndarray | None = None,
        base_wrench: np.ndarray | None = None,
        contact_wrench: np.ndarray | None = None,
    ) -> None:
        """Advance one arm step (1 ms); see the class docstring for when ``base_wrench`` is used.

        Bad input raises ``ValueError`` and changes nothing (checked here once; the parts' inner paths follow).
        """
        tau = _check_vec(tau, self.robot.n, "tau")
        contact_wrench = _check_vec(contact_wrench, 6, "contact_wrench")
        base_wrench = _check_vec(base_wrench, 6, "base_wrench")
        arm, sat = self.arm, self.satellite
        tick = arm.steps % self.ratio == 0
        if self.latency == 0.0:
            if tick:
                arm.receive(sat._command(base_wrench))
            sat.receive(arm._step(tau, contact_wrench))
        else:
            if tick:
                self._to_arm.send(sat._command(base_wrench))
            for m in self._to_arm.due(arm.t):
                arm.receive(m)
            self._to_sat.send(arm._step(tau, contact_wrench))
            for m in self._to_sat.due(arm.t):
                sat.receive(m)
        if arm.steps % self.ratio == 0:
            self.odometry = sat.advance()
