"""A planar discretised elastic rod: a plant that does not share the PCC model's assumptions.

The PCC model (:mod:`sysid.model.planar`) keeps each segment's curvature constant and lumps its mass
at the middle of the chord.  :class:`RodArm` does neither: each segment is an Euler--Bernoulli rod
(bending stiffness ``EI`` [N m^2], linear density ``rho`` [kg/m]) cut into ``links_per_segment``
rigid links joined by rotational springs ``EI / ds`` and dampers, so curvature varies freely along
the segment and mass (with the links' rotational inertia) is distributed.  It is the "independent
higher-fidelity plant" of the mismatch benchmark (``benchmarks/mismatch.py``).

Discretisation
--------------
Segment ``s`` of length ``L_s`` is split into ``N_s`` intervals of length ``ds_s = L_s / N_s``
with a joint at the middle of each (arc ``S_s + (i - 1/2) ds_s``; the midpoint rule, so statics and
frequencies converge as ``1 / N^2``; a tip moment gives the exact tip angle ``M L / EI`` for any
``N``).  The rigid bodies lie between consecutive joints: body 0 (from the base to the first joint)
is clamped to the base, the last ends at the tip, and the body spanning a segment boundary carries
the frame ``S_s`` at the boundary arc.  Joint ``j`` has a spring ``kappa_j = EI / ds`` and a damper
``c_j = eta * kappa_j`` (Kelvin--Voigt, ``eta`` [s]: damping proportional to stiffness, so the
first mode is lightly damped, ``zeta_1 ~ eta omega_1 / 2``, and the high modes of the chain are
overdamped, as internal friction makes them).

Dynamics
--------
Exact rigid-chain dynamics in absolute link angles ``theta`` (base frame, ``(N,)`` [rad]):
``M(theta) theta'' + c(theta, theta') = D^T (tau_act - kappa phi - c phi') + Q_g(theta)`` with
``M_jk = A_jk cos(theta_j - theta_k) + I_j delta_jk``, ``c_j = sum_k A_jk sin(theta_j - theta_k)
theta_k'^2``, ``phi = D theta`` the joint angles and ``Q_g,j = G_j (g . e_perp(theta_j))``
(``A``, ``G``, ``I`` constant; see :meth:`RodArm.chain`), the accelerations compiled with numba.
Integrated with scipy's LSODA (stiff BDF once the chain's fast, overdamped modes dominate; the
Jacobian's elastic part given) at tight tolerance, restarted at every command change.

Actuation
---------
Actuator ``j`` drives segment ``j`` with a moment ``e_j`` applied at the segment's end relative
to its start (a tendon or chamber's couple): by virtual work every joint of the segment receives
``e_j``.  ``e_j = alpha_j x_j`` with ``x_j`` the command delayed by ``dead_time_j`` and filtered by
softarm's ``1/(gamma_j s + 1)^2`` (the cascade of :class:`~sysid.simulate.integrator.SimResult`'s
``filter_state``), so a PCC fit's actuator part has something to identify.

The PCC model with the rod's parameters
---------------------------------------
:meth:`RodArm.pcc_params`: ``k_s = EI_s / L_s`` (the rod's bending energy for a uniform curvature
``q_s / L_s`` is ``k_s q_s^2 / 2``), ``d_s = eta_s k_s`` (the same map for the dampers),
``mu_s = rho_s L_s``, the same lengths, actuators and gravity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from sysid.checks import as_array, as_vector, check_finite, check_positive
from sysid.errors import DataError, ParameterError

_METHOD = "LSODA"
"""scipy ``solve_ivp`` method: on a 40-link chain LSODA and BDF need about 2,300 accelerations per simulated
second at rtol 1e-8, Radau 10,000 (the results agree to 1e-7 rad)."""

__all__ = ["RodArm", "RodChain", "RodResult", "rod_energy", "rod_equilibrium", "rod_modes", "simulate_rod"]


def _vector(name: str, value: Any, n: int, unit: str, strict: bool = True) -> np.ndarray:
    arr = np.array(as_vector(name, value, n), dtype=np.float64)
    check_finite(name, arr)
    check_positive(name, arr, strict=strict, unit=unit)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class RodChain:
    """Constant geometry and inertia of a :class:`RodArm`'s rigid-link chain (``N`` joints).

    Attributes
    ----------
    base_length : float [m]
        Length of the clamped body 0 (base to the first joint).
    link_length : (N,) [m]
        Length of body ``j`` (from joint ``j`` to joint ``j+1``, the last to the tip).
    mass : (N,) [kg]
        Mass of body ``j``.
    com : (N,) [m]
        Distance of body ``j``'s centre of mass from its joint.
    inertia : (N,) [kg m^2]
        Rotational inertia of body ``j`` about its centre of mass.
    A : (N, N) [kg m^2]
        ``sum_i m_i h_ij h_ik`` (``h_ik``: lever of joint ``k`` on body ``i``'s centre of mass).
    G : (N,) [kg m]
        ``sum_i m_i h_ij`` (gravity lever of joint ``j``).
    kappa, damper : (N,) [N m/rad], [N m s/rad]
        Joint springs ``EI/ds`` and dampers ``eta EI/ds``.
    segment_of_joint : (N,) int
        0-based segment of each joint.
    frame_body : (n+1,) int
        Body carrying frame ``S_s`` (``-1``: the base for ``S_0``).
    frame_offset : (n+1,) [m]
        Distance of ``S_s`` from the start of its body.
    """

    base_length: float
    link_length: np.ndarray
    mass: np.ndarray
    com: np.ndarray
    inertia: np.ndarray
    A: np.ndarray
    G: np.ndarray
    kappa: np.ndarray
    damper: np.ndarray
    segment_of_joint: np.ndarray
    frame_body: np.ndarray
    frame_offset: np.ndarray

    @property
    def n_joints(self) -> int:
        """Number of joints (= moving bodies) ``N``."""
        return int(self.link_length.size)


@dataclass(frozen=True, eq=False)
class RodArm:
    """A planar segmented elastic rod, clamped at the base, moment-actuated per segment.

    Parameters
    ----------
    lengths : (n,) [m]
        Segment lengths.
    bending_stiffness : (n,) [N m^2]
        ``EI`` of each segment.
    linear_density : (n,) [kg/m]
        Mass per length of each segment (segment mass ``rho L``).
    damping_time : scalar or (n,) [s]
        Kelvin--Voigt time ``eta``: each joint's damper is ``eta`` times its spring (0: undamped).
    gain : (n,) [N m per command unit]
        Actuator gains ``alpha``.
    gamma : (n,) [s]
        Actuator time constants of the double pole (0: no filter).
    gravity : (g_x, g_y) [m/s^2] or None
        Gravity in the base frame (the straight rod leaves the base along +x): ``(9.81, 0)``
        hangs it straight down; ``None`` for a level plane.
    links_per_segment : int
        Joints per segment ``N_s`` (the chain has ``n N_s`` joints; 40 or more for the benchmark).
    dead_time : scalar or (n,) [s]
        Pure delay of each actuator.
    command_unit : str
        Unit of the commands (kept for :meth:`pcc_params`).
    """

    lengths: Any
    bending_stiffness: Any
    linear_density: Any
    damping_time: Any
    gain: Any
    gamma: Any
    gravity: tuple[float, float] | None = None
    links_per_segment: int = 20
    dead_time: Any = 0.0
    command_unit: str = "unit"

    def __post_init__(self) -> None:
        lengths = np.atleast_1d(np.asarray(self.lengths, dtype=np.float64))
        if lengths.ndim != 1 or lengths.size == 0:
            raise ParameterError(f"lengths: expected (n,) segment lengths [m], got shape {lengths.shape}")
        n = lengths.size
        object.__setattr__(self, "lengths", _vector("lengths", lengths, n, "m"))
        object.__setattr__(self, "bending_stiffness", _vector("bending_stiffness", self.bending_stiffness, n, "N m^2"))
        object.__setattr__(self, "linear_density", _vector("linear_density", self.linear_density, n, "kg/m"))
        object.__setattr__(self, "damping_time", _vector("damping_time", self.damping_time, n, "s", strict=False))
        gain = np.array(as_vector("gain", self.gain, n), dtype=np.float64)
        check_finite("gain", gain)
        gain.setflags(write=False)
        object.__setattr__(self, "gain", gain)
        object.__setattr__(self, "gamma", _vector("gamma", self.gamma, n, "s", strict=False))
        object.__setattr__(self, "dead_time", _vector("dead_time", self.dead_time, n, "s", strict=False))
        nl = self.links_per_segment
        if isinstance(nl, bool) or not isinstance(nl, (int, np.integer)) or int(nl) < 1:
            raise ParameterError(f"links_per_segment: expected an integer >= 1, got {nl!r}; use 20 or more")
        object.__setattr__(self, "links_per_segment", int(nl))
        if self.gravity is not None:
            g = as_array("gravity", self.gravity, (2,)).ravel()
            check_finite("gravity", g)
            object.__setattr__(self, "gravity", (float(g[0]), float(g[1])))
        if not isinstance(self.command_unit, str) or not self.command_unit:
            raise ParameterError("command_unit: expected a non-empty string such as 'tick'")

    @property
    def n_segments(self) -> int:
        """Number of segments ``n``."""
        return int(self.lengths.size)

    @property
    def gravity_vector(self) -> np.ndarray:
        """``(2,)`` [m/s^2] gravity in the base frame (zeros on a level plane)."""
        return np.zeros(2) if self.gravity is None else np.asarray(self.gravity, dtype=np.float64)

    @property
    def segment_masses(self) -> np.ndarray:
        """``(n,)`` [kg] ``rho_s L_s``."""
        return self.linear_density * self.lengths

    def chain(self) -> RodChain:
        """The chain's constant geometry and inertia (see :class:`RodChain`)."""
        n, ns = self.n_segments, self.links_per_segment
        ds = self.lengths / ns
        starts = np.concatenate(([0.0], np.cumsum(self.lengths)))
        joints = np.concatenate([starts[s] + (np.arange(ns) + 0.5) * ds[s] for s in range(n)])  # (N,) arc
        ends = np.append(joints[1:], starts[-1])
        nj = joints.size
        mass, com, inertia = np.empty(nj), np.empty(nj), np.empty(nj)
        for j in range(nj):
            a, b = joints[j], ends[j]
            cuts = np.unique(np.clip(np.concatenate(([a, b], starts)), a, b))
            lo, hi = cuts[:-1], cuts[1:]
            seg = np.clip(np.searchsorted(starts, 0.5 * (lo + hi), side="right") - 1, 0, n - 1)
            mp = self.linear_density[seg] * (hi - lo)
            cp = 0.5 * (lo + hi) - a
            mass[j] = mp.sum()
            com[j] = float(mp @ cp) / mass[j]
            inertia[j] = float(mp @ ((hi - lo) ** 2 / 12.0 + (cp - com[j]) ** 2))
        length = ends - joints
        lever = np.tril(np.broadcast_to(length, (nj, nj)), -1) + np.diag(com)  # h[i, k]
        big_a = lever.T @ (mass[:, None] * lever)
        big_g = lever.T @ mass
        kappa = np.repeat(self.bending_stiffness / ds, ns)
        seg_of = np.repeat(np.arange(n), ns)
        body = np.array([-1] + [ns * (s + 1) - 1 for s in range(n)])
        offset = np.zeros(n + 1)
        for s in range(1, n + 1):
            offset[s] = starts[s] - joints[body[s]]
        return RodChain(base_length=float(joints[0]), link_length=length, mass=mass, com=com, inertia=inertia,
                        A=big_a, G=big_g, kappa=kappa, damper=kappa * np.repeat(self.damping_time, ns),
                        segment_of_joint=seg_of, frame_body=body, frame_offset=offset)

    def pcc_params(self, name: str = "rod as PCC") -> Any:
        """The PCC model with this rod's parameters (see the module's docstring for the map).

        Returns
        -------
        ArmParams
            ``k = EI/L``, ``d = eta EI/L``, ``mu = rho L``, same lengths, one torque per segment
            with the rod's ``alpha``, ``gamma`` and dead times, same gravity.
        """
        from sysid.model.params import Actuation, ArmParams

        k = self.bending_stiffness / self.lengths
        return ArmParams(
            n_segments=self.n_segments, lengths=self.lengths, masses=self.segment_masses, stiffness=k,
            damping=self.damping_time * k, gravity=self.gravity, name=name,
            actuation=Actuation(kind="segment_torque", gain=self.gain, gamma=self.gamma, dead_time=self.dead_time,
                                command_unit=self.command_unit))


# ----------------------------------------------------------------------------- model terms
def _difference(n: int) -> np.ndarray:
    return np.eye(n) - np.eye(n, k=-1)


def _terms(ch: RodChain, g: np.ndarray, theta: np.ndarray, omega: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mass matrix ``(N, N)``, velocity terms ``(N,)`` and gravity force ``(N,)`` at one state."""
    c, s = np.cos(theta), np.sin(theta)
    mass = ch.A * (np.outer(c, c) + np.outer(s, s))
    mass[np.diag_indices_from(mass)] += ch.inertia
    w2 = omega * omega
    vel = s * (ch.A @ (c * w2)) - c * (ch.A @ (s * w2))
    grav = ch.G * (-g[0] * s + g[1] * c)
    return mass, vel, grav


def _joint_force(ch: RodChain, theta: np.ndarray, omega: np.ndarray, effort: np.ndarray) -> np.ndarray:
    """``D^T (tau_act - kappa phi - c phi')`` ``(N,)`` [N m]."""
    phi = np.diff(theta, prepend=0.0)
    phid = np.diff(omega, prepend=0.0)
    f = effort[ch.segment_of_joint] - ch.kappa * phi - ch.damper * phid
    return f - np.append(f[1:], 0.0)


@njit(cache=True, nogil=True)
def _acceleration(big_a: np.ndarray, inertia: np.ndarray, big_g: np.ndarray, kappa: np.ndarray, damper: np.ndarray,
                  seg: np.ndarray, gx: float, gy: float, theta: np.ndarray, omega: np.ndarray,
                  effort: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """``theta''`` ``(N,)`` [rad/s^2] of the chain (compiled; the same terms as :func:`_terms`)."""
    nj = theta.size
    c = np.cos(theta)
    s = np.sin(theta)
    w2 = omega * omega
    mass = np.empty((nj, nj))
    for j in range(nj):
        for k in range(nj):
            mass[j, k] = big_a[j, k] * (c[j] * c[k] + s[j] * s[k])
        mass[j, j] += inertia[j]
    aw_c = big_a @ (c * w2)
    aw_s = big_a @ (s * w2)
    f = np.empty(nj)
    prev_t = 0.0
    prev_w = 0.0
    for j in range(nj):
        f[j] = effort[seg[j]] - kappa[j] * (theta[j] - prev_t) - damper[j] * (omega[j] - prev_w)
        prev_t = theta[j]
        prev_w = omega[j]
    rhs = np.empty(nj)
    for j in range(nj):
        nxt = f[j + 1] if j + 1 < nj else 0.0
        rhs[j] = f[j] - nxt + big_g[j] * (-gx * s[j] + gy * c[j]) - (s[j] * aw_c[j] - c[j] * aw_s[j])
    return np.linalg.solve(mass, rhs)


def rod_energy(rod: RodArm, theta: Any, omega: Any) -> np.ndarray:
    """Kinetic + elastic + gravitational energy of rod states.

    Parameters
    ----------
    rod
    theta, omega : (..., N) [rad], [rad/s]
        Absolute link angles and rates (``N = rod.chain().n_joints``).

    Returns
    -------
    (...,) [J]
        ``T + V`` with ``V = sum kappa phi^2 / 2 - sum m_i g . p_ci``.
    """
    ch = rod.chain()
    th = as_array("theta", theta, (ch.n_joints,))
    om = as_array("omega", omega, (ch.n_joints,))
    g = rod.gravity_vector
    flat_t, flat_w = th.reshape(-1, ch.n_joints), om.reshape(-1, ch.n_joints)
    out = np.empty(flat_t.shape[0])
    for i, (t_i, w_i) in enumerate(zip(flat_t, flat_w)):
        mass, _, _ = _terms(ch, g, t_i, w_i)
        phi = np.diff(t_i, prepend=0.0)
        ex, ey = np.cos(t_i), np.sin(t_i)
        px = ch.base_length + np.concatenate(([0.0], np.cumsum(ch.link_length * ex)[:-1]))
        py = np.concatenate(([0.0], np.cumsum(ch.link_length * ey)[:-1]))
        cx, cy = px + ch.com * ex, py + ch.com * ey
        out[i] = 0.5 * w_i @ mass @ w_i + 0.5 * float(ch.kappa @ phi ** 2) - float(ch.mass @ (g[0] * cx + g[1] * cy))
    return out.reshape(th.shape[:-1])


def rod_equilibrium(rod: RodArm, effort: Any = None, *, tol: float = 1e-12, max_iter: int = 100) -> np.ndarray:
    """The rest shape under constant actuator moments (and gravity): ``(N,)`` absolute link angles [rad].

    Newton's method on the static balance from the gravity-free solution (exact without gravity:
    ``phi_j = e_s / kappa_j``).

    Parameters
    ----------
    rod
    effort : (n,) [N m], optional
        Actuator moments (default zero).
    tol
        Convergence threshold on the Newton step [rad].
    max_iter
        Iteration limit.

    Raises
    ------
    DataError
        Newton did not converge (e.g. a rod pushed up against gravity past buckling).
    """
    ch = rod.chain()
    e = np.zeros(rod.n_segments) if effort is None else np.asarray(as_vector("effort", effort, rod.n_segments), float)
    g = rod.gravity_vector
    dmat = _difference(ch.n_joints)
    k_el = dmat.T @ (ch.kappa[:, None] * dmat)
    theta = np.cumsum(e[ch.segment_of_joint] / ch.kappa)
    for _ in range(max_iter):
        s, c = np.sin(theta), np.cos(theta)
        res = _joint_force(ch, theta, np.zeros_like(theta), e) + ch.G * (-g[0] * s + g[1] * c)
        jac = -k_el + np.diag(ch.G * (-g[0] * c - g[1] * s))
        step = np.linalg.solve(jac, -res)
        scale = min(1.0, 0.5 / max(float(np.max(np.abs(step))), 1e-300))
        theta = theta + scale * step
        if float(np.max(np.abs(step))) < tol:
            return theta
    raise DataError("rod_equilibrium: Newton did not converge; lower the moments or give gravity that the rod "
                    "hangs in (g along the straight rod)")


def rod_modes(rod: RodArm, effort: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """Natural frequencies and damping ratios of the rod linearised about its rest shape.

    Parameters
    ----------
    rod
    effort : (n,) [N m], optional
        Constant actuator moments of the rest shape (default zero).

    Returns
    -------
    frequency_hz : (N,) [Hz]
        Undamped natural frequencies ``sqrt(eig(K, M)) / 2 pi``, ascending.
    damping_ratio : (N,)
        Modal damping ratio of each of those modes (``Phi^T C Phi / (2 omega)`` with
        mass-normalised modes: exact for the stiffness-proportional dampers without gravity, the
        modal approximation with it).
    """
    from scipy.linalg import eigh

    ch = rod.chain()
    theta = rod_equilibrium(rod, effort)
    g = rod.gravity_vector
    mass, _, _ = _terms(ch, g, theta, np.zeros_like(theta))
    dmat = _difference(ch.n_joints)
    stiff = dmat.T @ (ch.kappa[:, None] * dmat) - np.diag(ch.G * (-g[0] * np.cos(theta) - g[1] * np.sin(theta)))
    damp = dmat.T @ (ch.damper[:, None] * dmat)
    lam, phi = eigh(stiff, mass)
    omega = np.sqrt(np.maximum(lam, 0.0))
    zeta = np.einsum("ji,jk,ki->i", phi, damp, phi) / (2.0 * np.maximum(omega, 1e-300))
    return omega / (2.0 * math.pi), zeta


# ----------------------------------------------------------------------------- simulation
@dataclass(frozen=True, eq=False)
class RodResult:
    """Sampled outputs of :func:`simulate_rod`.

    Attributes
    ----------
    t : (T,) [s]
    theta, omega : (T, N) [rad], [rad/s]
        Absolute link angles and rates.
    effort : (T, n) [N m]
        Actuator moments ``alpha x``.
    rod : RodArm
    stats : dict
        ``rhs_evaluations``, ``intervals`` (command pieces integrated), ``output_samples``.
    """

    t: np.ndarray
    theta: np.ndarray
    omega: np.ndarray
    effort: np.ndarray
    rod: RodArm
    stats: dict

    def segment_angles(self) -> np.ndarray:
        """``(T, n)`` [rad] each segment's bending angle: frame ``S_s``'s angle minus ``S_{s-1}``'s."""
        ch = self.rod.chain()
        ang = np.concatenate([np.zeros((self.t.size, 1)), self.theta[:, ch.frame_body[1:]]], axis=1)
        return np.diff(ang, axis=1)

    def frames(self) -> np.ndarray:
        """``(T, n+1, 3, 3)`` planar homogeneous transforms of the base and every segment's end (base frame).

        Frame ``S_s`` sits on the backbone at the end of segment ``s`` with its x axis along the
        backbone tangent (the PCC convention of :func:`sysid.model.kinematics.frames`).
        """
        ch = self.rod.chain()
        ex, ey = np.cos(self.theta), np.sin(self.theta)
        px = ch.base_length + np.concatenate([np.zeros((self.t.size, 1)),
                                              np.cumsum(ch.link_length * ex, axis=1)[:, :-1]], axis=1)
        py = np.concatenate([np.zeros((self.t.size, 1)), np.cumsum(ch.link_length * ey, axis=1)[:, :-1]], axis=1)
        out = np.zeros((self.t.size, self.rod.n_segments + 1, 3, 3))
        out[:, :, 2, 2] = 1.0
        out[:, 0, 0, 0] = out[:, 0, 1, 1] = 1.0
        for s in range(1, self.rod.n_segments + 1):
            b, off = ch.frame_body[s], ch.frame_offset[s]
            c, sn = ex[:, b], ey[:, b]
            out[:, s, 0, 0], out[:, s, 0, 1], out[:, s, 1, 0], out[:, s, 1, 1] = c, -sn, sn, c
            out[:, s, 0, 2] = px[:, b] + off * c
            out[:, s, 1, 2] = py[:, b] + off * sn
        return out


def simulate_rod(
    rod: RodArm,
    t_u: Any,
    u: Any,
    duration: float,
    *,
    output_rate_hz: float = 1000.0,
    theta0: Any = None,
    omega0: Any = None,
    rtol: float = 1e-8,
    atol: float = 1e-10,
) -> RodResult:
    """Simulate the rod under zero-order-held commands.

    Parameters
    ----------
    rod
    t_u : (M,) [s]
        Command times, increasing, ``t_u[0] = 0``.
    u : (M, n) [command unit]
        Commands, held between samples, delayed by ``rod.dead_time`` and filtered by
        ``1/(gamma s + 1)^2`` before the gain.
    duration : [s]
        Simulated time from 0.
    output_rate_hz : [Hz]
        Output sampling rate.
    theta0, omega0 : (N,) [rad], [rad/s], optional
        Initial link angles and rates; default: at rest in the equilibrium of the first command
        (filters settled at ``u[0]``).
    rtol, atol
        Integrator tolerances (``atol`` in rad, rad/s and command units).

    Returns
    -------
    RodResult
    """
    from scipy.integrate import solve_ivp

    n = rod.n_segments
    tu = as_array("t_u", t_u, (None,)).ravel()
    uu = np.asarray(as_array("u", u), dtype=np.float64)
    if uu.ndim == 1 and n == 1:
        uu = uu[:, None]
    if uu.ndim != 2 or uu.shape != (tu.size, n) or tu.size == 0:
        raise DataError(f"u: expected ({tu.size}, {n}) commands (one per segment), got {np.shape(u)}")
    if np.any(np.diff(tu) <= 0) or not (np.all(np.isfinite(tu)) and np.all(np.isfinite(uu))):
        raise DataError("t_u, u: expected finite commands at strictly increasing times [s]")
    dur = float(duration)
    if not math.isfinite(dur) or dur <= 0:
        raise ParameterError(f"duration: expected > 0 s, got {duration!r}")
    check_positive("output_rate_hz", output_rate_hz, unit="Hz")
    ch = rod.chain()
    nj = ch.n_joints
    g = rod.gravity_vector
    gx, gy = float(g[0]), float(g[1])
    gam = rod.gamma
    filt = gam > 0
    # command value of actuator j at time t (delayed); pieces between every change of any delayed command
    changes = [tu[1:][np.any(np.diff(uu, axis=0) != 0, axis=1)] + rod.dead_time[j] for j in range(n)]
    breaks = np.unique(np.concatenate([[0.0, dur], *[c[(c > 0) & (c < dur)] for c in changes]]))

    def command(t: float) -> np.ndarray:
        idx = np.searchsorted(tu, t - rod.dead_time + 1e-12, side="right") - 1
        return np.where(idx >= 0, uu[np.clip(idx, 0, tu.size - 1), np.arange(n)], uu[0])

    e0 = rod.gain * uu[0]
    if theta0 is None:
        th0 = rod_equilibrium(rod, e0)
    else:
        th0 = np.asarray(as_vector("theta0", theta0, nj), dtype=np.float64)
    om0 = np.zeros(nj) if omega0 is None else np.asarray(as_vector("omega0", omega0, nj), dtype=np.float64)
    y = np.concatenate([th0, om0, uu[0], uu[0]])
    n_state = y.size
    dmat = _difference(nj)
    k_el = dmat.T @ (ch.kappa[:, None] * dmat)
    c_el = dmat.T @ (ch.damper[:, None] * dmat)
    inv_g = np.where(filt, 1.0 / np.where(filt, gam, 1.0), 0.0)
    t_out = np.arange(int(math.floor(dur * output_rate_hz + 1e-9)) + 1) / float(output_rate_hz)
    y_out = np.empty((t_out.size, y.size))
    count = {"rhs": 0}

    for a, b in zip(breaks[:-1], breaks[1:]):
        cmd = command(0.5 * (a + b))
        y = y.copy()
        y[2 * nj:2 * nj + n] = np.where(filt, y[2 * nj:2 * nj + n], cmd)  # unfiltered actuators follow at once
        y[2 * nj + n:] = np.where(filt, y[2 * nj + n:], cmd)

        def rhs(_t: float, state: np.ndarray, cmd: np.ndarray = cmd) -> np.ndarray:
            count["rhs"] += 1
            th, om = state[:nj], state[nj:2 * nj]
            x1, x2 = state[2 * nj:2 * nj + n], state[2 * nj + n:]
            acc = _acceleration(ch.A, ch.inertia, ch.G, ch.kappa, ch.damper, ch.segment_of_joint, gx, gy, th, om,
                                rod.gain * x2)
            return np.concatenate([om, acc, (cmd - x1) * inv_g, (x1 - x2) * inv_g])

        def jac(_t: float, state: np.ndarray) -> np.ndarray:
            th = state[:nj]
            mass, _, _ = _terms(ch, g, th, np.zeros(nj))
            minv = np.linalg.inv(mass)
            out = np.zeros((n_state, n_state))
            out[:nj, nj:2 * nj] = np.eye(nj)
            out[nj:2 * nj, :nj] = -minv @ k_el
            out[nj:2 * nj, nj:2 * nj] = -minv @ c_el
            act = np.zeros((nj, n))
            act[np.arange(nj), ch.segment_of_joint] = rod.gain[ch.segment_of_joint]
            out[nj:2 * nj, 2 * nj + n:] = minv @ (dmat.T @ act)
            f = 2 * nj
            out[f:f + n, f:f + n] = -np.diag(inv_g)
            out[f + n:, f:f + n] = np.diag(inv_g)
            out[f + n:, f + n:] = -np.diag(inv_g)
            return out

        sel = (t_out >= a - 1e-12) & ((t_out < b - 1e-12) | (b >= dur - 1e-12))
        t_eval = np.unique(np.append(np.clip(t_out[sel], a, b), b))
        sol = solve_ivp(rhs, (a, b), y, method=_METHOD, jac=jac, rtol=rtol, atol=atol, t_eval=t_eval)
        if not sol.success:
            raise DataError(f"simulate_rod: the integrator failed at t = {a:.4f}-{b:.4f} s ({sol.message}); "
                            "loosen rtol or lower the commands")
        if sel.any():
            y_out[sel] = sol.y.T[np.searchsorted(t_eval, np.clip(t_out[sel], a, b))]
        y = sol.y[:, -1]
    theta = y_out[:, :nj]
    omega = y_out[:, nj:2 * nj]
    effort = rod.gain * y_out[:, 2 * nj + n:]
    stats = {"rhs_evaluations": count["rhs"], "intervals": int(breaks.size - 1), "output_samples": int(t_out.size)}
    return RodResult(t=t_out, theta=theta, omega=omega, effort=effort, rod=rod, stats=stats)

