"""The spatial simulator's Rosenbrock-W path: its tableaux against the W-method order on a linear
problem with a wrong Jacobian (closed form by the matrix exponential), its lean model against the
numpy model, and its trajectories (fresh and kept Jacobians) against scipy DOP853 and Rodas4."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from sysid.errors import ParameterError
from sysid.model.spatial import SpatialPCC
from sysid.model.spatial_params import SpatialActuation, SpatialArmParams
from sysid.simulate import spatial_rosw as rosw
from sysid.simulate.spatial import KnownLoad, pack_spatial, simulate_spatial

_ORDER = ("geo", "kd", "glob", "pts", "wmat", "mu", "amat", "rho", "route")


def arm(kind: str = "chamber", mass_model: str = "chord_midpoint", n: int = 3) -> SpatialArmParams:
    if kind == "chamber":
        act = SpatialActuation.chambers(n, 3, radius_m=0.011, area_m2=4e-5, gain=1e5, gamma=0.03)
    elif kind == "tendon":
        act = SpatialActuation(kind="tendon", segment=(1, n, n), angle_rad=[0.3, 2.0, 4.0], gain=1.0, gamma=0.03,
                               radius_m=[0.02, 0.015, 0.02])
    else:
        act = SpatialActuation(kind="segment_torque", segment=tuple(range(1, n + 1)), angle_rad=0.7, gain=1.0,
                               gamma=0.03)
    return SpatialArmParams(
        n_segments=n, lengths=[0.1, 0.08, 0.12][:n], chamber_distance=[0.012, 0.01, 0.015][:n],
        masses=[0.12, 0.09, 0.07][:n], bending_stiffness=0.3, elongation_stiffness=600.0, bending_damping=0.01,
        elongation_damping=2.0, actuation=act, gravity=(9.81, 0.0, 0.0), mass_model=mass_model, quadrature_points=3,
    )


def _w_step(name: str, lmat: np.ndarray, amat: np.ndarray, y: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """One step of the method as published (untransformed stages ``k_i``) on ``y' = L y``, with ``A`` for J."""
    tab = rosw.TABLEAUX[name]
    alpha, gam, b, bhat = (np.array(tab[k]) for k in ("alpha", "gamma", "b", "bhat"))
    s = b.size
    k = np.zeros((s, y.size))
    eye = np.eye(y.size)
    for i in range(s):
        rhs = h * lmat @ (y + alpha[i, :i] @ k[:i]) + h * amat @ (gam[i, :i] @ k[:i])
        k[i] = np.linalg.solve(eye - h * gam[i, i] * amat, rhs)
    return y + b @ k, y + bhat @ k


def _transformed_step(name: str, lmat: np.ndarray, amat: np.ndarray, y: np.ndarray, h: float) -> np.ndarray:
    """The same step through :func:`transformed_tableau` (the form the compiled kernel runs)."""
    tab = rosw.transformed_tableau(name)
    s = tab.shape[1]
    u = np.zeros((s, y.size))
    for i in range(s):
        ys = y + tab[i, :i] @ u[:i]
        rhs = lmat @ ys + (tab[:i, i] @ u[:i]) / h
        u[i] = np.linalg.solve(np.eye(y.size) / (h * tab[i, i]) - amat, rhs)
    return y + tab[s] @ u


@pytest.mark.parametrize("name", ["ros34pw2", "ros34pw3"])
def test_w_methods_keep_order_three_with_a_wrong_jacobian(name):
    # a damped oscillator plus a stiff mode; the method sees A = 0.6 L + a skew part instead of L
    lmat = np.array([[0.0, 1.0, 0.0], [-40.0, -0.8, 2.0], [0.0, 0.0, -300.0]])
    amat = 0.6 * lmat + np.array([[0.0, 0.3, 0.0], [-0.3, 0.0, 0.0], [0.0, 0.0, 0.0]])
    y0 = np.array([1.0, 0.0, 1.0])
    t_end = 1.0
    exact = expm(lmat * t_end) @ y0
    errs = []
    for n_steps in (200, 400, 800):
        y = y0.copy()
        for _ in range(n_steps):
            y_t = _transformed_step(name, lmat, amat, y, t_end / n_steps)
            y, _ = _w_step(name, lmat, amat, y, t_end / n_steps)
            # the transformed stages are an exact rewrite: round-off apart they give the same step
            np.testing.assert_allclose(y_t, y, rtol=1e-12, atol=1e-14)
        errs.append(np.abs(y - exact).max())
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    # W-order 3 for both (ROS34PW3 is of order 4 only with the exact Jacobian): halving h divides
    # the global error by ~8; 2.7 allows for the pre-asymptotic part at these step sizes
    assert np.all(orders > 2.7), orders


def test_w_method_embedded_estimate_is_of_lower_order():
    # the error estimate y - y_hat shrinks like h^3 (embedded order 2): a local-error check
    lmat = np.array([[0.0, 1.0], [-40.0, -0.8]])
    amat = 0.5 * lmat
    y0 = np.array([1.0, 0.0])
    est = []
    for h in (0.02, 0.01, 0.005):
        y, yh = _w_step("ros34pw2", lmat, amat, y0, h)
        est.append(np.abs(y - yh).max())
    orders = np.log2(np.array(est[:-1]) / np.array(est[1:]))
    assert np.all(orders > 2.7) and np.all(orders < 3.5), orders  # local error of an order-2 method: h^3


@pytest.mark.parametrize("kind", ["chamber", "tendon", "segment_torque"])
@pytest.mark.parametrize("mass_model", ["chord_midpoint", "distributed"])
def test_lean_model_equals_the_numpy_model(kind, mass_model):
    p = arm(kind, mass_model)
    model = SpatialPCC(p)
    pk = pack_spatial(p)
    rng = np.random.default_rng(7)
    q = np.empty((3, 3))
    q[:, :2] = rng.normal(size=(3, 2)) * p.chamber_distance[:, None]
    q[:, 2] = rng.normal(size=3) * 0.004
    q = q.reshape(-1)
    qd = rng.normal(size=9) * 0.3  # fast enough that the convective terms matter
    e = np.abs(rng.uniform(-1, 3, size=model.m)) * (1e4 if kind == "chamber" else 1.0)
    force = np.array([0.1, 0.2, -0.3])
    out = np.zeros(9)
    ok = rosw.fast_accelerations(q, qd, e, force[None, :], *(pk[k] for k in _ORDER), np.array([[1.0, 0.5]]), out)
    ref = model.forward_dynamics(q, qd, e, f_ext=force, f_point=(1, 0.5))
    assert ok
    # the same exact formulas arranged differently: round-off of an ill-conditioned B only
    np.testing.assert_allclose(out, ref, atol=1e-9 * np.abs(ref).max())


def _scenario() -> tuple[SpatialArmParams, np.ndarray, np.ndarray, KnownLoad, np.ndarray]:
    p = arm("chamber", n=2)
    t_u = np.array([0.0, 0.01, 0.05])
    u = np.zeros((3, 6))
    u[1] = [0.3, 0.0, 0.1, 0.0, 0.2, 0.0]  # bar
    u[2] = [0.0, 0.2, 0.0, 0.3, 0.0, 0.1]
    load = KnownLoad(segment=1, s=1.0, t=[0.03, 0.12], force=[[0.0, 0.2, -0.1], [0.0, 0.0, 0.0]])
    return p, t_u, u, load, np.linspace(0.0, 0.2, 41)


@pytest.mark.parametrize("method", ["ros34pw2", "ros34pw3"])
def test_fresh_and_kept_jacobians_match_rodas4_at_tight_tolerance(method):
    p, t_u, u, load, t_out = _scenario()
    # Rodas4 (checked against scipy DOP853 in test_spatial_simulate) at a tolerance well below the runs'
    ref = simulate_spatial(p, t_u, u, 0.2, t_out=t_out, loads=[load], rtol=1e-11, atol=1e-14, method="rodas4").q
    size = np.abs(ref).max()
    assert size > 1e-4  # it moved
    fresh = simulate_spatial(p, t_u, u, 0.2, t_out=t_out, loads=[load], rtol=1e-8, atol=1e-12, method=method,
                             jacobian_every=1)
    kept = simulate_spatial(p, t_u, u, 0.2, t_out=t_out, loads=[load], rtol=1e-8, atol=1e-12, method=method,
                            jacobian_every=50)
    # rtol 1e-8 per step, accumulated over a few hundred steps and the cubic outputs: ~1e-6 of the motion
    np.testing.assert_allclose(fresh.q, ref, atol=1e-5 * size)
    np.testing.assert_allclose(kept.q, ref, atol=1e-5 * size)
    # the kept Jacobian was kept (refreshed at most every 50 accepted steps, or after a rejection)
    assert kept.stats["jacobian_evaluations"] <= kept.stats["steps"] / 50 + kept.stats["rejected"] + 1
    assert fresh.stats["jacobian_evaluations"] >= fresh.stats["steps"]


def test_default_w_run_of_a_three_segment_arm_tracks_a_tight_reference():
    # 2 s of random pressure steps on a 3-segment arm: the default tolerances against Rodas4 at 1e-10
    p = arm("chamber", n=3)
    rng = np.random.default_rng(3)
    t_u = np.arange(0.0, 2.0, 0.25)
    u = rng.uniform(0.0, 0.5, size=(t_u.size, 9))
    ref = simulate_spatial(p, t_u, u, 2.0, rtol=1e-10, atol=1e-12, method="rodas4")
    res = simulate_spatial(p, t_u, u, 2.0)
    assert np.abs(ref.q).max() > 5e-3  # a motion of several mm
    # the defaults are chosen for a q error of ~1e-5 m over 10 s; 2 s stays below that
    assert np.abs(res.q - ref.q).max() < 1e-5
    assert res.stats["jacobian_evaluations"] < res.stats["steps"] / 5  # the Jacobian is kept over steps


def test_method_errors_are_one_line():
    p, t_u, u, _, _ = _scenario()
    with pytest.raises(ParameterError, match="method"):
        simulate_spatial(p, t_u, u, 0.2, method="rk4")
    with pytest.raises(ParameterError, match="rodas4"):
        simulate_spatial(p, t_u, u, 0.2, jacobian="fd")
