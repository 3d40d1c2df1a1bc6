"""The spatial PCC soft-arm model in the parametrisation of 000: dynamics, actuation, loads.

``B(q) q'' + (C(q, q') + D) q' + G(q) + K q = A(q, e) + J(q)^T f_ext``   (001 eq. 11, in 3D)

with ``q = (dx_1, dy_1, dL_1, ...)`` [m] of 000 (Della Santina, Bicchi, Rus, RA-L 2020; kinematics
in :mod:`sysid.model.spatial_kinematics`, parameters in :mod:`sysid.model.spatial_params`):

* ``B(q) = sum_e mu_e J_e^T J_e``: ``J_e`` is the Jacobian of mass element ``e`` (a point mass at
  each segment's chord midpoint or end, or Gauss-Legendre points along the arc), as 001 eq. (10)
  reduces to for point masses (no rotational inertia).  It is full rank at the straight
  configuration (000: ``B -> mu diag(L^2/4, L^2/4, 1)`` for a unit ``d`` and the mass at the end).
* ``C(q, q') = sum_e mu_e J_e^T dJ_e/dt``; for point masses this equals the Christoffel form
  ``C_kj = sum_i Gamma_ijk q'_i`` (``Gamma_ijk = J_k . d^2x/dq_i dq_j``), so ``dB/dt - 2 C`` is
  skew-symmetric.
* ``G(q) = dU/dq``, ``U = -sum_e mu_e g . x_e``.
* ``K = diag(k_b/d^2, k_b/d^2, k_e)``, ``D = diag(beta_b/d^2, beta_b/d^2, beta_e)`` per segment
  (000, "full rank and linear impedance").
* ``A(q, e)``, by virtual work on the actuator's length ``ell(q)``:

  - a chamber at angle ``phi``, centroid radius ``r`` and area ``S`` in segment ``i`` has the
    length ``ell = L0 + dL - (r/d)(dx cos phi + dy sin phi)`` (the fibre at ``r`` of a
    constant-curvature segment; exact, linear in ``q``), so its pressure ``p`` gives
    ``tau = p S d ell/dq``: the elongation force ``p S`` and the bending moment ``p S r``
    (pressure x area x lever), turned away from the chamber;
  - a tendon at angle ``phi`` and radius ``r`` runs straight between its routing points
    ``rho = r (0, cos phi, sin phi)`` on the disks at the segment ends (002 eqs. 12-16):
    ``ell = sum_{i < k} |t_i + R_i rho - rho|`` and ``tau = -F d ell/dq`` for the tension
    ``F = max(e, 0)`` (tendons only pull; this equals 002's disk forces and torques, eqs. 17-18,
    mapped through the disk Jacobians);
  - a bending moment ``M`` towards angle ``phi`` on segment ``i``: ``tau = (M/d)(cos phi, sin phi, 0)``
    (the work ``M dtheta`` with ``theta = |(dx, dy)|/d``; 001's ``tau`` for ``phi = 0``).

* ``J(q)^T f_ext``: a force (and optionally a moment) at any backbone point ``(segment, s)``
  through the point's Jacobian.

Everything is vectorised over leading batch dimensions and uses analytic derivatives.
"""

from __future__ import annotations

import numpy as np

from sysid.checks import as_array
from sysid.errors import ParameterError
from sysid.model.spatial_kinematics import SpatialChain, spatial_segment_terms
from sysid.model.spatial_params import SpatialArmParams

__all__ = ["SpatialPCC"]


class SpatialPCC:
    """Spatial piecewise-constant-curvature arm built from :class:`SpatialArmParams`.

    Parameters
    ----------
    params
        Geometry, masses, stiffness, damping, gravity and actuation.

    Attributes
    ----------
    params : SpatialArmParams
        The parameters the model was built from.
    n : int
        Number of segments.
    nq : int
        Number of generalised coordinates ``3 n`` (length of ``q``).
    m : int
        Number of actuators (length of ``effort``).

    Examples
    --------
    >>> from sysid.model.spatial_params import sopra_like
    >>> arm = SpatialPCC(sopra_like(2))
    >>> arm.inertia(np.zeros(6)).shape
    (6, 6)
    """

    def __init__(self, params: SpatialArmParams) -> None:
        if not isinstance(params, SpatialArmParams):
            raise ParameterError(f"params: expected a SpatialArmParams, got {type(params).__name__}")
        self.params = params
        self.n = params.n_segments
        self.nq = 3 * self.n
        self.m = params.n_actuators
        self._L0 = np.asarray(params.lengths, dtype=np.float64)
        self._d = np.asarray(params.chamber_distance, dtype=np.float64)
        self._k = params.stiffness_diagonal()
        self._damp = params.damping_diagonal()
        self._g = params.gravity_vector
        # mass elements: element e sits at sum_p W[e, p] x(point p); points are (segment, s)
        points: list[tuple[int, float]] = []
        rows: list[dict[int, float]] = []
        mu: list[float] = []

        def index(seg: int, s: float) -> int:
            if s == 0.0 and seg > 0:  # a segment's start is the previous segment's end
                seg, s = seg - 1, 1.0
            if (seg, s) not in points:
                points.append((seg, s))
            return points.index((seg, s))

        for i in range(self.n):
            mi = float(params.masses[i])
            if params.mass_model == "chord_midpoint":
                # the base point (segment 0, s = 0) never moves and sits at the origin: it adds nothing
                rows.append({index(i, 1.0): 0.5} if i == 0 else {index(i, 0.0): 0.5, index(i, 1.0): 0.5})
                mu.append(mi)
            elif params.mass_model == "end":
                rows.append({index(i, 1.0): 1.0})
                mu.append(mi)
            else:
                nodes, weights = np.polynomial.legendre.leggauss(params.quadrature_points)
                for x, w in zip(nodes, weights):
                    rows.append({index(i, float(0.5 * (x + 1.0))): 1.0})
                    mu.append(mi * 0.5 * float(w))
        self._points = points
        self._W = np.zeros((len(rows), len(points)))
        for e, row in enumerate(rows):
            for p, c in row.items():
                self._W[e, p] = c
        self._mu = np.asarray(mu)
        act = params.actuation
        self._kind = act.kind
        seg0 = np.asarray(act.segment, dtype=np.int64) - 1
        ca, sa = np.cos(act.angle_rad), np.sin(act.angle_rad)
        self._A = np.zeros((self.nq, self.m))  # constant actuation matrix (chambers, moments)
        cols = np.arange(self.m)
        if act.kind == "chamber":
            lever = act.radius_m / self._d[seg0]
            self._A[3 * seg0, cols] = -act.area_m2 * lever * ca
            self._A[3 * seg0 + 1, cols] = -act.area_m2 * lever * sa
            self._A[3 * seg0 + 2, cols] = act.area_m2
        elif act.kind == "segment_torque":
            self._A[3 * seg0, cols] = ca / self._d[seg0]
            self._A[3 * seg0 + 1, cols] = sa / self._d[seg0]
        else:
            # routing points rho_j (m, 3) and route[i, j]: segment i lies on tendon j's path
            self._rho = np.stack([np.zeros(self.m), act.radius_m * ca, act.radius_m * sa], axis=-1)
            self._route = (np.arange(self.n)[:, None] <= seg0[None, :]).astype(np.float64)

    def __repr__(self) -> str:
        return (f"SpatialPCC(n={self.n}, m={self.m}, actuation={self._kind!r}, "
                f"mass_model={self.params.mass_model!r}, name={self.params.name!r})")

    # ------------------------------------------------------------------ checks and kinematics
    def _q(self, q: object, name: str = "q") -> np.ndarray:
        return as_array(name, q, (self.nq,), hint=f"pass (dx_1, dy_1, dL_1, ...) with shape (..., {self.nq}) [m]")

    def _effort(self, effort: object) -> np.ndarray:
        return as_array("effort", effort, (self.m,), hint=f"pass one effort per actuator, shape (..., {self.m})")

    def _chain(self, q: np.ndarray, order: int) -> SpatialChain:
        return SpatialChain(q.reshape(q.shape[:-1] + (self.n, 3)), self._d, self._L0, order)

    def _point_args(self, segment: object, s: object) -> tuple[int, float]:
        if isinstance(segment, bool) or not isinstance(segment, (int, np.integer)) or not 0 <= int(segment) < self.n:
            raise ParameterError(f"segment: expected a 0-based segment index in 0..{self.n - 1}, got {segment!r}")
        try:
            sf = float(s)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            sf = float("nan")
        if not 0.0 <= sf <= 1.0:
            raise ParameterError(f"s: expected an arc fraction in [0, 1] of segment {segment}, got {s!r}")
        return int(segment), sf

    def mass_kinematics(self, q: np.ndarray, order: int = 1) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Positions, Jacobians and Hessians of the mass elements.

        Parameters
        ----------
        q : (..., 3n) [m]
            Configuration.
        order : {0, 1, 2}
            Highest derivative returned.

        Returns
        -------
        x : (..., n_e, 3) [m]
            Element positions.
        jac : (..., n_e, 3, 3n) or None
            ``d x_e / d q``.
        hess : (..., n_e, 3, 3n, 3n) [1/m] or None
            ``d^2 x_e / d q_a d q_b``.
        """
        q = self._q(q)
        ch = self._chain(q, order)
        res = ch.points(self._points)
        x = np.einsum("ep,...pi->...ei", self._W, np.stack([r[0][..., :3, 3] for r in res], axis=-2))
        if order < 1:
            return x, None, None
        jac = np.einsum("ep,...pij->...eij", self._W, np.stack([r[1] for r in res], axis=-3))
        if order < 2:
            return x, jac, None
        hess = np.einsum("ep,...pijk->...eijk", self._W, np.stack([r[2] for r in res], axis=-4))
        return x, jac, hess

    def mass_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The backbone points the mass elements are built from.

        Returns
        -------
        segment : (P,) int
            0-based segment of each point.
        s : (P,)
            Arc fraction of each point.
        weights : (n_e, P)
            Element ``e`` sits at ``sum_p weights[e, p] x_p``.
        """
        seg = np.array([p[0] for p in self._points], dtype=np.int64)
        s = np.array([p[1] for p in self._points], dtype=np.float64)
        return seg, s, self._W.copy()

    @property
    def mass_elements(self) -> np.ndarray:
        """``(n_e,)`` masses of the elements [kg] (their sum per segment is ``params.masses``)."""
        return self._mu.copy()

    def frames(self, q: np.ndarray) -> np.ndarray:
        """Base and segment-end frames, ``(..., n + 1, 4, 4)`` (x axis tangent).

        Parameters
        ----------
        q : (..., 3n) [m]
            Configuration.
        """
        return self._chain(self._q(q), 0).frames

    def pose(self, q: np.ndarray, segment: int, s: float) -> np.ndarray:
        """World pose ``(..., 4, 4)`` of the backbone point at arc fraction ``s`` of ``segment``.

        Parameters
        ----------
        q : (..., 3n) [m]
            Configuration.
        segment : int
            0-based segment index.
        s : float
            Arc fraction in ``[0, 1]``.
        """
        i, sf = self._point_args(segment, s)
        return self._chain(self._q(q), 0).point(i, sf)[0]

    def point(self, q: np.ndarray, segment: int, s: float) -> np.ndarray:
        """Position ``(..., 3)`` [m] of the backbone point ``(segment, s)`` (see :meth:`pose`)."""
        return self.pose(q, segment, s)[..., :3, 3]

    def jacobian(self, q: np.ndarray, segment: int, s: float, angular: bool = False) -> np.ndarray:
        """Jacobian of :meth:`point` (and of the point frame's orientation).

        Parameters
        ----------
        q : (..., 3n) [m]
            Configuration.
        segment : int
            0-based segment index.
        s : float
            Arc fraction in ``[0, 1]``.
        angular : bool
            Append the angular Jacobian (world angular velocity per unit ``q'``).

        Returns
        -------
        (..., 3, 3n) [-] or (..., 6, 3n) ([-] and [rad/m])
        """
        i, sf = self._point_args(segment, s)
        ch = self._chain(self._q(q), 1)
        jac = ch.point(i, sf)[1]
        return np.concatenate([jac, ch.angular_jacobian(i, sf)], axis=-2) if angular else jac

    def tip(self, q: np.ndarray) -> np.ndarray:
        """Tip position ``(..., 3)`` [m]."""
        return self.point(q, self.n - 1, 1.0)

    def tip_jacobian(self, q: np.ndarray) -> np.ndarray:
        """Tip Jacobian ``(..., 3, 3n)``."""
        return self.jacobian(q, self.n - 1, 1.0)

    # ------------------------------------------------------------------ dynamics terms
    def _gram(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``sum_e mu_e a_e^T b_e`` for ``(..., n_e, 3, k)`` arrays."""
        return np.einsum("e,...eia,...eib->...ab", self._mu, a, b)

    def inertia(self, q: np.ndarray) -> np.ndarray:
        """Mass matrix ``B(q) = sum_e mu_e J_e^T J_e``, ``(..., 3n, 3n)`` [kg].

        Parameters
        ----------
        q : (..., 3n) [m]
            Configuration.
        """
        _, jac, _ = self.mass_kinematics(q, 1)
        b = self._gram(jac, jac)
        return 0.5 * (b + np.swapaxes(b, -1, -2))

    def inertia_derivative(self, q: np.ndarray) -> np.ndarray:
        """``[..., j, k, l] = d B_jk / d q_l``, ``(..., 3n, 3n, 3n)`` [kg/m].

        Parameters
        ----------
        q : (..., 3n) [m]
            Configuration.
        """
        _, jac, hess = self.mass_kinematics(q, 2)
        x = np.einsum("e,...eij,...eikl->...jkl", self._mu, jac, hess)
        return x + np.swapaxes(x, -3, -2)

    def coriolis(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Coriolis/centrifugal matrix ``C(q, q') = sum_e mu_e J_e^T dJ_e/dt``, ``(..., 3n, 3n)`` [kg/s].

        Parameters
        ----------
        q : (..., 3n) [m]
            Configuration.
        qd : (..., 3n) [m/s]
            Rates.
        """
        qd = self._q(qd, "qd")
        _, jac, hess = self.mass_kinematics(q, 2)
        jdot = np.einsum("...eiab,...b->...eia", hess, qd)
        return self._gram(jac, jdot)

    def _coriolis_force(self, jac: np.ndarray, hess: np.ndarray, qd: np.ndarray) -> np.ndarray:
        acc = np.einsum("...eiab,...a,...b->...ei", hess, qd, qd)
        return np.einsum("e,...eia,...ei->...a", self._mu, jac, acc)

    def coriolis_force(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """``C(q, q') q'`` ``(..., 3n)`` [N] without forming ``C``.

        Parameters
        ----------
        q : (..., 3n) [m]
            Configuration.
        qd : (..., 3n) [m/s]
            Rates.
        """
        qd = self._q(qd, "qd")
        _, jac, hess = self.mass_kinematics(q, 2)
        return self._coriolis_force(jac, hess, qd)

    def _gravity_from_jac(self, jac: np.ndarray) -> np.ndarray:
        return -np.einsum("e,...eia,i->...a", self._mu, jac, self._g)

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Gravity force ``G(q) = dU/dq``, ``U = -sum_e mu_e g . x_e``, ``(..., 3n)`` [N].

        Parameters
        ----------
        q : (..., 3n) [m]
            Configuration.
        """
        _, jac, _ = self.mass_kinematics(q, 1)
        return self._gravity_from_jac(jac)

    def gravity_jacobian(self, q: np.ndarray) -> np.ndarray:
        """``dG/dq`` (the Hessian of ``U``), ``(..., 3n, 3n)`` [N/m].

        Parameters
        ----------
        q : (..., 3n) [m]
            Configuration.
        """
        _, _, hess = self.mass_kinematics(q, 2)
        return -np.einsum("e,...eiab,i->...ab", self._mu, hess, self._g)

    def stiffness_force(self, q: np.ndarray) -> np.ndarray:
        """Elastic force ``K q`` ``(..., 3n)`` [N]."""
        return self._k * self._q(q)

    def damping_force(self, qd: np.ndarray) -> np.ndarray:
        """Damping force ``D q'`` ``(..., 3n)`` [N]."""
        return self._damp * self._q(qd, "qd")

    # ------------------------------------------------------------------ actuation
    def _tendon_terms(self, q: np.ndarray, order: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Per-segment tendon chord lengths ``(..., n, m)``, gradients ``(..., n, m, 3)``, Hessians."""
        q3 = q.reshape(q.shape[:-1] + (self.n, 3))
        t, dt, d2t = spatial_segment_terms(q3, self._d, self._L0, 1.0, max(order, 1))
        rho = self._rho  # (m, 3)
        c = t[..., None, :3, 3] + np.einsum("...ij,mj->...mi", t[..., :3, :3], rho) - rho  # (..., n, m, 3)
        ln = np.linalg.norm(c, axis=-1)
        dc = dt[..., None, :, :3, 3] + np.einsum("...kij,mj->...mki", dt[..., :3, :3], rho)  # (..., n, m, 3, 3)
        grad = np.einsum("...mi,...mki->...mk", c, dc) / ln[..., None]
        if order < 2:
            return ln, grad, None
        d2c = d2t[..., None, :, :, :3, 3] + np.einsum("...klij,mj->...mkli", d2t[..., :3, :3], rho)
        hess = (np.einsum("...mki,...mli->...mkl", dc, dc) + np.einsum("...mi,...mkli->...mkl", c, d2c)
                - grad[..., :, None] * grad[..., None, :]) / ln[..., None, None]
        return ln, grad, hess

    def tendon_lengths(self, q: np.ndarray) -> np.ndarray:
        """Length of every tendon between the base disk and its anchor, ``(..., m)`` [m].

        Parameters
        ----------
        q : (..., 3n) [m]
            Configuration (tendon actuation only).
        """
        self._need_tendons()
        ln, _, _ = self._tendon_terms(self._q(q), 1)
        return np.einsum("...im,im->...m", ln, self._route)

    def tendon_jacobian(self, q: np.ndarray) -> np.ndarray:
        """``d ell_j / d q``, ``(..., m, 3n)`` [-].

        Parameters
        ----------
        q : (..., 3n) [m]
            Configuration (tendon actuation only).
        """
        self._need_tendons()
        _, grad, _ = self._tendon_terms(self._q(q), 1)
        g = grad * self._route[..., None]  # (..., n, m, 3)
        return np.swapaxes(g, -3, -2).reshape(g.shape[:-3] + (self.m, self.nq))

    def _need_tendons(self) -> None:
        if self._kind != "tendon":
            raise ParameterError(f"tendon lengths need actuation kind 'tendon', this arm has {self._kind!r}")

    def actuation_matrix(self, q: np.ndarray) -> np.ndarray:
        """``(..., 3n, m)``: generalised force per unit effort of each actuator.

        Constant for chambers and moments; for tendons ``-d ell_j/dq`` (valid for a pulling tendon,
        a slack one gives 0, see :meth:`actuation`).

        Parameters
        ----------
        q : (..., 3n) [m]
            Configuration.
        """
        q = self._q(q)
        if self._kind != "tendon":
            return np.broadcast_to(self._A, q.shape[:-1] + self._A.shape).copy()
        return -np.swapaxes(self.tendon_jacobian(q), -1, -2)

    def actuation(self, q: np.ndarray, effort: np.ndarray) -> np.ndarray:
        """Generalised actuation force ``A(q, e)``, ``(..., 3n)`` [N] (see the module notes).

        Parameters
        ----------
        q : (..., 3n) [m]
            Configuration.
        effort : (..., m)
            Pressures [Pa], tendon tensions [N] (``max(e, 0)`` acts) or moments [N m].
        """
        e = self._effort(effort)
        if self._kind == "tendon":
            e = np.maximum(e, 0.0)
        return (self.actuation_matrix(q) @ e[..., None])[..., 0]

    def actuation_jacobians(self, q: np.ndarray, effort: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``dA/dq`` ``(..., 3n, 3n)`` and ``dA/de`` ``(..., 3n, m)``.

        For tendons ``dA/de`` is ``-d ell/dq`` where ``e > 0``, 0 where slack (one-sided at 0).

        Parameters
        ----------
        q : (..., 3n) [m]
            Configuration.
        effort : (..., m)
            Efforts (see :meth:`actuation`).
        """
        q = self._q(q)
        e = self._effort(effort)
        shape = np.broadcast_shapes(q.shape[:-1], e.shape[:-1])
        if self._kind != "tendon":
            return np.zeros(shape + (self.nq, self.nq)), np.broadcast_to(self._A, shape + self._A.shape).copy()
        f = np.maximum(e, 0.0)
        _, _, hess = self._tendon_terms(q, 2)  # (..., n, m, 3, 3)
        blocks = -np.einsum("...imkl,...m,im->...ikl", hess, f, self._route)
        d_dq = np.zeros(shape + (self.nq, self.nq))
        for i in range(self.n):
            d_dq[..., 3 * i: 3 * i + 3, 3 * i: 3 * i + 3] = blocks[..., i, :, :]
        d_de = self.actuation_matrix(q) * (e > 0.0)[..., None, :]
        return d_dq, np.broadcast_to(d_de, shape + (self.nq, self.m)).copy()

    def external_force(self, q: np.ndarray, force: np.ndarray, segment: int, s: float,
                       moment: np.ndarray | None = None) -> np.ndarray:
        """Generalised force ``J^T f`` (+ ``J_w^T m``) of a load at a backbone point, ``(..., 3n)`` [N].

        Parameters
        ----------
        q : (..., 3n) [m]
            Configuration.
        force : (..., 3) [N]
            Force in the base frame.
        segment : int
            0-based segment index.
        s : float
            Arc fraction in ``[0, 1]``.
        moment : (..., 3) [N m], optional
            Moment in the base frame.
        """
        f = as_array("force", force, (3,), hint="pass (f_x, f_y, f_z) [N] in the base frame")
        if moment is None:
            return np.einsum("...an,...a->...n", self.jacobian(q, segment, s), f)
        mo = as_array("moment", moment, (3,), hint="pass (m_x, m_y, m_z) [N m] in the base frame")
        jac = self.jacobian(q, segment, s, angular=True)
        return np.einsum("...an,...a->...n", jac, np.concatenate(np.broadcast_arrays(f, mo), axis=-1))

    def _ext(self, q: np.ndarray, f_ext: np.ndarray | None, f_point: tuple[int, float] | None) -> np.ndarray | float:
        if f_ext is None:
            if f_point is not None:
                raise ParameterError("f_point given without f_ext; pass the force (..., 3) [N] too")
            return 0.0
        segment, s = (self.n - 1, 1.0) if f_point is None else f_point
        return self.external_force(q, f_ext, segment, s)

    # ------------------------------------------------------------------ equations of motion
    def forward_dynamics(self, q: np.ndarray, qd: np.ndarray, effort: np.ndarray,
                         f_ext: np.ndarray | None = None, f_point: tuple[int, float] | None = None) -> np.ndarray:
        """Accelerations ``q''`` ``(..., 3n)`` [m/s^2] from the equation in the module notes.

        Parameters
        ----------
        q : (..., 3n) [m]
            Configuration.
        qd : (..., 3n) [m/s]
            Rates.
        effort : (..., m)
            Actuator efforts.
        f_ext : (..., 3) [N], optional
            External point force in the base frame.
        f_point : (int, float), optional
            ``(segment, s)`` where it acts; the tip when omitted.
        """
        q = self._q(q)
        qd = self._q(qd, "qd")
        _, jac, hess = self.mass_kinematics(q, 2)
        rhs = (self.actuation(q, effort) + self._ext(q, f_ext, f_point) - self._coriolis_force(jac, hess, qd)
               - self._damp * qd - self._gravity_from_jac(jac) - self._k * q)
        b = self._gram(jac, jac)
        try:
            return np.linalg.solve(0.5 * (b + np.swapaxes(b, -1, -2)), rhs[..., None])[..., 0]
        except np.linalg.LinAlgError as err:
            raise ParameterError("masses: the mass matrix B(q) is singular; give every segment a positive mass") from err

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray,
                         f_ext: np.ndarray | None = None, f_point: tuple[int, float] | None = None) -> np.ndarray:
        """Generalised force the actuators must supply, ``B q'' + (C + D) q' + G + K q - J^T f_ext`` [N].

        Parameters
        ----------
        q, qd, qdd : (..., 3n)
            Configuration [m], rates [m/s], accelerations [m/s^2].
        f_ext : (..., 3) [N], optional
            External point force.
        f_point : (int, float), optional
            ``(segment, s)`` where it acts; the tip when omitted.
        """
        q = self._q(q)
        qd = self._q(qd, "qd")
        qdd = self._q(qdd, "qdd")
        _, jac, hess = self.mass_kinematics(q, 2)
        bq = np.einsum("e,...eia,...eib,...b->...a", self._mu, jac, jac, qdd)
        return (bq + self._coriolis_force(jac, hess, qd) + self._damp * qd + self._gravity_from_jac(jac)
                + self._k * q - self._ext(q, f_ext, f_point))

    def energy(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Kinetic, elastic and gravitational energy [J], each ``(...)``.

        ``q'^T B q' / 2``, ``q^T K q / 2`` and ``-sum_e mu_e g . x_e``.

        Parameters
        ----------
        q : (..., 3n) [m]
            Configuration.
        qd : (..., 3n) [m/s]
            Rates.
        """
        q = self._q(q)
        qd = self._q(qd, "qd")
        x, jac, _ = self.mass_kinematics(q, 1)
        vel = np.einsum("...eia,...a->...ei", jac, qd)
        kinetic = 0.5 * np.einsum("e,...ei,...ei->...", self._mu, vel, vel)
        elastic = 0.5 * np.sum(self._k * q * q, axis=-1)
        grav = -np.einsum("e,...ei,i->...", self._mu, x, self._g)
        return kinetic, elastic, grav

    def momentum(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Generalised momentum ``B(q) q'`` ``(..., 3n)`` [kg m/s]."""
        qd = self._q(qd, "qd")
        return (self.inertia(q) @ qd[..., None])[..., 0]
