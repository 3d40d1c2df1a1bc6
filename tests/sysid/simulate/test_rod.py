"""The discretised elastic rod against closed forms: statics, natural frequencies, energy, the actuator filter."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sysid.errors import ParameterError
from sysid.simulate.rod import RodArm, RodResult, rod_energy, rod_equilibrium, rod_modes, simulate_rod

EI, RHO, L = 0.05, 0.3, 0.2  # [N m^2], [kg/m], [m]


def _rod(n_links: int = 40, gravity: tuple[float, float] | None = None, eta: float = 0.0, ei: float = EI) -> RodArm:
    return RodArm([L], [ei], [RHO], eta, [1.0], [0.0], gravity=gravity, links_per_segment=n_links)


def _frames(rod: RodArm, theta: np.ndarray) -> np.ndarray:
    return RodResult(np.zeros(1), theta[None], np.zeros_like(theta)[None], np.zeros((1, rod.n_segments)), rod,
                     {}).frames()[0]


def test_tip_moment_bends_the_rod_into_a_circular_arc() -> None:
    rod = _rod()
    moment = 0.1  # [N m]: tip angle M L / EI = 0.4 rad, a large deflection
    theta = rod_equilibrium(rod, [moment])
    tip = _frames(rod, theta)[-1]
    kappa = moment / EI
    # the midpoint joints give the exact tip angle for any N (each joint carries M ds / EI)
    assert math.isclose(math.atan2(tip[1, 0], tip[0, 0]), moment * L / EI, rel_tol=1e-10)
    exact = np.array([math.sin(kappa * L), 1.0 - math.cos(kappa * L)]) / kappa
    # the polygon's tip misses the arc by ~ L (kappa ds)^2 / 12 (8e-6 L here): allow twice that
    ds = L / rod.links_per_segment
    assert np.allclose(tip[:2, 2], exact, rtol=0, atol=L * (kappa * ds) ** 2 / 6.0)


def test_cantilever_under_its_own_weight_deflects_as_euler_bernoulli() -> None:
    g = 1e-3  # [m/s^2] small, so the deflection stays linear (delta / L ~ 1e-4)
    rod = _rod(gravity=(0.0, -g))
    tip = _frames(rod, rod_equilibrium(rod))[-1]
    exact = RHO * g * L**4 / (8.0 * EI)
    # discretisation error of the midpoint chain is -1/(2 N^2) = -3.1e-4 at N = 40; allow 1e-3
    assert math.isclose(-tip[1, 2], exact, rel_tol=1e-3)


def test_clamped_free_beam_natural_frequencies() -> None:
    freq, zeta = rod_modes(_rod(eta=1e-3))
    scale = math.sqrt(EI / (RHO * L**4)) / (2.0 * math.pi)
    # Euler-Bernoulli roots 1.8751 and 4.6941 (Blevins); the chain converges as 1/N^2: 1.4e-4 and 5e-4 at N = 40
    assert math.isclose(freq[0], 1.8751040687**2 * scale, rel_tol=1e-3)
    assert math.isclose(freq[1], 4.6940911330**2 * scale, rel_tol=2e-3)
    # stiffness-proportional dampers: zeta_i = eta omega_i / 2 exactly (Rayleigh damping, no gravity)
    assert np.allclose(zeta[:5], 1e-3 * 2 * math.pi * freq[:5] / 2.0, rtol=1e-8)


def test_hanging_chain_limit() -> None:
    # almost no bending stiffness: the hanging chain, omega_1 = (j_0,1 / 2) sqrt(g / L) (Bernoulli 1732)
    freq, _ = rod_modes(_rod(n_links=80, gravity=(9.81, 0.0), ei=1e-7))
    exact = 2.404825557695773 / 2.0 * math.sqrt(9.81 / L) / (2.0 * math.pi)
    # the chain's error falls as ~0.26 / N (0.33 % at N = 80, 0.64 % at 40); allow 1 %
    assert math.isclose(freq[0], exact, rel_tol=1e-2)


def test_energy_is_conserved_without_damping() -> None:
    rod = RodArm([0.1, 0.08], [0.04, 0.02], [0.3, 0.25], 0.0, [1e-3, 1e-3], [0.0, 0.0], gravity=(9.81, 3.0),
                 links_per_segment=2)  # few links: an undamped chain's fastest mode sets the step size
    theta0 = rod_equilibrium(rod, [0.2, -0.1])  # bent by moments, then released with none
    sim = simulate_rod(rod, [0.0], np.zeros((1, 2)), 0.05, theta0=theta0, rtol=1e-10, atol=1e-12)
    energy = rod_energy(rod, sim.theta, sim.omega)
    released = energy[0] - rod_energy(rod, rod_equilibrium(rod), np.zeros_like(theta0))
    assert released > 1e-3  # [J] the test moves the rod
    # a wrong inertia, velocity or gravity term drifts at O(1); the integrator at rtol 1e-10 stays ~1e-8
    assert np.ptp(energy) < 1e-6 * released


def test_actuator_moments_follow_the_softarm_filter() -> None:
    from sysid.identify.actuator import filter_commands
    from sysid.simulate.integrator import random_steps

    rod = RodArm([0.1, 0.08], [0.04, 0.02], [0.3, 0.25], 0.002, [1e-3, 2e-3], [0.05, 0.08], gravity=(9.81, 0.0),
                 links_per_segment=4, dead_time=[0.0, 0.02])
    t_u, u = random_steps(0.6, 66.7, 0.2, -100.0, 100.0, 2, seed=3)
    sim = simulate_rod(rod, t_u, u, 0.6)
    want = rod.gain * filter_commands(sim.t, t_u, u, rod.gamma, rod.dead_time)
    # both are exact double-pole responses; the ODE's states carry the integrator's rtol 1e-8
    assert np.allclose(sim.effort, want, rtol=0, atol=1e-7 * np.abs(want).max())


def test_pcc_map_and_gravity_free_statics_agree_with_pcc() -> None:
    rod = RodArm([0.1, 0.08, 0.12], [0.04, 0.02, 0.05], [0.3, 0.25, 0.2], 0.01, [1e-3, 2e-3, 1e-3],
                 [0.05, 0.08, 0.1], links_per_segment=5, command_unit="tick")
    p = rod.pcc_params()
    assert np.allclose(p.stiffness, [0.4, 0.25, 0.05 / 0.12], rtol=1e-12)  # EI / L
    assert np.allclose(p.damping, 0.01 * p.stiffness, rtol=1e-12)  # eta EI / L
    assert np.allclose(p.masses, [0.03, 0.02, 0.024], rtol=1e-12)  # rho L
    effort = np.array([0.05, -0.03, 0.02])  # [N m]
    theta = rod_equilibrium(rod, effort)
    q = RodResult(np.zeros(1), theta[None], np.zeros_like(theta)[None], np.zeros((1, 3)), rod, {}).segment_angles()[0]
    # without gravity the segment's bending under its own end moment is e / k for any curvature distribution
    assert np.allclose(q, effort / p.stiffness, rtol=1e-10)


def test_bad_rod_parameters_are_refused() -> None:
    with pytest.raises(ParameterError, match="bending_stiffness"):
        RodArm([0.1], [-1.0], [0.3], 0.0, [1.0], [0.0])
    with pytest.raises(ParameterError, match="links_per_segment"):
        RodArm([0.1], [1.0], [0.3], 0.0, [1.0], [0.0], links_per_segment=0)
