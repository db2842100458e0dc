"""The workspace-fixation controller: end-effector impedance, CoM control and angular-momentum dumping.

Giordano et al., "Workspace fixation for free-floating space robot operations", Sec. IV, eqs. (15)-(29).
Plain Python/numpy (no rclpy); the ROS node wraps :class:`WorkspaceFixationController`.

Frames (``../shared/DESIGN.md``): ``world`` inertial; ``base_link`` (B) the satellite body frame at its CoM;
``ee_link`` (E) the flange; C the system CoM with world axes; T the target frame, fixed in ``world``.

End-effector error, eq. (15), and its representation Jacobian, eq. (17)
    ``x_e = [p_e; 2 eps]`` with, in ``ee_link`` coordinates (the frame of ``nu_e`` and of ``w_e,int``):

    * ``p_e = R_we^T (p_we - p_wt)``: the position of E relative to T;
    * ``eps, eta``: vector and scalar part of the unit quaternion of ``R_te = R_wt^T R_we`` (the attitude of E
      relative to T), with the sign chosen so that ``eta >= 0``, i.e. the shorter of the two rotations.

    With the body angular velocity ``w_e`` (``ee_link``), ``d(2 eps)/dt = (eta E + [eps]^) w_e``, so
    ``J = blockdiag(E, eta E + [eps]^)``. This is the matrix of eq. (17), ``eta E - [eps']^``, written with the
    paper's ``eps' = -eps`` (the quaternion of ``R_et``). The signs are those for which eq. (16), ``x_e' = J nu_e``,
    holds and the impedance (18) is stable: read literally with the convention of ``model.py`` (``p_xy`` the
    origin of ``y`` in ``x``), the paper's ``[p_et; 2 eps(R_et)]`` is ``-x_e`` and its derivative is ``-J nu_e``.
    The translational block ``E`` is exact for the energy: with the isotropic ``k_e,trans`` the spring force
    ``-k p_e`` is the gradient of ``k |p_we - p_wt|^2 / 2`` in ``ee_link`` coordinates (the ``-w_e x p_e`` part
    of ``p_e'`` does no work against it), so the Lyapunov function (25) is the true spring energy.

Impedance (18), ``w_e,int = -J^T K_e x_e - D_e nu_e`` (``ee_link``, N and N m), ``K_e = diag(k_t E, k_r E)`` and
``D_e`` from the double diagonalisation of ref. [12] on ``M_e*`` (:mod:`space_robot_control.damping`), recomputed
every step and regularised near singularities of ``J_m*``.

CoM (19) and momentum dumping (20), world axes: ``f_c = -k_c (p_c - p_cd) - d_c v_c``, ``tau_c = -d_hr h_r``.

Actuation, the triangular map (27)::

    f_b   = R_cb^T f_c
    tau_b = [p_bc]^ R_cb^T f_c + R_cb^T tau_c
    tau   = J_v_bar^T R_cb^T f_c + J_w_bar^T R_cb^T tau_c + J_m*^T w_e,int  (+ tau_null)

Null space (n = 7 > 6): ``tau_null = -k_null N^T M_m* qdot`` with the dynamically consistent projector
``N^T = E - J_m*^T M_e* J_m* M_m*^-1``, i.e. ``tau_null = -k_null (M_m* qdot - J_m*^T M_e* nu_e,int)``: a joint
damping of the self-motion at the rate ``k_null`` (1/s), dissipative (``qdot^T tau_null = -k_null
|N qdot|^2_M <= 0``). Since the free-floating joint dynamics is ``M_m* qdd + ... = tau - ...``, the internal
end-effector acceleration gets ``J_m* M_m*^-1 N^T tau_0 = 0`` from it: the end-effector task is not disturbed.
It cannot change the base commands: it enters only ``tau``, the third row of (27), while ``f_b, tau_b`` are
functions of ``f_c, tau_c`` alone (first two rows); and joint torques are internal forces, so they change
neither the total momentum ``h`` nor the CoM (13a, 13b), hence not the future ``f_c, tau_c`` either.
``M_e*`` in the projector is the regularised one of the damping design (exact away from singularities).

Strategies (run-time selectable):

* ``com_control``: the paper, (18), (19), (20), (27);
* ``momentum_dumping``: ref. [3], the same laws without CoM stiffness, ``f_c = -d_c v_c`` (the paper's
  ``d_ht = d_c / m^2`` in the global-acceleration form);
* ``free_floating``: eq. (28c), no base actuation (``f_b = tau_b = 0``, ``f_c = tau_c = 0``), the joints run
  ``tau = J_m*^T w_e,int + tau_null``.

Saturation: the base force and torque are limited in magnitude (direction kept) to ``max_base_force`` /
``max_base_torque``; the centroidal force and torque the saturated base wrench actually realises are recovered
by inverting the first two rows of (27), and the third row compensates *those*, so the end-effector internal
dynamics stays decoupled from the thrusters even while they saturate. Joint torques are then clipped to the
arm's limits (``robot.effort_limit``). Each active saturation is counted.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from space_robot_control.damping import P_FLOOR, EndEffectorModes
from space_robot_control.model import SpaceRobotModel, SpaceRobotState, skew

STRATEGIES = ("com_control", "momentum_dumping", "free_floating")
"""Strategy names accepted by :meth:`WorkspaceFixationController.set_strategy`."""

QUAT_TOLERANCE = 1e-3
"""A target quaternion whose norm is within this of 1 is normalised; otherwise it is refused."""


@dataclass
class ControllerGains:
    """Gains and limits (SI units). Defaults: the paper's Sec. V-B values where it gives them.

    ``k_e_trans`` (N/m) and ``k_e_rot`` (N m/rad): ``K_e = diag(k_t, k_t, k_t, k_r, k_r, k_r)`` of (18), > 0.
    ``damping_ratio``: ``zeta`` of the ref. [12] design of ``D_e``. ``k_c`` (N/m), ``d_c`` (N s/m): (19).
    ``d_hr`` (1/s): (20). ``k_null`` (1/s): null-space joint damping rate. ``min_mode_frequency`` (rad/s): the
    regularisation of the damping design at singularities (:mod:`space_robot_control.damping`), > 0.
    ``max_base_force`` (N), ``max_base_torque`` (N m): magnitude limits of the base wrench. The defaults (200 N,
    200 N m) are a facility-emulator choice, not from the paper: a 10 N s impulse with the paper's gains needs
    about 70 N and 70 N m; a real satellite's thrusters are far weaker.
    """

    k_e_trans: float = 1000.0
    k_e_rot: float = 70.0
    damping_ratio: float = 0.7
    k_c: float = 700.0
    d_c: float = 1080.0
    d_hr: float = 16.0
    k_null: float = 5.0
    min_mode_frequency: float = 1.0
    max_base_force: float = 200.0
    max_base_torque: float = 200.0

    _POSITIVE = ("k_e_trans", "k_e_rot", "min_mode_frequency")

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first bad gain (wrong type, NaN, inf, negative, or zero where > 0)."""
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
                raise ValueError(f"gain {f.name} must be a real number, got {type(value).__name__} {value!r}")
            value = float(value)
            if not math.isfinite(value):
                raise ValueError(f"gain {f.name} must be finite, got {value}")
            if value < 0.0:
                raise ValueError(f"gain {f.name} must be >= 0, got {value}")
            if f.name in self._POSITIVE and value == 0.0:
                raise ValueError(f"gain {f.name} must be > 0 (the damping design divides by it), got {value}")


@dataclass
class ControlOutput:
    """One control step.

    Frames: ``f_b, tau_b`` in ``base_link``; ``f_c, tau_c`` world (C) axes; ``w_e_int``, ``x_e`` in ``ee_link``;
    ``com_error`` world.

    ``f_b`` (N), ``tau_b`` (N m): base wrench command (saturated). ``tau`` (7, N m): joint torques (saturated).
    ``f_c`` (N), ``tau_c`` (N m): the laws (19)/(20) before saturation; ``f_c_applied``, ``tau_c_applied``: what
    the saturated base wrench realises (equal to ``f_c``, ``tau_c`` unless saturated). ``w_e_int`` (6): eq. (18).
    ``tau_null`` (7): the null-space term (included in ``tau``). ``x_e`` (6): eq. (15). ``com_error`` (3, m):
    ``p_c - p_cd``. ``lyapunov`` (J): eq. (25), ``nu_int^T M_e* nu_int / 2 + x_e^T K_e x_e / 2`` (unregularised
    ``M_e*``). ``*_saturated``: whether that saturation was active this step. ``strategy``: the law used.
    """

    f_b: np.ndarray
    tau_b: np.ndarray
    tau: np.ndarray
    f_c: np.ndarray
    tau_c: np.ndarray
    f_c_applied: np.ndarray
    tau_c_applied: np.ndarray
    w_e_int: np.ndarray
    tau_null: np.ndarray
    x_e: np.ndarray
    com_error: np.ndarray
    lyapunov: float
    joint_saturated: bool
    base_force_saturated: bool
    base_torque_saturated: bool
    strategy: str
    modes: EndEffectorModes

    @property
    def base_wrench(self) -> np.ndarray:
        """``[f_b; tau_b]`` (6,), ``base_link``, as the plant and ``/satellite/wrench_cmd`` take it."""
        return np.concatenate((self.f_b, self.tau_b))

    @property
    def damping(self) -> np.ndarray:
        """The ``D_e`` used this step (6 x 6), formed on request."""
        return self.modes.damping_matrix()


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a x b`` for 3-vectors in plain float arithmetic (numpy's cross costs ~20 us of Python glue a call)."""
    ax, ay, az = a.tolist()
    bx, by, bz = b.tolist()
    return np.array((ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx))


def quaternion_error(q_wt: np.ndarray, q_we: np.ndarray) -> tuple[np.ndarray, float]:
    """``(eps, eta)`` of ``R_te = R_wt^T R_we`` from world quaternions (x, y, z, w), sign chosen so ``eta >= 0``.

    ``eps`` is the vector part in ``ee_link`` (= T, up to the rotation itself) coordinates; ``2 eps`` is the
    rotational part of the error (15) and ``|2 eps| = 2 sin(theta / 2)`` with ``theta <= pi`` the shorter angle.
    """
    tx, ty, tz, tw = q_wt.tolist()
    ex, ey, ez, ew = q_we.tolist()
    eta = tw * ew + tx * ex + ty * ey + tz * ez
    # vector part of conj(q_wt) * q_we:  tw*v_e - ew*v_t - v_t x v_e
    x = tw * ex - ew * tx - (ty * ez - tz * ey)
    y = tw * ey - ew * ty - (tz * ex - tx * ez)
    z = tw * ez - ew * tz - (tx * ey - ty * ex)
    if eta < 0.0:
        x, y, z, eta = -x, -y, -z, -eta
    return np.array((x, y, z)), eta


def representation_jacobian(eps: np.ndarray, eta: float) -> np.ndarray:
    """``J_{x_e nu_e} = blockdiag(E, eta E + [eps]^)`` (6 x 6), eq. (17) in the sign convention of this module."""
    j = np.eye(6)
    j[3:, 3:] = eta * np.eye(3) + skew(eps)
    return j


def end_effector_error(state: SpaceRobotState, p_wt: np.ndarray, q_wt: np.ndarray) -> tuple[np.ndarray, float]:
    """The error (15) ``x_e`` (6, ``ee_link``: m, dimensionless) of E against a world-fixed target, and ``eta``."""
    eps, eta = quaternion_error(q_wt, state.ee_quaternion)
    x = np.empty(6)
    x[:3] = (state.ee_position - p_wt) @ state.ee_rotation
    x[3:] = 2.0 * eps
    return x, eta


def triangular_map(state: SpaceRobotState, f_c: np.ndarray, tau_c: np.ndarray,
                   w_e_int: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. (27): the actuator commands ``(f_b, tau_b, tau)`` from the task inputs.

    ``f_c, tau_c`` world axes (N, N m), ``w_e,int`` ``ee_link``; returns ``f_b, tau_b`` in ``base_link`` (N, N m)
    and ``tau`` (N m). ``f_b`` depends on ``f_c`` only, ``tau_b`` on ``f_c, tau_c`` only. No null-space term.
    """
    r = state.R_cb
    f_r = f_c @ r  # R_cb^T f_c
    t_r = tau_c @ r
    f_b = f_r
    tau_b = cross3(state.p_bc, f_r) + t_r
    tau = f_r @ state.J_v_bar + t_r @ state.J_w_bar + w_e_int @ state.generalized_jacobian
    return f_b, tau_b, tau


class WorkspaceFixationController:
    """The paper's controller (see the module docstring) with run-time strategy, gains and targets.

    Not thread safe: the node calls it from one callback. Counters: ``steps``, ``saturation_counts`` (steps with
    an active joint / base-force / base-torque saturation) and ``nonfinite_count`` (steps whose command came out
    non-finite and was replaced by zero, i.e. free floating).
    """

    def __init__(self, robot: SpaceRobotModel, gains: ControllerGains | None = None,
                 strategy: str = "com_control") -> None:
        """Build for ``robot`` with ``gains`` (default: the paper's) and ``strategy`` (one of ``STRATEGIES``)."""
        if robot.n < 6:
            raise ValueError(f"the controller needs an arm with at least 6 joints, the model has {robot.n}")
        self.robot = robot
        self._effort = np.asarray(robot.effort_limit, dtype=float).copy()
        self._effort_list = self._effort.tolist()

        if not np.all(self._effort > 0.0):
            raise ValueError(f"robot.effort_limit must be positive, got {self._effort}")
        self._strategy = "com_control"
        self.set_strategy(strategy)
        self._gains = ControllerGains()
        self._apply_gains(gains if gains is not None else ControllerGains())
        self._p_t: np.ndarray | None = None
        self._q_t: np.ndarray | None = None
        self._p_cd: np.ndarray | None = None
        self.steps = 0
        self.saturation_counts = {"joint": 0, "base_force": 0, "base_torque": 0}
        self.nonfinite_count = 0

    # ------------------------------------------------------------------ configuration
    @property
    def strategy(self) -> str:
        """The active strategy name."""
        return self._strategy

    @property
    def gains(self) -> ControllerGains:
        """A copy of the active gains."""
        return ControllerGains(**asdict(self._gains))

    def set_strategy(self, name: str) -> None:
        """Select ``com_control``, ``momentum_dumping`` or ``free_floating`` from the next step on."""
        if not isinstance(name, str) or name not in STRATEGIES:
            raise ValueError(f"unknown strategy {name!r}; expected one of {', '.join(STRATEGIES)}")
        self._strategy = name

    def set_gains(self, **kw: float) -> None:
        """Change any gains by name; everything is validated before anything changes (``ValueError``)."""
        names = {f.name for f in fields(ControllerGains)}
        unknown = sorted(set(kw) - names)
        if unknown:
            raise ValueError(f"unknown gain(s) {unknown}; known: {sorted(names)}")
        new = asdict(self._gains)
        new.update(kw)
        self._apply_gains(ControllerGains(**new))

    def _apply_gains(self, gains: ControllerGains) -> None:
        gains.validate()
        g = ControllerGains(**{k: float(v) for k, v in asdict(gains).items()})
        k = np.array([g.k_e_trans] * 3 + [g.k_e_rot] * 3)
        self._k_diag = k
        self._k_sqrt = np.sqrt(k)
        self._k_sqrt_outer = np.outer(self._k_sqrt, self._k_sqrt)
        self._gains = g

    def set_target(self, position: np.ndarray, quaternion_xyzw: np.ndarray) -> None:
        """Set the end-effector target T: ``position`` (world, m), ``quaternion_xyzw`` (world attitude).

        A quaternion within ``QUAT_TOLERANCE`` of unit norm is normalised; anything else is refused.
        """
        p = np.asarray(position, dtype=float)
        q = np.asarray(quaternion_xyzw, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"target position must be 3 finite numbers (m), got {position!r}")
        if q.shape != (4,) or not np.all(np.isfinite(q)):
            raise ValueError(f"target quaternion must be 4 finite numbers (x, y, z, w), got {quaternion_xyzw!r}")
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > QUAT_TOLERANCE:
            raise ValueError(f"target quaternion must be unit (x, y, z, w), its norm is {norm:.6g}")
        self._p_t = p.copy()
        self._q_t = q / norm

    def set_com_setpoint(self, position: np.ndarray) -> None:
        """Set the CoM set point ``p_cd`` (world, m) of eq. (19)."""
        p = np.asarray(position, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"CoM set point must be 3 finite numbers (m), got {position!r}")
        self._p_cd = p.copy()

    @property
    def target(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The target ``(position, quaternion_xyzw)`` in world, or ``None`` before it is set or captured."""
        if self._p_t is None or self._q_t is None:
            return None
        return self._p_t.copy(), self._q_t.copy()

    @property
    def com_setpoint(self) -> np.ndarray | None:
        """The CoM set point ``p_cd`` (world, m), or ``None`` before it is set or captured."""
        return None if self._p_cd is None else self._p_cd.copy()

    def reset(self) -> None:
        """Forget the targets (recaptured at the next step) and zero the counters."""
        self._p_t = self._q_t = self._p_cd = None
        self.steps = 0
        self.saturation_counts = {"joint": 0, "base_force": 0, "base_torque": 0}
        self.nonfinite_count = 0

    # ------------------------------------------------------------------ the law
    def compute(self, state: SpaceRobotState) -> ControlOutput:
        """One control step from a consistent ``state`` (``robot.state(q, v)``); see the module docstring."""
        g = self._gains
        if self._p_t is None or self._q_t is None:
            self._p_t = state.ee_position.copy()
            self._q_t = state.ee_quaternion.copy()
        if self._p_cd is None:
            self._p_cd = state.com_position.copy()
        strategy = self._strategy

        # --- end-effector error (15) and impedance (18), ee_link coordinates
        eps, eta = quaternion_error(self._q_t, state.ee_quaternion)
        x_e = np.empty(6)
        x_e[:3] = (state.ee_position - self._p_t) @ state.ee_rotation
        x_e[3:] = 2.0 * eps
        kx = self._k_diag * x_e
        # J^T K x with J = blockdiag(E, eta E + [eps]^):  rot part (eta E - [eps]^) K_r 2 eps
        jtkx = kx.copy()
        jtkx[3:] = eta * kx[3:] - cross3(eps, kx[3:])
        modes = EndEffectorModes(state.M_e_star_inv, self._k_sqrt_outer, self._k_sqrt, g.damping_ratio,
                                 g.min_mode_frequency)
        nu_e = state.ee_twist
        nu_int = state.ee_twist_internal
        w_mat = modes.W
        a_e = nu_e @ w_mat  # W^T nu_e
        a_i = nu_int @ w_mat  # W^T nu_int
        w_e_int = -jtkx - w_mat @ (modes.damping_gain * a_e)

        # --- null space: tau_null = -k_null (M_m* qdot - J_m*^T M_e*,reg nu_int)
        j_star = state.generalized_jacobian
        qdot = state.v[6:]
        lam_nu = w_mat @ (a_i / modes.p_reg)
        tau_null = g.k_null * (lam_nu @ j_star - state.M_m_star @ qdot)
        tau_e = w_e_int @ j_star + tau_null

        # --- Lyapunov function (25), unregularised M_e*
        lyap = 0.5 * float(a_i @ (a_i / np.maximum(modes.p, P_FLOOR))) + 0.5 * float(x_e @ kx)

        # --- CoM (19) and momentum dumping (20), world axes; 3-vectors in plain floats (cheaper than numpy)
        pcx, pcy, pcz = state.com_position.tolist()
        dx, dy, dz = self._p_cd.tolist()
        ex, ey, ez = pcx - dx, pcy - dy, pcz - dz
        com_error = np.array((ex, ey, ez))
        base_f_sat = base_t_sat = False
        if strategy == "free_floating":
            f_c = np.zeros(3)
            tau_c = np.zeros(3)
            f_b = np.zeros(3)
            tau_b = np.zeros(3)
            f_c_app, tau_c_app = f_c, tau_c
            tau = tau_e
        else:
            htx, hty, htz, hrx, hry, hrz = state.momentum.tolist()
            kd = g.d_c / self.robot.mass
            fcx, fcy, fcz = -kd * htx, -kd * hty, -kd * htz
            if strategy == "com_control":
                fcx -= g.k_c * ex
                fcy -= g.k_c * ey
                fcz -= g.k_c * ez
            tcx, tcy, tcz = -g.d_hr * hrx, -g.d_hr * hry, -g.d_hr * hrz
            f_c = np.array((fcx, fcy, fcz))
            tau_c = np.array((tcx, tcy, tcz))
            # triangular map (27): f_r = R_cb^T f_c, t_r = R_cb^T tau_c (base_link)
            (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = state.R_cb.tolist()
            frx = r00 * fcx + r10 * fcy + r20 * fcz
            fry = r01 * fcx + r11 * fcy + r21 * fcz
            frz = r02 * fcx + r12 * fcy + r22 * fcz
            trx = r00 * tcx + r10 * tcy + r20 * tcz
            try_ = r01 * tcx + r11 * tcy + r21 * tcz
            trz = r02 * tcx + r12 * tcy + r22 * tcz
            bx, by, bz = state.p_bc.tolist()
            fbx, fby, fbz = frx, fry, frz
            tbx = by * frz - bz * fry + trx
            tby = bz * frx - bx * frz + try_
            tbz = bx * fry - by * frx + trz
            fn = math.sqrt(fbx * fbx + fby * fby + fbz * fbz)
            if fn > g.max_base_force:
                sc = g.max_base_force / fn
                fbx, fby, fbz = fbx * sc, fby * sc, fbz * sc
                base_f_sat = True
            tn = math.sqrt(tbx * tbx + tby * tby + tbz * tbz)
            if tn > g.max_base_torque:
                sc = g.max_base_torque / tn
                tbx, tby, tbz = tbx * sc, tby * sc, tbz * sc
                base_t_sat = True
            f_b = np.array((fbx, fby, fbz))
            tau_b = np.array((tbx, tby, tbz))
            if base_f_sat or base_t_sat:
                # realised centroidal inputs: invert the first two rows of (27)
                frx, fry, frz = fbx, fby, fbz
                trx = tbx - (by * fbz - bz * fby)
                try_ = tby - (bz * fbx - bx * fbz)
                trz = tbz - (bx * fby - by * fbx)
                r = state.R_cb
                f_c_app = r @ f_b
                tau_c_app = r @ np.array((trx, try_, trz))
            else:
                f_c_app, tau_c_app = f_c, tau_c
            tau = (
                np.array((frx, fry, frz)) @ state.J_v_bar
                + np.array((trx, try_, trz)) @ state.J_w_bar
                + tau_e
            )

        # --- joint torque saturation (per joint, robot.effort_limit) and a last guard against non-finite output
        tl = tau.tolist()
        joint_sat = False
        for x, lim in zip(tl, self._effort_list, strict=True):
            if x > lim or x < -lim:
                joint_sat = True
                break
        if joint_sat:
            tau = np.clip(tau, -self._effort, self._effort)
        self.steps += 1
        if not math.isfinite(sum(tl) + float(f_b @ f_b) + float(tau_b @ tau_b)):
            self.nonfinite_count += 1
            tau = np.zeros(self.robot.n)
            f_b = np.zeros(3)
            tau_b = np.zeros(3)
            joint_sat = base_f_sat = base_t_sat = False
        if joint_sat:
            self.saturation_counts["joint"] += 1
        if base_f_sat:
            self.saturation_counts["base_force"] += 1
        if base_t_sat:
            self.saturation_counts["base_torque"] += 1
        return ControlOutput(
            f_b=f_b, tau_b=tau_b, tau=tau, f_c=f_c, tau_c=tau_c, f_c_applied=f_c_app, tau_c_applied=tau_c_app,
            w_e_int=w_e_int, tau_null=tau_null, x_e=x_e, com_error=com_error, lyapunov=lyap,
            joint_saturated=joint_sat, base_force_saturated=base_f_sat, base_torque_saturated=base_t_sat,
            strategy=strategy, modes=modes,
        )
