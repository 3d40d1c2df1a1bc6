"""The planar PCC soft-arm model: kinematics, dynamics and actuation of 001 eq. (11).

``B(q) q'' + (C(q, q') + D) q' + G(q) + K q = A(q, e) + J(q)^T f_ext``

* ``B(q) = sum_i mu_i J_ci^T J_ci`` with ``J_ci`` the Jacobian of the middle of segment ``i``'s chord,
  where its point mass ``mu_i`` sits (001 Table I and eq. 10: for point masses
  ``J_m^T B_xi J_m`` reduces to this sum; no rotational inertia).
* ``C(q, q')`` from the Christoffel symbols of ``B``; for point masses this equals
  ``sum_i mu_i J_ci^T dJ_ci/dt``, so ``dB/dt - 2 C`` is skew-symmetric.
* ``G(q) = dU/dq`` with ``U = -sum_i mu_i g . p_ci`` (``g = params.gravity_vector``).
* ``K = diag(stiffness)``, ``D = diag(damping)`` (001 eq. 11).
* ``A(q, e)``: the generalised force of the actuator efforts ``e`` (see :meth:`PlanarPCC.actuation`).

Everything is vectorised over leading batch dimensions and uses analytic derivatives; the chain is
built from complex chords (see :mod:`sysid.model.kinematics`), so the cost is a few dozen numpy calls per
evaluation whatever the batch size.
"""

from __future__ import annotations

import numpy as np

from sysid.checks import as_array
from sysid.errors import ParameterError
from sysid.model.kinematics import (
    backbone_terms,
    chain,
    frames,
    masks,
    midpoint_jacobian,
    sinc_terms,
    to_real,
)
from sysid.model.params import ArmParams

__all__ = ["PlanarPCC"]


class PlanarPCC:
    """Planar piecewise-constant-curvature arm built from :class:`~sysid.model.params.ArmParams`.

    Parameters
    ----------
    params
        Geometry, masses, stiffness, damping, gravity and actuation.

    Attributes
    ----------
    params : ArmParams
        The parameters the model was built from.
    n : int
        Number of segments (length of ``q``).
    m : int
        Number of actuators (length of ``effort``).

    Notes
    -----
    Conventions: ``q`` ``(..., n)`` [rad] are the degrees of curvature of 001; the base frame is the
    identity and the straight arm points along +x, bending towards +y for ``q > 0``.  Segment indices
    are 0-based and ``s`` [m] is the arc length from a segment's start.

    Actuation (``params.actuation.kind``):

    * ``"segment_torque"``: effort ``e_j`` [N m] acts on segment ``j``; ``A(q, e) = e``.
    * ``"tendon"``: pair ``j`` at offset ``r_j`` [m] ends at segment ``k_j`` (1-based); tendons run
      straight between routing points on consecutive segment-end disks (002 eqs. 12-16).  ``e_j > 0``
      pulls the upper (+y) tendon with ``F = e_j`` [N], ``e_j < 0`` the lower one with ``F = -e_j``;
      the other is slack (002 §2.1).  By virtual work ``tau = -F d ell / dq`` where the chord of
      segment ``i <= k_j`` between routing points is ``ell_+- = 2 sin(q_i/2) (L_i/q_i -+ r_j)``, so

      ``tau_i = r_j cos(q_i/2) e_j - c(q_i) |e_j|``,
      ``c(q) = d/dq [2 L sin(q/2)/q] = L (q cos(q/2) - 2 sin(q/2)) / q^2``

      for ``i < k_j`` (0-based) and 0 beyond.  The ``|e|`` term (the tendon's pull shortening the
      backbone chord) makes ``A`` only positively homogeneous in ``e``.

    Examples
    --------
    >>> from sysid.model.params import arm_001
    >>> arm = PlanarPCC(arm_001())
    >>> arm.inertia(np.zeros(5)).shape
    (5, 5)
    """

    def __init__(self, params: ArmParams) -> None:
        if not isinstance(params, ArmParams):
            raise ParameterError(f"params: expected an ArmParams, got {type(params).__name__}")
        self.params = params
        self.n = params.n_segments
        self.m = params.n_actuators
        self._L = np.asarray(params.lengths, dtype=np.float64)
        self._mu = np.asarray(params.masses, dtype=np.float64)
        self._mu2 = np.concatenate((self._mu, self._mu))[:, None]
        self._k = np.asarray(params.stiffness, dtype=np.float64)
        self._d = np.asarray(params.damping, dtype=np.float64)
        g = params.gravity_vector
        self._g = complex(g[0], g[1])
        self._strict, self._half = masks(self.n)
        self._eye = np.eye(self.n)
        act = params.actuation
        self._tendon = act.kind == "tendon"
        if self._tendon:
            ends = np.asarray(act.tendon_end_segment, dtype=np.int64)
            # mask[i, j]: segment i (0-based) lies on pair j's route (ends at 1-based k_j)
            self._route = (np.arange(self.n)[:, None] < ends[None, :]).astype(np.float64)
            self._r = np.asarray(act.tendon_offset, dtype=np.float64)

    def __repr__(self) -> str:
        return f"PlanarPCC(n={self.n}, m={self.m}, actuation={self.params.actuation.kind!r}, name={self.params.name!r})"

    # ------------------------------------------------------------------ checks
    def _q(self, q: object, name: str = "q") -> np.ndarray:
        return as_array(name, q, (self.n,), hint=f"pass shape (..., {self.n}) [rad]")

    def _effort(self, effort: object) -> np.ndarray:
        return as_array("effort", effort, (self.m,), hint=f"pass one effort per actuator, shape (..., {self.m})")

    def _mass_jac(self, q: np.ndarray, order: int = 1) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        ch = chain(q, self._L, order)
        pc, jac = midpoint_jacobian(ch, self._strict, self._half)
        return ch, pc, jac

    def _bias(self, ch: dict[str, np.ndarray], qd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Chord rates: ``ed = de/dt``, ``ded = d(de)/dt`` and the mass accelerations at ``q'' = 0``."""
        w = 1j * (np.cumsum(qd, axis=-1) - qd)  # 1j * rate of each segment's start angle
        ed = ch["de"] * qd + ch["e"] * w
        ded = ch["dde"] * qd + ch["de"] * w
        edd = ded * qd + ed * w  # d^2 e / dt^2 with q'' = 0
        acc = np.cumsum(edd, axis=-1) - 0.5 * edd
        return ed, ded, acc

    def _hessian(self, ch: dict[str, np.ndarray], jac: np.ndarray) -> np.ndarray:
        """Complex ``(..., n_mass, n_q, n_q)`` second derivatives ``d^2 p_ci / dq_j dq_l``."""
        de, dde, p = ch["de"], ch["dde"], ch["p"]
        # T[j, l] = d(de_j)/dq_l: dde_j on the diagonal, 1j de_j for earlier segments l < j
        t = dde[..., :, None] * self._eye + 1j * de[..., :, None] * self._strict
        # end-point Jacobians Jend[j, l] = de_l + 1j (p_j - p_l) for l <= j
        lower = self._strict + self._eye
        jend = (de[..., None, :] + 1j * (p[..., :, None] - p[..., None, :])) * lower
        h = (t[..., None, :, :] + 1j * (jac[..., :, None, :] - jend[..., None, :, :])) * self._strict[:, :, None]
        return h + 0.5 * t[..., None, :, :] * self._eye[:, :, None]

    # ------------------------------------------------------------------ kinematics
    def frames(self, q: np.ndarray) -> np.ndarray:
        """Base frame and segment-end frames (001 eq. 1 composed).

        Parameters
        ----------
        q : (..., n) [rad]
            Degrees of curvature.

        Returns
        -------
        (..., n + 1, 3, 3)
            Homogeneous transforms [m]; see :func:`sysid.model.kinematics.frames`.
        """
        return frames(self._q(q), self._L)

    def point(self, q: np.ndarray, segment: int, s: float) -> np.ndarray:
        """Backbone point of a segment at an arc length.

        Parameters
        ----------
        q : (..., n) [rad]
            Degrees of curvature.
        segment : int
            0-based segment index.
        s : float [m]
            Arc length from the segment's start, in ``[0, L_segment]``.

        Returns
        -------
        (..., 2) [m]
            Position in the base frame.
        """
        point, _ = backbone_terms(self._q(q), self._L, segment, s, jacobian=False)
        return to_real(point)

    def jacobian(self, q: np.ndarray, segment: int, s: float) -> np.ndarray:
        """Jacobian of :meth:`point` with respect to ``q``.

        Parameters
        ----------
        q : (..., n) [rad]
            Degrees of curvature.
        segment : int
            0-based segment index.
        s : float [m]
            Arc length from the segment's start, in ``[0, L_segment]``.

        Returns
        -------
        (..., 2, n) [m/rad]
            ``d point / d q``; columns beyond ``segment`` are zero.
        """
        _, jac = backbone_terms(self._q(q), self._L, segment, s, jacobian=True)
        return to_real(jac, axis=-2)

    def tip(self, q: np.ndarray) -> np.ndarray:
        """End point of the last segment.

        Parameters
        ----------
        q : (..., n) [rad]
            Degrees of curvature.

        Returns
        -------
        (..., 2) [m]
        """
        return self.point(q, self.n - 1, float(self._L[-1]))

    def tip_jacobian(self, q: np.ndarray) -> np.ndarray:
        """Jacobian of :meth:`tip`.

        Parameters
        ----------
        q : (..., n) [rad]
            Degrees of curvature.

        Returns
        -------
        (..., 2, n) [m/rad]
        """
        return self.jacobian(q, self.n - 1, float(self._L[-1]))

    # ------------------------------------------------------------------ dynamics terms
    def inertia_per_mass(self, q: np.ndarray) -> np.ndarray:
        """Inertia per unit mass of each segment (``B`` is linear in the masses).

        Parameters
        ----------
        q : (..., n) [rad]
            Degrees of curvature.

        Returns
        -------
        (..., n, n, n) [m^2]
            ``[..., i, :, :] = J_ci^T J_ci``, so ``B = sum_i mu_i [..., i, :, :]``.
        """
        _, _, jac = self._mass_jac(self._q(q))
        out = (np.conj(jac[..., :, :, None]) * jac[..., :, None, :]).real
        return 0.5 * (out + np.swapaxes(out, -1, -2))

    def inertia(self, q: np.ndarray) -> np.ndarray:
        """Mass matrix ``B(q) = sum_i mu_i J_ci^T J_ci``.

        Parameters
        ----------
        q : (..., n) [rad]
            Degrees of curvature.

        Returns
        -------
        (..., n, n) [kg m^2]
            Exactly symmetric; positive definite when every mass is positive.
        """
        _, _, jac = self._mass_jac(self._q(q))
        return self._inertia_from_jac(jac)

    def _weighted_gram(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``Re(a^H diag(mu) b)`` for complex ``(..., n_mass, n)`` arrays, in real arithmetic."""
        ar = np.concatenate((a.real, a.imag), axis=-2) * self._mu2
        br = np.concatenate((b.real, b.imag), axis=-2)
        return np.swapaxes(ar, -1, -2) @ br

    def _inertia_from_jac(self, jac: np.ndarray) -> np.ndarray:
        b = self._weighted_gram(jac, jac)
        return 0.5 * (b + np.swapaxes(b, -1, -2))

    def inertia_derivative(self, q: np.ndarray) -> np.ndarray:
        """Analytic derivative of the mass matrix.

        Parameters
        ----------
        q : (..., n) [rad]
            Degrees of curvature.

        Returns
        -------
        (..., n, n, n) [kg m^2/rad]
            ``[..., j, k, l] = d B_jk / d q_l``.
        """
        ch, _, jac = self._mass_jac(self._q(q), order=2)
        h = self._hessian(ch, jac)
        x = np.einsum("i,...ij,...ikl->...jkl", self._mu, np.conj(jac), h).real
        return x + np.swapaxes(x, -3, -2)

    def coriolis(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Coriolis/centrifugal matrix ``C(q, q')``.

        Built from the Christoffel symbols of ``B``; for point masses that is
        ``sum_i mu_i J_ci^T dJ_ci/dt``, and ``dB/dt - 2 C`` is skew-symmetric.

        Parameters
        ----------
        q : (..., n) [rad]
            Degrees of curvature.
        qd : (..., n) [rad/s]
            Curvature rates.

        Returns
        -------
        (..., n, n) [kg m^2/s]
        """
        q = self._q(q)
        qd = self._q(qd, "qd")
        ch, _, jac = self._mass_jac(q, order=2)
        ed, ded, _ = self._bias(ch, qd)
        pend_d = np.cumsum(ed, axis=-1)
        pc_d = pend_d - 0.5 * ed
        jd = ded[..., None, :] * self._half + 1j * (pc_d[..., :, None] - pend_d[..., None, :]) * self._strict
        return self._weighted_gram(jac, jd)

    def coriolis_force(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Coriolis/centrifugal force ``C(q, q') q'`` without forming ``C`` (cheaper).

        Parameters
        ----------
        q : (..., n) [rad]
            Degrees of curvature.
        qd : (..., n) [rad/s]
            Curvature rates.

        Returns
        -------
        (..., n) [N m]
        """
        q = self._q(q)
        qd = self._q(qd, "qd")
        ch, _, jac = self._mass_jac(q, order=2)
        return self._coriolis_force(ch, jac, qd)

    def _coriolis_force(self, ch: dict[str, np.ndarray], jac: np.ndarray, qd: np.ndarray) -> np.ndarray:
        _, _, acc = self._bias(ch, qd)
        return ((self._mu * acc)[..., None, :] @ np.conj(jac))[..., 0, :].real

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Gravity torque ``G(q) = dU/dq``, ``U = -sum_i mu_i g . p_ci``.

        Parameters
        ----------
        q : (..., n) [rad]
            Degrees of curvature.

        Returns
        -------
        (..., n) [N m]
            Zeros on a level plane (``params.gravity is None``).
        """
        _, _, jac = self._mass_jac(self._q(q))
        return self._gravity_from_jac(jac)

    def _gravity_from_jac(self, jac: np.ndarray) -> np.ndarray:
        return -(np.conj(self._g) * (self._mu @ jac)).real

    def gravity_per_mass(self, q: np.ndarray) -> np.ndarray:
        """Gravity torque per unit mass of each segment (``G`` is linear in the masses).

        Parameters
        ----------
        q : (..., n) [rad]
            Degrees of curvature.

        Returns
        -------
        (..., n, n) [N m/kg]
            ``[..., :, i]`` is ``G`` per unit mass of segment ``i``, so ``G = result @ masses``.
        """
        _, _, jac = self._mass_jac(self._q(q))
        return -np.swapaxes((np.conj(self._g) * jac).real, -1, -2)

    def gravity_jacobian(self, q: np.ndarray) -> np.ndarray:
        """Analytic derivative of :meth:`gravity` (the Hessian of ``U``, symmetric).

        Parameters
        ----------
        q : (..., n) [rad]
            Degrees of curvature.

        Returns
        -------
        (..., n, n) [N m/rad]
            ``[..., j, l] = d G_j / d q_l``.
        """
        ch, _, jac = self._mass_jac(self._q(q), order=2)
        h = self._hessian(ch, jac)
        return -(np.conj(self._g) * np.einsum("i,...ijl->...jl", self._mu, h)).real

    def stiffness_torque(self, q: np.ndarray) -> np.ndarray:
        """Elastic torque ``K q``.

        Parameters
        ----------
        q : (..., n) [rad]
            Degrees of curvature.

        Returns
        -------
        (..., n) [N m]
        """
        return self._k * self._q(q)

    def damping_torque(self, qd: np.ndarray) -> np.ndarray:
        """Damping torque ``D q'``.

        Parameters
        ----------
        qd : (..., n) [rad/s]
            Curvature rates.

        Returns
        -------
        (..., n) [N m]
        """
        return self._d * self._q(qd, "qd")

    # ------------------------------------------------------------------ actuation
    def _tendon_terms(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``cos(q/2)`` and ``c(q) = d(chord)/dq = (L/2) sinc'(q/2)`` [m] per segment, ``(..., n)`` each."""
        _, f1, _ = sinc_terms(0.5 * q)
        return np.cos(0.5 * q), 0.5 * self._L * f1

    def actuation_per_actuator(self, q: np.ndarray, effort: np.ndarray) -> np.ndarray:
        """Generalised force of each actuator alone, ``(..., n, m)`` [N m].

        Column ``j`` is the generalised force of effort ``e_j`` with all other efforts zero; the sum
        over the last axis is :meth:`actuation`.  Each column is positively homogeneous in ``e_j``,
        so ``actuation_per_actuator(q, x) @ alpha == actuation(q, alpha * x)`` for ``alpha > 0``.

        Parameters
        ----------
        q : (..., n) [rad]
            Degrees of curvature.
        effort : (..., m)
            Actuator efforts: torques [N m] (``segment_torque``) or tendon forces [N] (``tendon``).

        Returns
        -------
        (..., n, m) [N m]
        """
        q = self._q(q)
        e = self._effort(effort)
        if not self._tendon:
            shape = np.broadcast_shapes(q.shape[:-1], e.shape[:-1]) + (self.n, self.m)
            return np.broadcast_to(e[..., None, :] * self._eye, shape).copy()
        cos_h, c = self._tendon_terms(q)
        cols = (cos_h[..., :, None] * (self._r * e)[..., None, :]
                - c[..., :, None] * np.abs(e)[..., None, :])
        return cols * self._route

    def actuation(self, q: np.ndarray, effort: np.ndarray) -> np.ndarray:
        """Generalised actuation force ``A(q, e)``, ``(..., n)`` [N m] (see the class notes).

        Parameters
        ----------
        q : (..., n) [rad]
            Degrees of curvature.
        effort : (..., m)
            Torques [N m] or tendon forces [N]; broadcast against ``q``'s batch dimensions.

        Returns
        -------
        (..., n) [N m]
        """
        q = self._q(q)
        e = self._effort(effort)
        if not self._tendon:
            return np.broadcast_to(e, np.broadcast_shapes(e.shape, q.shape)).copy()
        cos_h, c = self._tendon_terms(q)
        return cos_h * ((self._r * e) @ self._route.T) - c * (np.abs(e) @ self._route.T)

    def actuation_jacobians(self, q: np.ndarray, effort: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Derivatives of :meth:`actuation`: ``dA/dq`` ``(..., n, n)`` and ``dA/de`` ``(..., n, m)``.

        For tendons ``dA/de`` has a kink at ``e_j = 0`` (unless the pair's segments are straight);
        there it is the mean of the two one-sided derivatives (``sign(0) = 0``).

        Parameters
        ----------
        q : (..., n) [rad]
            Degrees of curvature.
        effort : (..., m)
            Actuator efforts (see :meth:`actuation`).

        Returns
        -------
        d_dq : (..., n, n) [N m/rad]
            ``dA/dq`` (diagonal: segment ``i``'s tendon torque depends on ``q_i`` only).
        d_de : (..., n, m) [N m per effort unit]
            ``dA/de``.
        """
        q = self._q(q)
        e = self._effort(effort)
        shape = np.broadcast_shapes(q.shape[:-1], e.shape[:-1])
        if not self._tendon:
            return np.zeros(shape + (self.n, self.n)), np.broadcast_to(self._eye, shape + (self.n, self.m)).copy()
        f0, f1, f2 = sinc_terms(0.5 * q)
        cos_h, sin_h = np.cos(0.5 * q), np.sin(0.5 * q)
        c, dc = 0.5 * self._L * f1, 0.25 * self._L * f2
        diag = -0.5 * sin_h * ((self._r * e) @ self._route.T) - dc * (np.abs(e) @ self._route.T)
        d_dq = np.broadcast_to(diag[..., :, None] * self._eye, shape + (self.n, self.n)).copy()
        d_de = (cos_h[..., :, None] * self._r - c[..., :, None] * np.sign(e)[..., None, :]) * self._route
        return d_dq, np.broadcast_to(d_de, shape + (self.n, self.m)).copy()

    def external_torque(self, q: np.ndarray, force: np.ndarray, segment: int, s: float) -> np.ndarray:
        """Generalised force ``J(q)^T f`` of a point force on the backbone.

        Parameters
        ----------
        q : (..., n) [rad]
            Degrees of curvature.
        force : (..., 2) [N]
            Force in the base frame.
        segment : int
            0-based segment index.
        s : float [m]
            Arc length from the segment's start, in ``[0, L_segment]``.

        Returns
        -------
        (..., n) [N m]
        """
        f = as_array("force", force, (2,), hint="pass (f_x, f_y) [N] in the base frame")
        jac = self.jacobian(q, segment, s)
        return np.einsum("...an,...a->...n", jac, f)

    def _ext(self, q: np.ndarray, f_ext: np.ndarray | None, f_point: tuple[int, float] | None) -> np.ndarray | float:
        if f_ext is None:
            if f_point is not None:
                raise ParameterError("f_point given without f_ext; pass the force (..., 2) [N] too")
            return 0.0
        segment, s = (self.n - 1, float(self._L[-1])) if f_point is None else f_point
        return self.external_torque(q, f_ext, segment, s)

    # ------------------------------------------------------------------ equations of motion
    def _solve(self, b: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        try:
            if b.ndim == 2 and rhs.ndim == 1:
                return np.linalg.solve(b, rhs)
            return np.linalg.solve(b, rhs[..., None])[..., 0]  # batch dimensions broadcast
        except np.linalg.LinAlgError as err:
            raise ParameterError(
                "masses: the mass matrix B(q) is singular; give every segment a positive mass"
            ) from err

    def forward_dynamics(
        self,
        q: np.ndarray,
        qd: np.ndarray,
        effort: np.ndarray,
        f_ext: np.ndarray | None = None,
        f_point: tuple[int, float] | None = None,
    ) -> np.ndarray:
        """Accelerations ``q''`` from 001 eq. (11), ``(..., n)`` [rad/s^2].

        Parameters
        ----------
        q : (..., n) [rad]
            Degrees of curvature.
        qd : (..., n) [rad/s]
            Curvature rates.
        effort : (..., m)
            Actuator efforts (see :meth:`actuation`).
        f_ext : (..., 2) [N], optional
            External point force in the base frame.
        f_point : (int, float), optional
            ``(segment, s)`` where ``f_ext`` acts; the tip when omitted.

        Returns
        -------
        (..., n) [rad/s^2]
            Solved with ``numpy.linalg.solve``; raises :class:`~sysid.errors.ParameterError` when
            ``B`` is singular (a massless segment).
        """
        q = self._q(q)
        qd = self._q(qd, "qd")
        ch, _, jac = self._mass_jac(q, order=2)
        rhs = (self.actuation(q, effort) + self._ext(q, f_ext, f_point)
               - self._coriolis_force(ch, jac, qd) - self._d * qd
               - self._gravity_from_jac(jac) - self._k * q)
        return self._solve(self._inertia_from_jac(jac), rhs)

    def inverse_dynamics(
        self,
        q: np.ndarray,
        qd: np.ndarray,
        qdd: np.ndarray,
        f_ext: np.ndarray | None = None,
        f_point: tuple[int, float] | None = None,
    ) -> np.ndarray:
        """Generalised force the actuators must supply, ``(..., n)`` [N m].

        ``B q'' + (C + D) q' + G + K q - J^T f_ext`` (001 eq. 11 solved for ``tau``).

        Parameters
        ----------
        q : (..., n) [rad]
            Degrees of curvature.
        qd : (..., n) [rad/s]
            Curvature rates.
        qdd : (..., n) [rad/s^2]
            Curvature accelerations.
        f_ext : (..., 2) [N], optional
            External point force in the base frame.
        f_point : (int, float), optional
            ``(segment, s)`` where ``f_ext`` acts; the tip when omitted.

        Returns
        -------
        (..., n) [N m]
        """
        q = self._q(q)
        qd = self._q(qd, "qd")
        qdd = self._q(qdd, "qdd")
        ch, _, jac = self._mass_jac(q, order=2)
        bq = (self._inertia_from_jac(jac) @ qdd[..., None])[..., 0]
        return (bq + self._coriolis_force(ch, jac, qd) + self._d * qd + self._gravity_from_jac(jac)
                + self._k * q - self._ext(q, f_ext, f_point))

    def energy(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Kinetic, elastic and gravitational energy.

        Parameters
        ----------
        q : (..., n) [rad]
            Degrees of curvature.
        qd : (..., n) [rad/s]
            Curvature rates.

        Returns
        -------
        kinetic, elastic, gravitational : (...) [J] each
            ``q'^T B q' / 2``, ``q^T K q / 2`` and ``-sum_i mu_i g . p_ci`` (zero at the base height).
        """
        q = self._q(q)
        qd = self._q(qd, "qd")
        _, pc, jac = self._mass_jac(q)
        vel = (jac @ qd[..., None])[..., 0]
        kinetic = 0.5 * np.sum(self._mu * (vel.real**2 + vel.imag**2), axis=-1)
        elastic = 0.5 * np.sum(self._k * q * q, axis=-1)
        grav = -np.sum(self._mu * (np.conj(self._g) * pc).real, axis=-1)
        return kinetic, elastic, grav

    def momentum(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Generalised momentum ``p = B(q) q'`` (used by momentum-based contact observers).

        Parameters
        ----------
        q : (..., n) [rad]
            Degrees of curvature.
        qd : (..., n) [rad/s]
            Curvature rates.

        Returns
        -------
        (..., n) [kg m^2/s]
        """
        qd = self._q(qd, "qd")
        return (self.inertia(q) @ qd[..., None])[..., 0]

    def linearize(self, q0: np.ndarray, effort0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """State-space Jacobians at rest, state ``x = [q, q']``.

        ``x' = f(x, e)`` with ``f = [q', q''(q, q', e)]``; returns ``A = df/dx`` and ``B = df/de``
        at ``(q0, q' = 0, effort0)``.  ``q0`` need not be an equilibrium (the ``dB/dq q''`` term is
        kept).

        Parameters
        ----------
        q0 : (..., n) [rad]
            Configuration.
        effort0 : (..., m), optional
            Efforts (zeros when omitted).

        Returns
        -------
        A : (..., 2n, 2n)
            ``[[0, I], [dq''/dq, -B^-1 D]]`` [1/s^2, 1/s].
        Bmat : (..., 2n, m)
            ``[[0], [B^-1 dA/de]]``.
        """
        q0 = self._q(q0, "q0")
        e0 = np.zeros(self.m) if effort0 is None else self._effort(effort0)
        ch, _, jac = self._mass_jac(q0, order=2)
        bmat = self._inertia_from_jac(jac)
        h = self._hessian(ch, jac)
        x = np.einsum("i,...ij,...ikl->...jkl", self._mu, np.conj(jac), h).real
        db = x + np.swapaxes(x, -3, -2)  # [j, k, l] = d B_jk / d q_l
        dg = -(np.conj(self._g) * np.einsum("i,...ijl->...jl", self._mu, h)).real
        da_dq, da_de = self.actuation_jacobians(q0, e0)
        rhs = self.actuation(q0, e0) - self._gravity_from_jac(jac) - self._k * q0
        qdd0 = self._solve(bmat, rhs)
        dr = da_dq - dg - np.diag(self._k) - np.einsum("...jkl,...k->...jl", db, qdd0)
        shape = np.broadcast_shapes(bmat.shape[:-2], da_de.shape[:-2])
        bmat = np.broadcast_to(bmat, shape + (self.n, self.n))
        lower_q = np.linalg.solve(bmat, np.broadcast_to(dr, shape + (self.n, self.n)))
        lower_qd = np.linalg.solve(bmat, np.broadcast_to(-np.diag(self._d), shape + (self.n, self.n)))
        lower_e = np.linalg.solve(bmat, np.broadcast_to(da_de, shape + (self.n, self.m)))
        n = self.n
        a = np.zeros(shape + (2 * n, 2 * n))
        a[..., :n, n:] = self._eye
        a[..., n:, :n] = lower_q
        a[..., n:, n:] = lower_qd
        b_out = np.zeros(shape + (2 * n, self.m))
        b_out[..., n:, :] = lower_e
        return a, b_out
