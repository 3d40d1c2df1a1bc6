"""The spatial PCC model: 000's straight-arm inertia, reduction to the planar model, physical
properties, finite differences, energy conservation and an independent Lagrangian formulation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from sensing.mocap.frames import frames_3d, segment_transform_3d
from sysid.errors import FileFormatError, ParameterError, ShapeError
from sysid.model.params import arm_001, arm_002
from sysid.model.planar import PlanarPCC
from sysid.model.spatial import SpatialPCC
from sysid.model.spatial_params import SpatialActuation, SpatialArmParams, sopra_like

D = np.array([0.012, 0.010, 0.015])
L0 = np.array([0.10, 0.08, 0.12])


def make_params(kind: str = "chamber", mass_model: str = "chord_midpoint", n: int = 3, damping: bool = True,
                gravity: tuple[float, float, float] | None = (9.81, 0.5, -1.0)) -> SpatialArmParams:
    if kind == "chamber":
        act = SpatialActuation.chambers(n, 3, radius_m=0.011, area_m2=4e-5, gain=1.0)
    elif kind == "tendon":
        act = SpatialActuation(kind="tendon", segment=(1, 2, n, n), angle_rad=[0.3, 2.0, 4.0, 5.5], gain=1.0,
                               gamma=0.0, radius_m=[0.02, 0.015, 0.02, 0.018])
    else:
        act = SpatialActuation(kind="segment_torque", segment=tuple(range(1, n + 1)), angle_rad=0.7, gain=1.0,
                               gamma=0.0)
    return SpatialArmParams(
        n_segments=n, lengths=L0[:n], chamber_distance=D[:n], masses=[0.12, 0.09, 0.07][:n],
        bending_stiffness=[0.3, 0.25, 0.2][:n], elongation_stiffness=[600.0, 500.0, 700.0][:n],
        bending_damping=0.01 if damping else 0.0, elongation_damping=2.0 if damping else 0.0, actuation=act,
        gravity=gravity, mass_model=mass_model, quadrature_points=3,
    )


def random_state(rng: np.random.Generator, n: int = 3) -> tuple[np.ndarray, np.ndarray]:
    q = np.empty((n, 3))
    q[:, :2] = rng.normal(size=(n, 2)) * D[:n, None]
    q[:, 2] = rng.normal(size=n) * 0.004
    qd = rng.normal(size=3 * n) * 0.05
    return q.reshape(-1), qd


def central(fun, q: np.ndarray, h: float) -> np.ndarray:
    cols = []
    for k in range(q.size):
        dq = np.zeros_like(q)
        dq[k] = h
        cols.append((fun(q + dq) - fun(q - dq)) / (2 * h))
    return np.stack(cols, axis=-1)


# ---------------------------------------------------------------------- published limit (000)
def test_straight_inertia_is_the_000_limit():
    # 000: lim_{dx, dy -> 0} B = mu diag((dL + L0)^2/4, (dL + L0)^2/4, 1) for a unit d, mass at the end
    p = sopra_like(1).replace(chamber_distance=1.0, mass_model="end")
    for dl in (0.0, 0.02):
        b = SpatialPCC(p).inertia([0.0, 0.0, dl])
        ell = 0.1 + dl
        np.testing.assert_allclose(b, 0.12 * np.diag([ell**2 / 4, ell**2 / 4, 1.0]), atol=1e-17)


# ---------------------------------------------------------------------- planar reduction
@pytest.mark.parametrize("planar", ["001", "002"])
def test_reduces_to_the_planar_model_for_planar_motion(planar):
    pl = arm_001() if planar == "001" else arm_002()
    d = 0.02
    sp = SpatialPCC(SpatialArmParams.from_planar(pl, d, 500.0))
    pm = PlanarPCC(pl)
    n = pl.n_segments
    ix = np.arange(0, 3 * n, 3)
    rng = np.random.default_rng(4)
    qp, qdp = rng.normal(size=n) * 0.6, rng.normal(size=n)
    q = np.zeros(3 * n)
    qd = np.zeros(3 * n)
    q[ix], qd[ix] = d * qp, d * qdp  # dx = d q_planar, dy = dL = 0
    sub = np.ix_(ix, ix)
    # dx = d q: B_planar = d^2 B_xx, C likewise, G_planar = d G_x (chain rule); all exact
    tol = 1e-13
    np.testing.assert_allclose(d * d * sp.inertia(q)[sub], pm.inertia(qp), atol=tol * np.abs(pm.inertia(qp)).max())
    np.testing.assert_allclose(d * d * sp.coriolis(q, qd)[sub], pm.coriolis(qp, qdp), atol=tol)
    np.testing.assert_allclose(d * sp.gravity(q)[ix], pm.gravity(qp), atol=tol * 10)
    np.testing.assert_allclose(d * sp.stiffness_force(q)[ix], pm.stiffness_torque(qp), atol=tol)
    jac = sp.jacobian(q, n - 1, 0.4)
    np.testing.assert_allclose(d * jac[:2, ix], pm.jacobian(qp, n - 1, 0.4 * pl.lengths[-1]), atol=tol)
    np.testing.assert_allclose(jac[2, ix], 0.0, atol=tol)  # no out-of-plane motion from dx
    np.testing.assert_allclose(sp.point(q, 1, 0.7)[:2], pm.point(qp, 1, 0.7 * pl.lengths[1]), atol=tol)
    f = np.array([0.3, -0.2])
    np.testing.assert_allclose(d * sp.external_force(q, [*f, 0.0], n - 1, 1.0)[ix],
                               pm.external_torque(qp, f, n - 1, float(pl.lengths[-1])), atol=tol)
    u = rng.normal(size=pl.n_actuators)
    if pl.actuation.kind == "tendon":
        eff = np.stack([np.maximum(u, 0), np.maximum(-u, 0)], axis=-1).reshape(-1)  # from_planar's order
    else:
        eff = u
    np.testing.assert_allclose(d * sp.actuation(q, eff)[ix], pm.actuation(qp, u), atol=tol)
    # the planar motion is the 3D motion constrained to dy = dL = 0: same accelerations of dx
    qdd_planar = pm.forward_dynamics(qp, qdp, u)
    rhs = -sp.inverse_dynamics(q, qd, np.zeros(3 * n)) + sp.actuation(q, eff)
    qdd_x = np.linalg.solve(sp.inertia(q)[sub], rhs[ix])
    np.testing.assert_allclose(qdd_x / d, qdd_planar, rtol=1e-10, atol=1e-10 * np.abs(qdd_planar).max())
    # and an in-plane state with in-plane loads never accelerates out of the plane
    qdd = sp.forward_dynamics(q, qd, eff)
    np.testing.assert_allclose(qdd[1::3], 0.0, atol=1e-12 * np.abs(qdd).max())


# ---------------------------------------------------------------------- physical properties
@pytest.mark.parametrize("mass_model", ["chord_midpoint", "end", "distributed"])
def test_inertia_symmetric_positive_definite_and_derivatives_match_finite_differences(mass_model):
    arm = SpatialPCC(make_params(mass_model=mass_model))
    rng = np.random.default_rng(2)
    for q, qd in [random_state(rng), (np.zeros(9), rng.normal(size=9) * 0.05)]:
        b = arm.inertia(q)
        np.testing.assert_allclose(b, b.T, atol=0)  # symmetrised exactly
        assert np.linalg.eigvalsh(b).min() > 0  # full rank, also straight (000)
        db = arm.inertia_derivative(q)
        fd = central(arm.inertia, q, 1e-7)
        # O(h^2) truncation of derivatives of entries of size up to ~10 kg
        np.testing.assert_allclose(db, fd, atol=1e-6 * np.abs(db).max())
        # Bdot - 2C is skew-symmetric
        bdot = db @ qd
        c = arm.coriolis(q, qd)
        skew = bdot - 2 * c
        np.testing.assert_allclose(skew, -skew.T, atol=1e-12 * np.abs(bdot).max())
        # C from the Christoffel symbols of (finite-difference) dB/dq
        gam = 0.5 * (fd + np.swapaxes(fd, -1, -2) - np.transpose(fd, (2, 1, 0)))  # [k, j, i] ~ dB/dq
        c_ref = np.einsum("kji,i->kj", gam, qd)
        np.testing.assert_allclose(c, c_ref, atol=1e-6 * np.abs(db).max() * np.abs(qd).max() * 9)
        np.testing.assert_allclose(arm.coriolis_force(q, qd), c @ qd, atol=1e-14)  # same sum, reordered
        # C q' is quadratic in q': its derivative is 2 C (the simulator's Jacobian uses this);
        # central differences of a quadratic are exact up to round-off
        d_cqd = central(lambda v, q=q: arm.coriolis_force(q, v), qd, 1e-3)
        np.testing.assert_allclose(d_cqd, 2 * c, atol=1e-9 * max(np.abs(c).max(), 1.0))
        # G = dU/dq, dG/dq, both against finite differences of the potential
        g = arm.gravity(q)
        fd_g = central(lambda x: arm.energy(x, np.zeros(9))[2], q, 1e-7)
        np.testing.assert_allclose(g, fd_g, atol=1e-7 * np.abs(g).max())
        np.testing.assert_allclose(arm.gravity_jacobian(q), central(arm.gravity, q, 1e-7),
                                   atol=1e-6 * np.abs(arm.gravity_jacobian(q)).max())


def test_distributed_mass_quadrature_converges_and_differs_from_lumped():
    rng = np.random.default_rng(8)
    q, _ = random_state(rng)
    b3 = SpatialPCC(make_params(mass_model="distributed")).inertia(q)
    b12 = SpatialPCC(make_params(mass_model="distributed").replace(quadrature_points=12)).inertia(q)
    # Gauss-Legendre on an analytic integrand: 3 points already agree with 12 to < 1e-3 relative
    np.testing.assert_allclose(b3, b12, atol=1e-3 * np.abs(b12).max())
    lumped = SpatialPCC(make_params(mass_model="chord_midpoint")).inertia(q)
    # the chord-midpoint lump is a different model (it misses the arc's spread): > 5 % apart here
    assert np.abs(lumped - b12).max() > 0.05 * np.abs(b12).max()


def test_energy_is_conserved_without_damping_or_input():
    # soft springs keep the fastest mode near 15 rad/s, so the tight tolerance needs few steps
    arm = SpatialPCC(make_params(n=2, damping=False).replace(bending_stiffness=0.02, elongation_stiffness=40.0))
    rng = np.random.default_rng(12)
    q0, qd0 = random_state(rng, 2)
    qd0 = qd0 * 10

    def rhs(_t, x):
        return np.concatenate([x[6:], arm.forward_dynamics(x[:6], x[6:], np.zeros(arm.m))])

    sol = solve_ivp(rhs, (0.0, 0.12), np.concatenate([q0, qd0]), method="DOP853", rtol=1e-10, atol=1e-12,
                    t_eval=np.linspace(0, 0.12, 13))
    assert sol.success
    energy = np.array([sum(arm.energy(x[:6], x[6:])) for x in sol.y.T])
    kinetic0 = arm.energy(q0, qd0)[0]
    # rtol 1e-10 per step over ~60 steps: the drift stays well below 1e-7 of the kinetic energy
    assert np.abs(energy - energy[0]).max() < 1e-7 * kinetic0
    assert np.ptp(q0 - sol.y[:6, -1]) > 1e-3  # it did move (not a trivial pass)


# ---------------------------------------------------------------------- independent Lagrangian
def _independent_elements(q: np.ndarray, p: SpatialArmParams) -> np.ndarray:
    """Mass-element positions from sensing's 000 transforms (a separate implementation)."""
    n = p.n_segments
    q3 = q.reshape(n, 3)
    fr = frames_3d(q3, p.chamber_distance, p.lengths)
    out = []
    for i in range(n):
        if p.mass_model == "chord_midpoint":
            out.append(0.5 * (fr[i, :3, 3] + fr[i + 1, :3, 3]))
        elif p.mass_model == "end":
            out.append(fr[i + 1, :3, 3])
        else:
            nodes, _ = np.polynomial.legendre.leggauss(p.quadrature_points)
            for x in nodes:
                s = 0.5 * (x + 1)
                part = segment_transform_3d((s * q3[i])[None], p.chamber_distance[i:i + 1], s * p.lengths[i:i + 1])[0]
                out.append((fr[i] @ part)[:3, 3])
    return np.array(out)


@pytest.mark.parametrize("mass_model", ["chord_midpoint", "distributed"])
def test_forward_dynamics_matches_an_independent_lagrangian(mass_model):
    n = 3 if mass_model == "chord_midpoint" else 2  # the distributed reference is 3x dearer per segment
    p = make_params(mass_model=mass_model, n=n)
    arm = SpatialPCC(p)
    mu = arm.mass_elements
    g = p.gravity_vector
    rng = np.random.default_rng(21)
    q, qd = random_state(rng, n)
    effort = rng.uniform(0, 3e4, size=arm.m)
    h = 1e-6

    def jac(x):
        return central(lambda y: _independent_elements(y, p), x, h)  # (E, 3, 9)

    def momentum(x):
        j = jac(x)
        return np.einsum("e,eia,eib,b->a", mu, j, j, qd)

    def kinetic(x):
        v = np.einsum("eia,a->ei", jac(x), qd)
        return 0.5 * np.einsum("e,ei,ei->", mu, v, v)

    j0 = jac(q)
    b = np.einsum("e,eia,eib->ab", mu, j0, j0)
    # Lagrange: d/dt(B q') - dT/dq = B q'' + [d(B q')/dq] q' - dT/dq
    bias = central(momentum, q, 1e-5) @ qd - central(kinetic, q, 1e-5)
    grav = central(lambda x: -np.einsum("e,ei,i->", mu, _independent_elements(x, p), g), q, h)
    chamber_len = np.zeros((3 * n, arm.m))
    for j, (seg, ang, r) in enumerate(zip(p.actuation.segment, p.actuation.angle_rad, p.actuation.radius_m)):
        # fibre length at radius r, angle ang of a PCC segment: L - theta (offset . bending direction)
        i = seg - 1
        def ell(x, i=i, ang=ang, r=r):  # noqa: E306
            return p.lengths[i] + x[3 * i + 2] - r * (x[3 * i] * math.cos(ang) + x[3 * i + 1] * math.sin(ang)) / p.chamber_distance[i]
        chamber_len[:, j] = central(ell, q, h)
    tau = chamber_len @ (effort * p.actuation.area_m2)
    rhs = tau - bias - grav - p.stiffness_diagonal() * q - p.damping_diagonal() * qd
    qdd_ref = np.linalg.solve(b, rhs)
    qdd = arm.forward_dynamics(q, qd, effort)
    # nested central differences (h = 1e-6, 1e-5) of a smooth map: ~1e-7 relative
    np.testing.assert_allclose(qdd, qdd_ref, rtol=1e-5, atol=1e-6 * np.abs(qdd_ref).max())
    np.testing.assert_allclose(arm.inertia(q), b, atol=1e-8 * np.abs(b).max())


# ---------------------------------------------------------------------- actuation and loads
def test_chamber_actuation_pressure_area_lever_and_signs():
    p = make_params(n=1, gravity=None)
    arm = SpatialPCC(p)
    a = arm.actuation_matrix(np.zeros(3))
    r, area, d = 0.011, 4e-5, D[0]
    for j, ang in enumerate(p.actuation.angle_rad):
        # elongation force p S, bending moment p S r turned away from the chamber, in dx = theta d units
        np.testing.assert_allclose(a[:, j], area * np.array([-r / d * np.cos(ang), -r / d * np.sin(ang), 1.0]),
                                   atol=1e-20)
    # statics without gravity: K q = A p; equal pressures only elongate, by 3 p S / k_e
    pres = 2e4
    q_eq = arm.actuation(np.zeros(3), np.full(3, pres)) / p.stiffness_diagonal()
    np.testing.assert_allclose(q_eq, [0, 0, 3 * pres * area / 600.0], atol=1e-18)
    # one chamber at angle 0 (on +y) pushes the arm towards -y, with theta = p S r / k_b
    q1 = arm.actuation(np.zeros(3), [pres, 0, 0]) / p.stiffness_diagonal()
    assert arm.tip(q1)[1] < 0
    np.testing.assert_allclose(-q1[0] / d, pres * area * r / 0.3, rtol=1e-14)


def test_tendon_actuation_is_virtual_work_of_002_routing_and_its_jacobians():
    p = make_params(kind="tendon")
    arm = SpatialPCC(p)
    rng = np.random.default_rng(17)
    q, _ = random_state(rng)
    act = p.actuation

    def lengths(x):
        fr = frames_3d(x.reshape(3, 3), p.chamber_distance, p.lengths)  # disks at the segment ends
        out = []
        for seg, ang, r in zip(act.segment, act.angle_rad, act.radius_m):
            rho = np.array([0.0, r * np.cos(ang), r * np.sin(ang), 1.0])
            pts = fr[: seg + 1] @ rho  # 002 eqs. 14-15: routing points in world coordinates
            out.append(np.linalg.norm(np.diff(pts[:, :3], axis=0), axis=1).sum())  # eq. 16's chords
        return np.array(out)

    np.testing.assert_allclose(arm.tendon_lengths(q), lengths(q), atol=1e-15)
    fd = central(lengths, q, 1e-7)
    np.testing.assert_allclose(arm.tendon_jacobian(q), fd, atol=1e-8)  # O(h^2) of a smooth length
    tension = np.array([5.0, 0.0, 3.0, -2.0])  # the last is slack
    np.testing.assert_allclose(arm.actuation(q, tension), -fd.T @ np.maximum(tension, 0), atol=1e-7)
    d_dq, d_de = arm.actuation_jacobians(q, tension)
    np.testing.assert_allclose(d_dq, central(lambda x: arm.actuation(x, tension), q, 1e-7), atol=1e-5)
    np.testing.assert_allclose(d_de[:, :3], central(lambda e: arm.actuation(q, np.append(e, -2.0)),
                                                    tension[:3], 1e-3)[:, [0, 1, 2]] * [1, 0, 1], atol=1e-9)
    # pulling a tendon on the +y side (angle 0) of a straight arm bends it towards +y
    one = SpatialPCC(make_params(n=1).replace(
        actuation=SpatialActuation(kind="tendon", segment=(1,), angle_rad=0.0, gain=1.0, gamma=0.0, radius_m=0.02)))
    tau = one.actuation(np.zeros(3), [4.0])
    assert tau[0] > 0 and abs(tau[1]) < 1e-15 and tau[2] < 0  # bends towards +y and compresses


def test_segment_moment_and_external_load_are_virtual_work():
    arm = SpatialPCC(make_params(kind="segment_torque"))
    rng = np.random.default_rng(23)
    q, _ = random_state(rng)
    # a moment M bending segment i towards angle phi does work M dtheta_phi, theta_phi = (dx, dy).(c, s)/d
    a = arm.actuation(q, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(a[:3], [math.cos(0.7) / D[0], math.sin(0.7) / D[0], 0.0], atol=1e-15)
    force, moment = np.array([0.3, -0.5, 0.8]), np.array([0.02, 0.01, -0.03])
    tau = arm.external_force(q, force, 1, 0.6, moment=moment)
    # virtual work of a force: d(f . x)/dq; of a moment: m . omega per unit q'
    fd_force = central(lambda x: force @ arm.point(x, 1, 0.6), q, 1e-7)
    rot = arm.pose(q, 1, 0.6)[:3, :3]
    drot = central(lambda x: arm.pose(x, 1, 0.6)[:3, :3], q, 1e-7)
    om = np.einsum("ikn,jk->ijn", drot, rot)
    fd_moment = moment @ np.stack([om[2, 1], om[0, 2], om[1, 0]])
    np.testing.assert_allclose(tau, fd_force + fd_moment, atol=1e-7)


def test_statics_of_a_tip_force_on_a_straight_segment():
    # one straight segment, no gravity, small tip force: the tip of a PCC segment moves sideways by
    # L theta / 2 and along the axis by dL, so virtual work gives k_b theta = f_y L / 2, k_e dL = f_x
    p = make_params(n=1, gravity=None)
    arm = SpatialPCC(p)
    f = np.array([0.5, 1e-3, -2e-3])
    q_lin = arm.external_force(np.zeros(3), f, 0, 1.0) / p.stiffness_diagonal()
    np.testing.assert_allclose(q_lin[:2] / D[0] * 0.3, f[1:] * L0[0] / 2, rtol=1e-12)  # exact closed form
    np.testing.assert_allclose(q_lin[2], f[0] / 600.0, rtol=1e-12)


# ---------------------------------------------------------------------- parameters
def test_params_toml_round_trip_and_validation(tmp_path):
    for kind in ("chamber", "tendon", "segment_torque"):
        p = make_params(kind=kind, mass_model="distributed")
        back = SpatialArmParams.from_toml(p.to_toml())
        assert back == p
        assert "bending_stiffness_Nm_per_rad" in p.to_toml()
    path = tmp_path / "params.toml"
    path.write_text(sopra_like(3).to_toml(), encoding="utf-8")
    assert SpatialArmParams.load(path) == sopra_like(3)
    with pytest.raises(FileFormatError, match="model"):
        SpatialArmParams.from_toml(arm_001().to_toml())
    with pytest.raises(ParameterError, match="3 or 4"):
        SpatialActuation.chambers(2, 5, 0.01, 1e-5)
    with pytest.raises(ParameterError, match="segment numbers are 1..2"):
        sopra_like(2).replace(actuation=SpatialActuation.chambers(3, 3, 0.01, 1e-5))
    with pytest.raises(ParameterError, match="area_m2"):
        SpatialActuation(kind="chamber", segment=(1,), angle_rad=0.0, gain=1.0, gamma=0.0, radius_m=0.01)
    with pytest.raises(ParameterError, match="mass_model"):
        sopra_like(2).replace(mass_model="rod")
    with pytest.raises(ShapeError, match="shape"):
        SpatialPCC(sopra_like(2)).inertia(np.zeros(5))
