"""Identification of spatial PCC arms: recovery on simulated records with known truth, scoring, errors.

The records are simulated by :func:`sysid.simulate.spatial.simulate_spatial` (tested on its own
against the numpy model) after a 3-s pre-roll under the first command, so each starts at rest
without using the identification's own rest-state solver.
"""

from __future__ import annotations

import numpy as np
import pytest

from sysid.errors import DataError, NotIdentifiableError, ParameterError, ShapeError
from sysid.identify.experiment import Experiment
from sysid.identify.spatial_fit import (
    DEFAULT_GAMMA_GRID,
    SpatialFitSettings,
    identify_spatial_arm,
    spatial_fit_percent,
)
from sysid.identify.spatial_output import spatial_rest_state
from sysid.model.params import Actuation, ArmParams
from sysid.model.spatial import SpatialPCC
from sysid.model.spatial_params import SpatialActuation, SpatialArmParams, sopra_like
from sysid.simulate.spatial import KnownLoad, simulate_spatial

FS = 100.0  # mocap rate [Hz]
NOISE_POS = 3e-4  # mocap position noise [m]; q noise: 0.3 mm on dL, 2 d (0.3 mm) / L on dx, dy


def _truth(gamma: np.ndarray) -> SpatialArmParams:
    base = sopra_like(2)
    return base.replace(bending_stiffness=[0.3, 0.25], elongation_stiffness=[600.0, 520.0],
                        bending_damping=[0.01, 0.008], elongation_damping=[2.0, 1.6],
                        actuation_gain=np.linspace(0.95e5, 1.05e5, 6), actuation_gamma=gamma)


def _commands(rng: np.random.Generator, t: np.ndarray, kind: str, pmax: float = 2.0, hold: float = 0.4) -> np.ndarray:
    tk = np.arange(0.0, t[-1] + 1e-9, hold)
    if kind == "steps":  # one chamber up at a time, another at 60 %
        lev = np.zeros((tk.size, 6))
        for i in range(tk.size):
            lev[i, i % 6] = pmax if i % 2 == 0 else 0.0
            lev[i, (i // 2) % 6] = 0.6 * pmax
    else:  # a random bending direction and size per segment and hold
        phi = np.tile(2 * np.pi * np.arange(3) / 3, 2)
        psi = np.repeat(rng.uniform(0, 2 * np.pi, (tk.size, 2)), 3, axis=1)
        amp = np.repeat(rng.uniform(0, pmax, (tk.size, 2)), 3, axis=1)
        mean = np.repeat(rng.uniform(0, pmax / 2, (tk.size, 2)), 3, axis=1)
        lev = np.clip(mean + amp * np.cos(psi - phi), 0.0, pmax)
    lev[0] = rng.uniform(0, 0.3 * pmax, 6)
    return lev[np.searchsorted(tk, t, side="right") - 1]


def _record(p: SpatialArmParams, rng: np.random.Generator, kind: str, duration: float, *, noisy: bool,
            name: str) -> tuple[Experiment, np.ndarray]:
    t = np.arange(0.0, duration, 1.0 / FS)
    u = _commands(rng, t, kind)
    sim = simulate_spatial(p, np.concatenate([[-3.0], t]), np.concatenate([u[:1], u]), float(t[-1]), t_out=t,
                           rtol=1e-8, atol=1e-10)
    if not noisy:
        return Experiment(t=t, u=u, q=sim.q, qd=sim.qd, command_unit="bar", name=name), sim.q
    d, length = np.repeat(p.chamber_distance, 3), np.repeat(p.lengths, 3)
    sd = np.where(np.arange(6) % 3 == 2, NOISE_POS, 2 * d * NOISE_POS / length)
    q = sim.q + rng.normal(size=sim.q.shape) * sd
    drop = rng.random(t.size) < 0.01  # ~1 % dropped frames, bridged linearly (as the mocap estimator does)
    drop[[0, -1]] = False
    for c in range(6):
        q[drop, c] = np.interp(t[drop], t[~drop], q[~drop, c])
    return Experiment(t=t, u=u, q=q, command_unit="bar", source={"measurement_var": sd**2}, name=name), sim.q


@pytest.fixture(scope="module")
def exact() -> tuple[SpatialArmParams, list[Experiment]]:
    grid = np.asarray(DEFAULT_GAMMA_GRID)
    p = _truth(grid[[5, 6, 7, 6, 5, 8]])  # on the grid: the grid alone is then exact
    rng = np.random.default_rng(11)
    return p, [_record(p, rng, k, 3.0, noisy=False, name=k)[0] for k in ("steps", "direction")]


def _values(p: SpatialArmParams, names: tuple[str, ...]) -> np.ndarray:
    table = {}
    for fam in ("bending_stiffness", "elongation_stiffness", "bending_damping", "elongation_damping"):
        for i, v in enumerate(getattr(p, fam)):
            table[f"{fam}[{i}]"] = v
    for j, (g, gam) in enumerate(zip(p.actuation.gain, p.actuation.gamma)):
        table[f"gain[{j}]"], table[f"gamma[{j}]"] = g, gam
    seg = np.asarray(p.actuation.segment) - 1
    for i in range(p.n_segments):
        table[f"gamma_segment[{i}]"] = float(p.actuation.gamma[seg == i][0])
    return np.array([table[nm] for nm in names])


def test_exact_records_equation_error_recovers_the_arm(exact: tuple[SpatialArmParams, list[Experiment]]) -> None:
    p, exps = exact
    res = identify_spatial_arm(exps, p.replace(bending_stiffness=1.0, actuation_gain=1.0),
                               settings=SpatialFitSettings(output_error=False))
    truth = _values(p, res.free)
    rel = np.abs(res.estimate / truth - 1)
    lin = [not nm.startswith("gamma") for nm in res.free]
    # exact q, q' (the simulation's, rtol 1e-8): the filtered equations hold up to the first-order-hold
    # discretisation of H and the 1e-8 integration error, measured 5e-4 relative at most (elongation
    # damping, the smallest term); 2e-3 leaves a margin
    assert np.max(rel[lin]) < 2e-3, dict(zip(res.free, rel))
    # the grid holds the true gammas; the variable projection stays there to its tolerance
    assert np.max(rel[~np.asarray(lin)]) < 1e-3
    # a fresh simulation of the estimate reproduces the records: fit ~100 % (closed form for exact data)
    assert np.all(res.fit_percent > 99.9)
    assert res.interval95.shape == (len(res.free), 2)
    assert np.all(np.isnan(res.interval95[~np.asarray(lin)]))  # gammas: not estimated without output error
    assert np.all((res.interval95[lin, 0] <= res.estimate[lin]) & (res.estimate[lin] <= res.interval95[lin, 1]))


def test_fit_percent_of_the_truth_matches_the_closed_form(exact: tuple[SpatialArmParams, list[Experiment]]) -> None:
    p, exps = exact
    # noiseless records: the truth's own simulation from its rest state reproduces them (fit 100 %
    # up to the simulations' rtol 1e-6 and the pre-roll's settling, both far below 0.01 %)
    assert np.all(spatial_fit_percent(p, exps) > 99.99)
    # with added noise n the truth's residual is -n: fit = 100 (1 - ||n|| / ||y - mean y||) per coordinate
    rng = np.random.default_rng(3)
    noisy = []
    for e in exps:
        noisy.append(Experiment(t=e.t, u=e.u, q=e.q + rng.normal(size=e.q.shape) * 2e-4, command_unit="bar"))
    y = np.concatenate([e.q for e in noisy])
    n = y - np.concatenate([e.q for e in exps])
    expect = 100 * (1 - np.linalg.norm(n, axis=0) / np.linalg.norm(y - y.mean(axis=0), axis=0))
    # the difference is the truth's simulation error against the records (~1e-8 m) over ||n|| ~ 1e-3 m
    np.testing.assert_allclose(spatial_fit_percent(p, noisy), expect, atol=0.01)


def test_noisy_records_output_error_recovers_stiffness_damping_and_gains() -> None:
    grid = np.asarray(DEFAULT_GAMMA_GRID)
    gamma = np.repeat([0.047, 0.056], 3)  # off the grid, one per segment
    p = _truth(gamma)
    rng = np.random.default_rng(7)
    recs = [_record(p, rng, k, 2.5, noisy=True, name=k) for k in ("steps", "direction")]
    exps = [e for e, _ in recs]
    # a few iterations from the equation error's start (measured: the cost settles by the third)
    settings = SpatialFitSettings(gamma_grid=tuple(grid), gamma_mode="segment", max_nfev=4)
    res = identify_spatial_arm(exps, p, settings=settings)
    truth = _values(p, res.free)
    err = res.estimate / truth - 1
    # each estimate within its own 95 % sandwich interval widened to ~4 standard errors (a miss has
    # probability < 1e-4 per entry if the intervals are right): the intervals are not too narrow
    lo, hi = np.log(res.interval95[:, 0]), np.log(res.interval95[:, 1])
    half = (hi - lo) / 2
    assert np.all(np.abs(np.log(res.estimate / truth)) <= 2 * half), dict(zip(res.free, err))
    # and absolutely: stiffness and gains within 3 % (their 95 % half-widths here are 0.8-2.9 %,
    # the errors measured 0.7 % at most)
    stiff_gain = [nm.split("[")[0] in ("bending_stiffness", "elongation_stiffness", "gain") for nm in res.free]
    assert np.max(np.abs(err[stiff_gain])) < 0.03, dict(zip(res.free, err))
    # the model is right and the weights are the noise: no mismatch
    assert not res.mismatch, res.mismatch_reasons
    # in-sample fit is bounded by the noise n: the truth scores 100 (1 - ||n|| / ||y - mean y||), and the
    # estimate (fitted to these records) within 0.5 points of it (measured: 0.02 points)
    y = np.concatenate([e.q for e in exps])
    n = y - np.concatenate([q for _, q in recs])
    ceiling = 100 * (1 - np.linalg.norm(n, axis=0) / np.linalg.norm(y - y.mean(axis=0), axis=0))
    assert np.all(res.fit_percent > ceiling - 0.5), (res.fit_percent, ceiling)
    assert any("bending_stiffness[0]" in line for line in res.summary_lines())


def test_rest_state_is_a_static_equilibrium_of_the_model() -> None:
    p = _truth(np.full(6, 0.05))
    u0 = np.array([1.5, 0.2, 0.0, 0.3, 1.0, 0.4])
    load = KnownLoad(segment=1, s=1.0, t=np.array([0.0]), force=np.array([[0.0, 0.3, -0.2]]))
    q0 = spatial_rest_state(p, u0, [load])
    model = SpatialPCC(p)
    acc = model.forward_dynamics(q0, np.zeros(6), p.actuation.gain * u0, f_ext=np.array([0.0, 0.3, -0.2]))
    # at rest the (independent numpy) model accelerates by nothing; the scale of a unit mismatch in
    # force over the mass is ~1e3 m/s^2 per N, so 1e-6 m/s^2 is a force balance to ~1e-9 N
    assert np.max(np.abs(acc)) < 1e-6
    # the pre-roll of the records ends there too (3 s of damped settling: residual motion < 1 um)
    sim = simulate_spatial(p, np.array([-3.0, 0.0]), np.tile(u0, (2, 1)), 0.0, t_out=np.array([0.0]),
                           loads=[KnownLoad(segment=1, s=1.0, t=np.array([-3.0]), force=np.array([[0.0, 0.3, -0.2]]))],
                           rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(sim.q[0], q0, atol=1e-6)


def test_bad_input_gets_one_line_errors(exact: tuple[SpatialArmParams, list[Experiment]]) -> None:
    p, exps = exact
    planar = ArmParams(n_segments=2, lengths=0.1, masses=0.1, stiffness=0.3, damping=0.01,
                       actuation=Actuation("segment_torque", gain=[1.0, 1.0], gamma=[0.05, 0.05]))
    with pytest.raises(ParameterError, match="expected a SpatialArmParams"):
        identify_spatial_arm(exps, planar)  # type: ignore[arg-type]
    e = exps[0]
    with pytest.raises(ShapeError, match="needs 6"):
        identify_spatial_arm([Experiment(t=e.t, u=e.u, q=e.q[:, :4])], p)
    with pytest.raises(ShapeError, match="6 actuators"):
        identify_spatial_arm([Experiment(t=e.t, u=e.u[:, :5], q=e.q)], p)
    flat = e.u.copy()
    flat[:, 2] = 0.5
    with pytest.raises(NotIdentifiableError, match=r"actuator\(s\) \[2\] never changes"):
        identify_spatial_arm([Experiment(t=e.t, u=flat, q=e.q)], p)
    with pytest.raises(NotIdentifiableError, match="too little data"):
        identify_spatial_arm([Experiment(t=e.t[:8], u=e.u[:8], q=e.q[:8])], p)
    with pytest.raises(ShapeError, match="one list of KnownLoad per experiment"):
        identify_spatial_arm(exps, p, loads=[[]])
    f2 = Experiment(t=e.t, u=e.u, q=e.q, f_ext=np.zeros((e.t.size, 2)), f_ext_point=(1, 0.1))
    with pytest.raises(ShapeError, match=r"needs \(N, 3\)"):
        identify_spatial_arm([f2], p)
    with pytest.raises(ShapeError, match="2 columns \\(planar\\) or 3"):
        Experiment(t=e.t, u=e.u, q=e.q, f_ext=np.zeros((e.t.size, 4)), f_ext_point=(1, 0.1))
    with pytest.raises(ParameterError, match="tendon actuation"):
        identify_spatial_arm(exps, p.replace(actuation=SpatialActuation(
            kind="tendon", segment=(1, 1, 1, 2, 2, 2), angle_rad=np.tile([0.0, 2.1, 4.2], 2), gain=1.0,
            gamma=0.05, radius_m=0.012)))
    with pytest.raises(ParameterError, match="gamma_mode"):
        SpatialFitSettings(gamma_mode="actuator")  # type: ignore[arg-type]
    with pytest.raises(DataError, match="none given"):
        identify_spatial_arm([], p)
