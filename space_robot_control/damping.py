"""End-effector damping design by double diagonalisation (the paper's ref. [12]), regularised at singularities.

Giordano et al., "Workspace fixation for free-floating space robot operations", eq. (18): the end-effector
impedance ``w_e,int = -J^T K_e x_e - D_e nu_e`` with ``D_e`` "designed by the method in [12]" (Albu-Schaeffer,
Ott, Frese, Hirzinger, "Cartesian impedance control of redundant robots: recent results with the DLR-light-
weight-arms", ICRA 2003). The double-diagonalisation design finds a non-singular ``Q`` with

    M_e* = Q^T Q,    K_e = Q^T K0 Q  (K0 diagonal),    D_e = 2 Q^T diag(zeta sqrt(K0_ii)) Q,

so that in the modal coordinates ``z = Q x`` the linearised end-effector dynamics is six decoupled unit-mass
oscillators ``z_i'' + 2 zeta sqrt(K0_ii) z_i' + K0_ii z_i = 0``, each with damping ratio ``zeta`` and natural
frequency ``omega_i = sqrt(K0_ii)``.

Closed form used here (``K_e`` diagonal, so ``K_e^(1/2)`` is trivial): with the *inverse* inertia
``M_e*^-1 = J_m* M_m*^-1 J_m*^T`` (finite everywhere, also at singularities), let

    P = K_e^(1/2) M_e*^-1 K_e^(1/2) = U diag(p) U^T      (one symmetric 6 x 6 eigendecomposition).

Then ``Q = diag(p)^(-1/2) U^T K_e^(1/2)``, ``K0 = diag(p)`` (so ``p_i = omega_i^2``, the squared modal
frequencies), and with ``W = K_e^(1/2) U``:

    M_e* = W diag(1/p) W^T,    D_e = W diag(2 zeta / sqrt(p)) W^T.

Singularities: at a singularity of ``J_m*`` one ``p_i -> 0`` (the modal mass ``k_i / p_i`` is unbounded) and
the exact design would ask for unbounded damping ``2 zeta k_i / omega_i``. The design is therefore made on the
regularised frequencies ``p_reg = max(p, omega_min^2)``: modes faster than ``omega_min`` (all of them in the
normal workspace: 6 to 33 rad/s at the home pose with the paper's gains) get exactly the ratio ``zeta``; a
near-singular mode gets the damping a mode of frequency ``omega_min`` would need, i.e. ``D_e`` is capped at
``2 zeta k_max / omega_min`` (1400 N s/m for 1000 N/m, zeta 0.7, omega_min 1 rad/s). That mode is then
under-damped relative to ``zeta``, but its inertia is huge and ``J_m*^T`` hardly maps any wrench along it into
torque anyway (loss of actuation in the singular direction, paper Sec. IV-B), so nothing is lost; and the
command stays finite, which the exact design would not. The same factors give the regularised ``M_e*`` used for
the dynamically consistent null-space projector (:mod:`space_robot_control.control`).
"""

from __future__ import annotations

import numpy as np

try:  # the LAPACK gufunc behind np.linalg.eigh, without ~5 us of wrapper (type checks, errstate)
    from numpy.linalg._umath_linalg import eigh_lo as eigh_lower
except ImportError:  # pragma: no cover - other numpy layouts
    eigh_lower = np.linalg.eigh
"""``(eigenvalues ascending, eigenvectors)`` of a symmetric matrix from its lower triangle (``np.linalg.eigh``)."""

P_FLOOR = 1e-300
"""Lower bound on a modal ``p_i`` when the *unregularised* inertia is evaluated (for the Lyapunov function)."""


class EndEffectorModes:
    """The double-diagonalisation factors of one configuration (see the module docstring).

    Attributes: ``W`` (6 x 6, ``K_e^(1/2) U``), ``p`` (squared modal frequencies, 1/s^2, ascending, may be ~0 or
    slightly negative from round-off at a singularity), ``p_reg`` (``max(p, omega_min^2)``), ``damping_gain``
    (``2 zeta / sqrt(p_reg)``), so ``D_e = W diag(damping_gain) W^T``.
    """

    __slots__ = ("W", "damping_gain", "p", "p_reg")

    def __init__(self, m_e_inv: np.ndarray, k_sqrt_outer: np.ndarray, k_sqrt: np.ndarray, zeta: float,
                 omega_min: float) -> None:
        """Decompose ``m_e_inv = M_e*^-1`` (6 x 6, ``ee_link`` twist coordinates) for ``K_e = diag(k_sqrt^2)``.

        ``k_sqrt_outer`` is ``outer(k_sqrt, k_sqrt)`` (precomputed by the caller when the gains change);
        ``zeta`` is the damping ratio, ``omega_min`` (rad/s) the regularisation frequency.
        """
        p, u = eigh_lower(m_e_inv * k_sqrt_outer)
        self.p = p
        self.p_reg = np.maximum(p, omega_min * omega_min)
        self.W = k_sqrt[:, None] * u
        self.damping_gain = (2.0 * zeta) / np.sqrt(self.p_reg)

    @classmethod
    def from_factors(cls, p: np.ndarray, w: np.ndarray, p_reg: np.ndarray,
                     damping_gain: np.ndarray) -> EndEffectorModes:
        """Wrap factors already computed as in :meth:`__init__` (the controller's fast path); no checks."""
        self = cls.__new__(cls)
        self.p = p
        self.W = w
        self.p_reg = p_reg
        self.damping_gain = damping_gain
        return self

    def damp(self, nu: np.ndarray) -> np.ndarray:
        """``D_e nu`` (N, N m) for a twist ``nu`` in ``ee_link`` coordinates, without forming ``D_e``."""
        w = self.W
        return w @ (self.damping_gain * (nu @ w))

    def damping_matrix(self) -> np.ndarray:
        """The designed damping ``D_e`` (6 x 6, symmetric positive definite; N s/m, N m s/rad blocks)."""
        w = self.W
        return (w * self.damping_gain) @ w.T

    def inertia_matrix(self, regularised: bool = True) -> np.ndarray:
        """``M_e*`` (6 x 6); with ``regularised`` the near-singular modal masses are capped at ``k/omega_min^2``."""
        w = self.W
        p = self.p_reg if regularised else np.maximum(self.p, P_FLOOR)
        return (w / p) @ w.T


def design_damping(m_e_inv: np.ndarray, k_diag: np.ndarray, zeta: float, omega_min: float) -> np.ndarray:
    """Convenience: the damping ``D_e`` of ref. [12] for ``M_e*^-1 = m_e_inv`` and ``K_e = diag(k_diag)``.

    ``k_diag`` must be positive (N/m, N m/rad); ``zeta`` is the damping ratio; ``omega_min`` (rad/s) the
    regularisation frequency described in the module docstring.
    """
    k_diag = np.asarray(k_diag, dtype=float)
    if k_diag.shape != (6,) or not np.all(k_diag > 0.0) or not np.all(np.isfinite(k_diag)):
        raise ValueError(f"k_diag must be 6 positive finite stiffnesses, got {k_diag}")
    ks = np.sqrt(k_diag)
    return EndEffectorModes(np.asarray(m_e_inv, dtype=float), np.outer(ks, ks), ks, zeta, omega_min).damping_matrix()
