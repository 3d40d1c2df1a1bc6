"""Held-out part of the fit (``FitSettings.holdout``) and the model-mismatch flag, on synthetic truth.

The arm is small (two segments, 1.5-s steps at 100 Hz with white noise on q) so that each fit takes
seconds; the noise variance the records carry is the one they were made with.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cli.main import main
from sensing.pipeline import FitSettings, fit_arm
from sensing.pipeline.holdout import fit_part, plan_holdout, record_kind, validation_basis
from sensing.pipeline.load import ExperimentSet
from sysid.errors import DataError, ParameterError
from sysid.identify.experiment import Experiment
from sysid.identify.mismatch import UNTRUSTED
from sysid.model.params import Actuation, ArmParams
from sysid.simulate.integrator import random_steps, simulate, step_commands

TRUTH = ArmParams(n_segments=2, lengths=[0.063, 0.063], masses=[0.034, 0.034], stiffness=0.56, damping=0.1066,
                  actuation=Actuation(kind="segment_torque", gain=[9e-5, 1.1e-4], gamma=[0.1, 0.15],
                                      command_unit="tick"))
SIGMA = 2e-3  # [rad] white noise on q
DURATION, T_STEP = 1.5, 0.2  # [s]
QUICK = FitSettings(gamma_grid=(0.05, 0.133, 0.217, 0.3), n_refine=1, max_nfev=40, swap_check=False,
                    known_stiffness=0.56)


def held(t_u: np.ndarray, u: np.ndarray, t: np.ndarray) -> np.ndarray:
    return u[np.clip(np.searchsorted(t_u, t, side="right") - 1, 0, None)]


def record(t_u, u, seed, *, softening=0.0, name="", load=None):
    """A simulated record; ``softening`` s: the plant's actuators give u (1 - s u / 900) (the model lacks it)."""
    plant_u = u * (1.0 - softening * u / 900.0)
    ext = () if load is None else (load,)
    sim = simulate(TRUTH, t_u, plant_u, float(t_u[-1]), output_rate_hz=100.0, external=ext)
    q = sim.q + np.random.default_rng(seed).normal(scale=SIGMA, size=sim.q.shape)
    kw = {}
    if load is not None:
        kw = {"f_ext": np.tile(load.force, (sim.t.size, 1)), "f_ext_point": (load.segment, load.s)}
    return Experiment(t=sim.t, u=held(t_u, u, sim.t), q=q, source={"measurement_var": [SIGMA**2] * 2, "file": name},
                      name=name, **kw), (t_u, u)


def steps(softening, seed0):
    out = []
    for k, amp in enumerate((300.0, 600.0, 900.0)):
        t_u, u = step_commands(amp, t_step=T_STEP, duration=DURATION, rate_hz=66.7, m=2)
        out.append(record(t_u, u, seed0 + k, softening=softening, name=f"step_{amp:.0f}"))
    return [e for e, _ in out], [c for _, c in out]


@pytest.fixture(scope="module")
def fits():
    """The same protocol on a matched plant and on one whose actuators soften (up to -25 % at 900 ticks)."""
    out = {}
    for label, soft in (("matched", 0.0), ("mismatched", 0.25)):
        exps, cmds = steps(soft, 10)
        out[label] = fit_arm(exps, TRUTH.replace(stiffness=1.0, damping=1.0), QUICK, commands=cmds)
    return out


# ============================================================================ the plan
def test_auto_holds_out_the_least_excited_of_three_steps_and_cuts_varied_records():
    exps, cmds = steps(0.0, 0)
    t_u, u = random_steps(4.0, 66.7, 0.4, -600.0, 600.0, 2, seed=1)
    rand = record(t_u, np.round(u), 7, name="random")
    from sysid.simulate.contact import PointForcePulse

    tl = np.arange(int(2.0 * 66.7) + 1) / 66.7
    load = record(tl, np.zeros((tl.size, 2)), 8, name="load",
                  load=PointForcePulse(segment=1, s=0.063, t_start=0.0, t_end=math.inf, force=(0.0, 0.05)))
    all_e, all_c = exps + [rand[0], load[0]], cmds + [rand[1], load[1]]
    assert [record_kind(e, c) for e, c in zip(all_e, all_c)] == ["step", "step", "step", "varied", "known load"]
    plan = plan_holdout(all_e, all_c, "auto")
    assert plan.whole == (0,)  # step_300: (600^2 + 900^2) / (300^2 + ...) = 93 % of the steps' information kept
    # the random-step record (the only one of its kind) loses its last 30 %; the load record is kept whole
    assert plan.split_s[3] == pytest.approx(0.7 * rand[0].duration) and plan.split_s[4] is None
    assert "step_300 (whole)" in plan.note and "random after" in plan.note
    fe, fc, _ = fit_part(all_e, all_c, plan)
    assert [e.name for e in fe] == ["step_600", "step_900", "random", "load"]
    assert fe[2].t[-1] < plan.split_s[3] and fc[2][0][-1] <= fe[2].t[-1] + 1e-12  # commands cut with it
    # two steps: no whole record, and their settled tails show nothing: nothing held out, said so
    two = plan_holdout(exps[1:], cmds[1:], "auto")
    assert two.empty and "in-sample" in two.note
    assert plan_holdout(all_e, all_c, "none").empty
    frac = plan_holdout(all_e, all_c, 0.5)  # a fraction: tails only, no whole record
    assert frac.whole == () and frac.split_s[3] == pytest.approx(0.5 * rand[0].duration)
    with pytest.raises(DataError, match="no record has a command change in its last 30 %"):
        plan_holdout(exps, cmds, 0.3)


def test_fit_part_cuts_an_experiment_set_consistently():
    exps, cmds = steps(0.0, 0)
    t_u, u = random_steps(4.0, 66.7, 0.4, -600.0, 600.0, 2, seed=1)
    rand, rc = record(t_u, np.round(u), 7, name="random")
    all_e = exps + [rand]
    data = ExperimentSet(tuple(all_e), tuple(cmds + [rc]), tuple(e.q.copy() for e in all_e),
                         sources=tuple(e.name for e in all_e),
                         actuator_outputs=tuple((e.t, e.u.astype(float)) for e in all_e))
    plan = plan_holdout(all_e, data.commands, "auto")
    _, _, sub = fit_part(all_e, data.commands, plan, data)
    assert len(sub) == 3 and sub.sources == ("step_600", "step_900", "random")
    cut = sub.experiments[2]
    assert cut.t[-1] < plan.split_s[3] and sub.measured_q[2].shape == cut.q.shape
    assert sub.actuator_outputs[2][0][-1] <= cut.t[-1] and sub.commands[2][0][-1] <= cut.t[-1] + 1e-12


def test_holdout_setting_and_the_cli_refusal(tmp_path, capsys):
    assert FitSettings().holdout == "auto"
    assert FitSettings(holdout="0.3").holdout == pytest.approx(0.3) and FitSettings(holdout=0).holdout == "none"
    for bad in (1.5, "half", True):
        with pytest.raises(ParameterError, match="holdout"):
            FitSettings(holdout=bad)
    code = main(["fit", str(tmp_path / "run.mcap"), "--holdout", "0.3", "--no-holdout", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("error:") and "--no-holdout" in err and len(err.splitlines()) == 1


def test_validation_basis_from_the_fit_provenance():
    extra = {"provenance": {"input_files": ["d/step_300.mcap", "d/step_600.mcap"], "input_sha256": ["a", "b"]},
             "metrics": {"holdout": {"parts": {"0": {"record": "step_300", "whole": True, "file": "d/step_300.mcap"}},
                                     "fitted_files": ["d/step_600.mcap"]}}}
    assert validation_basis(extra, ["a"]) == "held-out"  # an input, but held out whole
    assert validation_basis(extra, ["b"]) == "in-sample"
    assert validation_basis(extra, ["c"]) == "held-out"  # never an input
    assert validation_basis(extra, ["b", "c"]) == "partly in-sample"
    del extra["metrics"]  # a fit without a holdout record: every input counts as seen
    assert validation_basis(extra, ["a"]) == "in-sample"


# ============================================================================ fits
def test_matched_plant_fits_held_out_data_to_the_noise_and_raises_no_flag(fits):
    fit = fits["matched"]
    res = fit.result
    assert [d["record"] for d in fit.held_out.per_record] == ["step_300"]  # held out whole, by default
    # a right model predicts the held-out record to the noise: RMSE = SIGMA within its spread over
    # 150 samples per segment (1 / sqrt(300) = 6 %, x 3) plus the parameters' own error (< 2 %)
    np.testing.assert_allclose(fit.held_out.rmse, SIGMA, rtol=0.2)
    assert res.metrics["held_out_fit_percent"] == fit.held_out.fit_percent.tolist()
    assert len(res.metrics["in_sample_fit_percent"]) == 2
    assert not res.diagnostics["model_mismatch"], res.diagnostics["model_mismatch_reasons"]
    assert res.diagnostics["mismatch"]["held_out"]["passes"]
    assert res.diagnostics["interval_check"]["reliable"]
    # white residuals, independent between segments: the sandwich's standard deviations agree with
    # the classic ones (its own estimation spread with a few lags over 300 samples is ~10 %, x 3)
    ratio = np.array(list(res.diagnostics["hac"]["std_ratio"].values()))
    np.testing.assert_allclose(ratio, 1.0, atol=0.3)
    assert "HAC" in res.diagnostics["interval_method"] and res.classic_intervals
    assert all(UNTRUSTED not in iv.method for iv in res.intervals.values())
    # the truth inside the reported 95 % intervals (10 intervals of one fit: a miss has p ~ 0.4,
    # so only the sharp ratios and the gains, whose errors the scale reference does not absorb)
    assert np.all(res.intervals["gain_Nm_per_unit"].contains(TRUTH.actuation.gain))


def test_mismatched_plant_raises_the_flag_and_untrusts_the_intervals(fits):
    res = fits["mismatched"].result
    d = res.diagnostics
    assert d["model_mismatch"]
    reasons = " ".join(d["model_mismatch_reasons"])
    for part in ("not white", "measurement noise variance", "records disagree"):
        assert part in reasons, part
    # the held-out step is predicted worse than the fitted ones (1.25-1.31 x here, 1.00-1.05 x for the
    # matched plant): the least sensitive of the four checks, at its threshold of 1.3 for this plant
    held = np.array(d["mismatch"]["held_out"]["ratio"])
    assert np.all(held > 1.15) and np.all(held > np.array(fits["matched"].result.diagnostics["mismatch"]["held_out"]
                                                          ["ratio"]) + 0.1)
    assert d["interval_check"]["reliable"] is False and d["interval_check"]["reason"].startswith("model mismatch")
    assert all(UNTRUSTED in iv.method for iv in list(res.intervals.values()) + list(res.ratio_intervals.values()))
    assert any("model mismatch" in w for w in fits["mismatched"].warnings)
    # the sandwich widens the intervals where the residuals are coloured
    assert d["hac"]["std_ratio_max"] > 2.0


def test_outputs_label_every_fit_percent_and_keep_the_classic_intervals(fits, tmp_path):
    from sensing.pipeline import write_fit_outputs
    from sysid.identify.results import read_params_toml

    out = write_fit_outputs(tmp_path / "fit", fits["mismatched"], figures=False)
    _, rest = read_params_toml(out.params)
    assert set(rest["classic_intervals"]) >= {"damping_Nms_per_rad", "gain_Nm_per_unit", "gamma_s"}
    assert rest["diagnostics"]["model_mismatch"] is True and rest["diagnostics"]["model_mismatch_reasons"]
    assert rest["diagnostics"]["interval_check"]["reliable"] is False
    m = rest["metrics"]
    assert len(m["in_sample_fit_percent"]) == len(m["held_out_fit_percent"]) == 2
    assert m["holdout"]["parts"]["0"]["record"] == "step_300"  # TOML keeps a list of tables as "0", "1", ...
    text = (out.report / "summary.md").read_text(encoding="utf-8")
    assert "in-sample fit [%]" in text and "held-out fit [%]" in text and "NOT to be trusted" in text
    assert "| fit [%] |" not in text  # no unlabelled fit %
