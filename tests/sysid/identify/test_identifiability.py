"""Covariances, intervals and identifiability diagnostics; coverage of the intervals over seeded trials."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sysid.identify import identifiability as ident
from sysid.identify.arm import ArmIdentifier
from sysid.identify.experiment import Experiment
from sysid.identify.output_error import rest_state
from sysid.model.params import Actuation, ArmParams, arm_001
from sysid.simulate.integrator import random_steps, simulate


def test_output_error_covariance_of_a_linear_model():
    """For r = A x - y the covariance is sigma^2 (A^T A)^-1 with sigma^2 = |r|^2 / (N - p)."""
    rng = np.random.default_rng(0)
    a = rng.normal(size=(300, 4)) * [1.0, 5.0, 0.2, 1.0]
    x_true = np.array([0.3, -1.0, 2.0, 0.5])
    y = a @ x_true + rng.normal(scale=0.1, size=300)
    x = np.linalg.lstsq(a, y, rcond=None)[0]
    r = a @ x - y
    an = ident.output_error_analysis(x, a, r, ["stiffness", "damping", "gain[0]", "gamma[0]"],
                                     log_mask=[True, True, True, False])
    s2 = r @ r / (300 - 4)
    ref = s2 * np.linalg.solve(a.T @ a, np.eye(4))  # normal-equation formula, independent of the SVD path
    np.testing.assert_allclose(an["cov"], ref, rtol=1e-10)
    assert an["sigma2"] == pytest.approx(s2)
    assert an["diagnostics"]["output_error"]["rank"] == 4


def test_ratio_interval_is_log_difference():
    cov = np.array([[0.04, 0.03, 0.0], [0.03, 0.05, 0.01], [0.0, 0.01, 0.09]])
    x = np.log([0.5, 0.1, 2e-4])
    an = {"x": x, "cov": cov, "names": ["stiffness", "damping", "gain[0]"], "log_mask": [True] * 3, "sigma2": 1.0}
    p = ArmParams(n_segments=1, lengths=0.1, masses=0.05, stiffness=0.5, damping=0.1,
                  actuation=Actuation("segment_torque", gain=[2e-4], gamma=[0.1]))
    r = ident.ratio_intervals(an, p)
    kd = r["stiffness_over_damping_per_s"]
    sd = math.sqrt(0.04 + 0.05 - 2 * 0.03)  # var(log k - log d) by hand
    assert kd.estimate[0] == pytest.approx(5.0)
    assert kd.low[0] == pytest.approx(5.0 * math.exp(-1.959963984540054 * sd))
    ak = r["gain_over_stiffness_rad_per_unit"]
    assert ak.std[0] == pytest.approx(math.sqrt(0.09 + 0.04))
    fam = ident.family_intervals(an, p)
    assert fam["stiffness_Nm_per_rad"].high[0] == pytest.approx(0.5 * math.exp(1.959963984540054 * 0.2))


def test_rank_deficient_regressor_is_named():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(100, 2))
    phi = np.column_stack([a, 2.0 * a[:, 0]])  # third column duplicates the first
    d = ident.regressor_diagnostics(phi, ["stiffness", "damping", "gain[0]"])
    assert d["rank"] == 2
    assert "stiffness" in d["rank_message"] and "gain[0]" in d["rank_message"]
    assert "damping" not in d["rank_message"].split("separate")[1].split(";")[0]


def test_bootstrap_percentiles_of_a_mean():
    """Bootstrap over 'experiments' (scalars) of a mean: ~ mean +- 1.96 s / sqrt(n)."""
    rng = np.random.default_rng(3)
    data = 0.5 + 0.05 * rng.normal(size=60)
    base = arm_001()

    def refit(idx):
        return base.replace(stiffness=float(np.mean(data[idx])))

    iv = ident.bootstrap_intervals(refit, data.size, 600, base.replace(stiffness=float(data.mean())), seed=9)
    k = iv["stiffness_Nm_per_rad"]
    half = 1.959963984540054 * data.std(ddof=1) / math.sqrt(data.size)
    # 600 resamples: the percentile ends scatter by ~5 %; the bootstrap also shrinks by sqrt((n-1)/n)
    assert (k.high[0] - k.low[0]) / 2 == pytest.approx(half, rel=0.12)
    assert k.method == "bootstrap"
    again = ident.bootstrap_intervals(refit, data.size, 600, base, seed=9)["stiffness_Nm_per_rad"]
    np.testing.assert_array_equal(again.low, k.low)  # seeded: reproducible


def test_interval_check_on_a_linear_model_is_one():
    rng = np.random.default_rng(4)
    a = rng.normal(size=(200, 3))
    y = a @ [1.0, 2.0, 3.0] + rng.normal(scale=0.2, size=200)
    x = np.linalg.lstsq(a, y, rcond=None)[0]
    an = ident.output_error_analysis(x, a, a @ x - y, ["stiffness", "damping", "gamma[0]"],
                                     log_mask=[True, True, False])
    chk = ident.interval_check(lambda v: a @ v - y, an)
    # exact quadratic cost: the increase at the interval ends is exactly the predicted sigma^2 z^2
    for name in ("stiffness", "damping", "gamma[0]"):
        assert chk["ratio_low"][name] == pytest.approx(1.0, rel=1e-9)
        assert chk["ratio_high"][name] == pytest.approx(1.0, rel=1e-9)
    assert chk["reliable"]


@pytest.mark.slow
def test_interval_coverage_over_seeded_trials():
    """30 small identifications: the 95 % intervals contain the truth >= 90 % of the time.

    A two-segment arm heavy and long enough that its inertia is visible (so every parameter is
    identifiable and the linearisation holds), one 3 s random-step record at 100 Hz, 5 mrad noise.
    """
    truth = ArmParams(n_segments=2, lengths=0.15, masses=0.2, stiffness=0.56, damping=0.1066,
                      actuation=Actuation("segment_torque", gain=[2e-4, 2.5e-4], gamma=[0.1, 0.15],
                                          command_unit="tick"))
    t_u, u = random_steps(3.0, 66.7, 0.4, -1000.0, 1000.0, 2, seed=5)
    t = np.arange(0.0, 3.0 + 1e-9, 0.01)
    q_true = simulate(truth, t_u, u, t_out=t, q0=rest_state(truth, u[0]), rtol=1e-9, atol=1e-11).q
    held = u[np.searchsorted(t_u, t, side="right") - 1]
    true_vals = {
        "stiffness_Nm_per_rad": truth.stiffness, "damping_Nms_per_rad": truth.damping,
        "gain_Nm_per_unit": truth.actuation.gain, "gamma_s": truth.actuation.gamma,
        "stiffness_over_damping_per_s": truth.stiffness / truth.damping,
        "gain_over_stiffness_rad_per_unit": truth.actuation.gain / truth.stiffness,
    }
    hits: dict[str, list[bool]] = {}
    n_trials = 30
    for trial in range(n_trials):
        rng = np.random.default_rng(1000 + trial)
        exp = Experiment(t=t, u=held, q=q_true + rng.normal(scale=0.005, size=q_true.shape))
        est = ArmIdentifier(truth, gamma_grid=np.linspace(0.03, 0.3, 10), n_refine=1).fit([exp], commands=[(t_u, u)])
        res = est.result_
        for key, iv in list(res.intervals.items()) + list(res.ratio_intervals.items()):
            inside = iv.contains(true_vals[key])
            # shared stiffness/damping repeat one interval per segment: count it once
            hits.setdefault(key, []).extend(inside[:1].tolist() if key.startswith(("stiffness", "damping"))
                                            else inside.tolist())
    pooled = np.mean([h for v in hits.values() for h in v])
    # 30 trials x 10 intervals: at a true 95 % the pooled rate falls below 90 % with probability
    # < 1e-3 even allowing for correlation between intervals of one trial
    assert pooled >= 0.90
    for key, v in hits.items():
        # per family 30-60 draws: P(rate < 80 % | 95 %) < 1e-3 by the binomial tail
        assert np.mean(v) >= 0.80, key
