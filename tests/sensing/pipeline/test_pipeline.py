"""``sensing.pipeline`` (settings, load, fit, validation, outputs): recordings -> experiments -> fit -> outputs, checked piece by piece.

The recordings come from the simulator (known truth) through :func:`sensing.mocap.synthetic.mocap_recording`;
a small two-segment arm keeps every fit here to about a second.
"""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest

from sensing.io.manifest import ArmGeometry, CommandRole, FrameRole, LoadRole, Manifest, Units
from sensing.io.recording import Channel, Recording
from sensing.pipeline import (
    ExperimentSet,
    FitSettings,
    arm_guess,
    fit_arm,
    grid_from_spec,
    load_experiments,
    measured_fit_percent,
    validate_arm,
    write_fit_outputs,
    write_validation_outputs,
)
from sysid.errors import DataError, OutputExistsError, ParameterError
from sysid.identify.output_error import rest_state
from sysid.identify.results import read_params_toml
from sysid.model.params import Actuation, ArmParams
from sysid.simulate.contact import PointForcePulse
from sysid.simulate.integrator import random_steps, simulate, step_commands

ROT_NOISE_DEG = 0.3
TRUTH = ArmParams(n_segments=2, lengths=0.063, masses=0.034, stiffness=0.56, damping=0.1066,
                  actuation=Actuation("segment_torque", gain=[1.6e-4, 2.4e-4], gamma=[0.1, 0.25], command_unit="tick"),
                  name="two-segment test arm")
MAN = Manifest(
    commands=tuple(CommandRole(index=j, channel="/commands", field=j, unit="tick") for j in range(2)),
    frames=tuple(FrameRole(index=j, channel="/tf/base" if j == 0 else f"/tf/end{j}") for j in range(3)),
    units=Units(position="m", up_axis="z"), arm=ArmGeometry(n_segments=2, lengths_m=(0.063, 0.063)),
)
MAN_LOAD = Manifest(commands=MAN.commands, frames=MAN.frames, units=MAN.units, arm=MAN.arm,
                    loads=(LoadRole(name="tip", channel="/load/tip", fields=("fx", "fy", "fz"), segment=2,
                                    arc_length_m=0.063),))


def simulated(t_u, u, duration, seed, *, q0=None, external=(), extra=None, truth=TRUTH):
    from sensing.mocap.synthetic import mocap_recording

    sim = simulate(truth, t_u, u, duration, output_rate_hz=1000.0, q0=q0, external=external, rtol=1e-8, atol=1e-10)
    rec = mocap_recording(sim.t, sim.frames(), t_u, u, command_rate_hz=None, rot_noise_deg=ROT_NOISE_DEG, seed=seed,
                          extra_channels=extra, command_unit="tick")
    return rec, sim


def step_recording(amp, seed):
    t_u, u = step_commands(amp, t_step=0.5, duration=3.0, rate_hz=66.7, m=2)
    return simulated(t_u, u, 3.0, seed)


@pytest.fixture(scope="module")
def steps():
    return [step_recording(a, 10 + k) for k, a in enumerate((400.0, 900.0))]


@pytest.fixture(scope="module")
def quick_fit(steps):
    data = load_experiments([r for r, _ in steps], MAN)
    settings = FitSettings(gamma_grid="0.05:0.3:6", n_refine=1, max_nfev=30)
    return data, settings, fit_arm(data, arm_guess(data, masses_kg=0.034), settings)


# ============================================================================ settings
def test_grid_specs():
    np.testing.assert_allclose(grid_from_spec("0.02:0.4:20"), np.linspace(0.02, 0.4, 20))
    assert grid_from_spec("0.2, 0.05,0.1") == (0.05, 0.1, 0.2)
    assert grid_from_spec({"start": 0.0, "stop": 0.1, "count": 3}) == (0.0, 0.05, 0.1)
    assert grid_from_spec(0.1) == (0.1,)
    for bad in ("0.1:0.2", "x", [-0.1], {"start": 0.1}, True, "0.1:0.2:0"):
        with pytest.raises(ParameterError, match="start:stop:count"):
            grid_from_spec(bad, "gamma_grid")


def test_settings_file_options_and_refusals(tmp_path):
    f = tmp_path / "fit.toml"
    f.write_text('[fit]\ngamma_grid = "0.05:0.2:4"\nshare_stiffness = false\nn_refine = 3\n', encoding="utf-8")
    s = FitSettings.load(f)
    assert s.gamma_grid == pytest.approx((0.05, 0.1, 0.15, 0.2))
    assert (s.share_stiffness, s.n_refine, s.share_damping) == (False, 3, True)
    # options given later win over the file; the round trip through to_dict is lossless
    s2 = FitSettings.from_dict({"n_refine": 1, "known_stiffness": 0.56}, base=s)
    assert (s2.n_refine, s2.share_stiffness) == (1, False)
    assert FitSettings.from_dict(s2.to_dict()) == s2
    assert s2.scale_reference().value == 0.56
    assert s2.grid_points(5) == 4**5 and FitSettings(share_gamma=True).grid_points(5) == 20
    with pytest.raises(ParameterError, match="unknown key.*gama_grid"):
        FitSettings.from_dict({"gama_grid": [0.1]})
    with pytest.raises(ParameterError, match="one scale reference"):
        FitSettings(known_stiffness=0.5, known_damping=0.1)
    with pytest.raises(ParameterError, match="q_source"):
        FitSettings(q_source="raw")
    f.write_text("[fit\n", encoding="utf-8")
    with pytest.raises(Exception, match="not valid TOML"):
        FitSettings.load(f)


# ============================================================================ experiments
def test_measured_and_smoothed_q_against_the_truth(steps):
    """Measured q: the truth plus independent frame noise; smoothed q: less noise, correlated errors."""
    recs = [r for r, _ in steps]
    data = load_experiments(recs, MAN)
    assert len(data) == 2 and data.lengths_m == (0.063, 0.063)
    raw_err, smooth_err, dropped, missing = [], [], 0, 0
    for (rec, sim), e, mq in zip(steps, data.experiments, data.measured_q):
        t_abs = (int(e.source["t0_ns"]) + np.round(e.t * 1e9).astype(np.int64)) * 1e-9
        q_true = np.stack([np.interp(t_abs, sim.t, sim.q[:, i]) for i in range(2)], axis=1)
        have = np.all(np.isfinite(mq), axis=1)
        raw_err.append((mq - q_true)[have])
        smooth_err.append(e.q - q_true)
        # a sample lacks a measurement exactly where one of the frames was dropped
        grid_ns = int(e.source["t0_ns"]) + np.round(e.t * 1e9).astype(np.int64)
        present = np.ones(grid_ns.size, bool)
        for name in ("/tf/base", "/tf/end1", "/tf/end2"):
            present &= np.isin(grid_ns, rec[name].t_ns)
        np.testing.assert_array_equal(have, present)
        dropped += int((~present).sum())
        missing += int((~have).sum())
    raw = np.concatenate(raw_err)
    smooth = np.concatenate(smooth_err)
    sigma = math.sqrt(2.0) * math.radians(ROT_NOISE_DEG)  # two frames' in-plane rotation noise per q
    # 1200 samples per segment: the sample std is within ~4 % of sigma (2 sd); the mean is zero
    np.testing.assert_allclose(raw.std(axis=0), sigma, rtol=0.10)
    assert np.all(np.abs(raw.mean(axis=0)) < 4 * sigma / math.sqrt(raw.shape[0]))
    assert 0 < missing == dropped < 0.05 * sum(e.n_samples for e in data.experiments)  # 1 % per body, 3 bodies

    def lag1(x):
        x = x - x.mean(axis=0)
        return np.sum(x[1:] * x[:-1], axis=0) / np.sum(x * x, axis=0)

    # frame noise is independent from frame to frame; the smoother's error is not (that is why
    # the fit uses the measured q for its intervals)
    assert np.all(np.abs(lag1(raw)) < 0.1)  # white: |r1| ~ 1/sqrt(1200) = 0.03
    assert np.all(lag1(smooth) > 0.5)
    assert np.all(smooth.std(axis=0) < 0.6 * sigma)


def test_commands_keep_their_own_clock(steps):
    data = load_experiments([steps[0][0]], MAN)
    e, (t_u, u) = data.experiments[0], data.commands[0]
    rec = steps[0][0]
    cmd = rec["/commands"]
    t_rec = (cmd.t_ns - int(e.source["t0_ns"])) * 1e-9
    # exactly the logged samples from the one held at the first experiment sample to the last
    k0 = int(np.searchsorted(t_rec, 1e-12, side="right")) - 1
    k1 = int(np.searchsorted(t_rec, e.t[-1] + 1e-12, side="right"))
    np.testing.assert_allclose(t_u[1:], t_rec[k0 + 1:k1], atol=1e-12)
    np.testing.assert_array_equal(u, cmd.values[k0:k1])
    assert t_u[0] <= 0.0


def rotated(rec: Recording, angle: float) -> Recording:
    """The same recording seen from a world turned by ``angle`` about z (poses and the load)."""
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_euler("z", angle)
    chans = {}
    for name, ch in rec.channels.items():
        v = np.array(ch.values)
        if ch.kind == "pose":
            v[:, :3] = rot.apply(v[:, :3])
            v[:, 3:7] = (rot * Rotation.from_quat(v[:, 3:7])).as_quat()
        elif name == "/load/tip":
            v[:, :3] = rot.apply(v[:, :3])
        chans[name] = Channel(ch.t_ns, v, unit=ch.unit, source=ch.source, fields=ch.fields, kind=ch.kind)
    return Recording(chans, rec.gaps, rec.metadata)


def load_recording(duration=2.0, seed=3):
    f = np.array([0.0, 0.2])
    t_u = np.arange(int(duration * 66.7) + 1) / 66.7
    u = np.zeros((t_u.size, 2))
    q0 = rest_state(TRUTH, u[0], f, (1, 0.063))
    t_l = np.arange(int(duration * 100) + 1) / 100.0
    load = Channel(np.round(t_l * 1e9).astype(np.int64), np.tile([f[0], f[1], 0.0], (t_l.size, 1)), unit="N",
                   source="/load/tip", fields=("fx", "fy", "fz"))
    pulse = PointForcePulse(segment=1, s=0.063, t_start=0.0, t_end=math.inf, force=tuple(f))
    return simulated(t_u, u, duration, seed, q0=q0, external=(pulse,), extra={"/load/tip": load})[0]


def test_known_load_arrives_in_the_base_frame():
    rec = rotated(load_recording(), math.radians(35.0))
    data = load_experiments([rec], MAN_LOAD)
    e = data.experiments[0]
    assert data.n_known_load == 1 and e.f_ext_point == (1, 0.063)
    # the world force was turned with the arm: in the base frame it is (0, 0.2) N again, to the
    # base orientation's noise (0.3 deg per frame, averaged over 200 frames: ~0.02 deg -> 1e-4 N)
    np.testing.assert_allclose(e.f_ext, np.tile([0.0, 0.2], (e.n_samples, 1)), atol=1e-3)
    # a recording that already holds the canonical channels, without the manifest that places the load
    from sensing.io.manifest import apply_manifest

    canonical = apply_manifest(load_recording(), MAN_LOAD)
    with pytest.raises(DataError, match="does not say where the load acts"):
        load_experiments([canonical], lengths=[0.063, 0.063])


def test_known_load_in_a_y_up_world():
    """A y-up recording (Motive's default) gives the same base-frame load and q as the z-up one."""
    from dataclasses import replace

    from scipy.spatial.transform import Rotation

    from sensing.io.manifest import up_axis_rotation

    z_up = load_recording()
    c = up_axis_rotation("y")  # y-up coordinates -> z-up coordinates
    chans = {}
    for name, ch in z_up.channels.items():
        v = np.array(ch.values)
        if ch.kind == "pose":  # the convention of apply_manifest, inverted: p_y = C^T p_z, R_y = C^T R_z C
            v[:, :3] = v[:, :3] @ c
            v[:, 3:7] = Rotation.from_matrix(c.T @ Rotation.from_quat(v[:, 3:7]).as_matrix() @ c).as_quat()
        elif name == "/load/tip":
            v[:, :3] = v[:, :3] @ c  # the world force, written in the y-up world
        chans[name] = Channel(ch.t_ns, v, unit=ch.unit, source=ch.source, fields=ch.fields, kind=ch.kind)
    y_up = Recording(chans, z_up.gaps, z_up.metadata)
    ez = load_experiments([z_up], MAN_LOAD).experiments[0]
    ey = load_experiments([y_up], replace(MAN_LOAD, units=Units(position="m", up_axis="y"))).experiments[0]
    # the same numbers up to rounding (the conversion is exact in exact arithmetic)
    np.testing.assert_allclose(ey.f_ext, ez.f_ext, atol=1e-9)
    np.testing.assert_allclose(ey.f_ext_record[1], ez.f_ext_record[1], atol=1e-9)
    np.testing.assert_allclose(ey.q, ez.q, atol=1e-9)
    np.testing.assert_allclose(ez.f_ext, np.tile([0.0, 0.2], (ez.n_samples, 1)), atol=1e-3)


def test_known_load_keeps_its_own_clock():
    """A load cell at 1 kHz released between two frames: the experiment keeps its own release time."""
    f = np.array([0.0, 0.2])
    duration, t_release = 2.0, 1.0037  # [s] between the frames at 1.00 and 1.01 s
    t_u = np.arange(int(duration * 66.7) + 1) / 66.7
    u = np.zeros((t_u.size, 2))
    q0 = rest_state(TRUTH, u[0], f, (1, 0.063))
    t_l = np.arange(int(duration * 1000) + 1) / 1000.0
    pulse = PointForcePulse(segment=1, s=0.063, t_start=0.0, t_end=t_release, force=tuple(f))
    rng = np.random.default_rng(9)
    for noise in (0.0, 0.005):  # [N] an ideal cell, and one with 5 mN of white noise
        fl = np.tile([f[0], f[1], 0.0], (t_l.size, 1))
        fl[t_l >= t_release] = 0.0
        fl = fl + rng.normal(scale=noise, size=fl.shape)
        load = Channel(np.round(t_l * 1e9).astype(np.int64), fl, unit="N", source="/load/tip", fields=("fx", "fy", "fz"))
        rec = simulated(t_u, u, duration, 4, q0=q0, external=(pulse,), extra={"/load/tip": load})[0]
        e = load_experiments([rotated(rec, math.radians(-20.0))], MAN_LOAD).experiments[0]
        t_f, f_own = e.f_ext_record
        # held, then released: two pieces however noisy the cell, the release at the cell's first
        # sample after it (1.004 s), not at the next frame (1.01 s)
        assert t_f.size == 2 and t_f[0] <= e.t[0]
        assert t_f[1] == pytest.approx(1.004, abs=1e-9)
        # each piece the mean of ~1000 samples, turned back into the base frame: the noise / sqrt(1000)
        # and the base orientation's noise (~1e-3 N)
        np.testing.assert_allclose(f_own, [f, [0.0, 0.0]], atol=1.5e-3)


def test_piecewise_constant_merges_noise_and_keeps_steps():
    from sensing.pipeline.load import piecewise_constant

    rng = np.random.default_rng(2)
    t = np.arange(3000) / 1000.0
    clean = np.where(t[:, None] < 1.0, [0.0, 0.5], np.where(t[:, None] < 2.0, [0.1, -0.3], [0.0, 0.0]))
    noisy = clean + rng.normal(scale=0.01, size=clean.shape)  # [N] 2 % of the force
    t_p, f_p = piecewise_constant(t, noisy)
    np.testing.assert_allclose(t_p, [0.0, 1.0, 2.0])
    np.testing.assert_allclose(f_p, [[0.0, 0.5], [0.1, -0.3], [0.0, 0.0]], atol=3 * 0.01 / np.sqrt(1000) + 1e-4)
    # one outlier does not start a piece; a ramp becomes a staircase of about the tolerance
    spiky = clean.copy()
    spiky[500] += 1.0
    assert piecewise_constant(t, spiky)[0].size == 3
    ramp = np.column_stack([np.zeros(3000), np.linspace(0.0, 1.0, 3000)])
    t_r, f_r = piecewise_constant(t, ramp)
    assert 40 <= t_r.size <= 60 and np.max(np.abs(np.diff(f_r[:, 1]))) < 0.03  # tol: 1 % of 1 N


def test_manifest_beside_the_file_and_its_absence(tmp_path, steps):
    from sensing.io.mcap_io import write_mcap

    path = write_mcap(steps[0][0], tmp_path / "run.mcap")
    with pytest.raises(DataError, match="no manifest.*--manifest"):
        load_experiments([path])
    (tmp_path / "manifest.toml").write_text(MAN.to_toml(), encoding="utf-8")
    data = load_experiments([path])
    assert data.inputs == (path,) and data.experiments[0].name == "run"
    with pytest.raises(ParameterError, match="2 manifests for 1 recordings"):
        load_experiments([path], [MAN, MAN])


def test_arm_guess_needs_masses_and_matching_geometry(steps):
    data = load_experiments([steps[0][0]], MAN)
    with pytest.raises(ParameterError, match="mass"):
        arm_guess(data)
    g = arm_guess(data, masses_kg=[0.03, 0.04], gravity=(0.0, -9.81))
    np.testing.assert_array_equal(g.masses, [0.03, 0.04])
    assert g.gravity == (0.0, -9.81) and g.actuation.command_unit == "tick"
    with pytest.raises(ParameterError, match="lengths"):
        arm_guess(data, params=TRUTH.replace(lengths=0.07))


# ============================================================================ fit and outputs
def test_fit_outputs_are_complete_atomic_and_not_clobbered(tmp_path, quick_fit, monkeypatch, steps):
    from sensing.io.mcap_io import write_mcap

    data, settings, fit = quick_fit
    # the set must name files for provenance: the same recordings written to disk
    paths = [write_mcap(r, tmp_path / f"s{k}.mcap") for k, (r, _) in enumerate(steps)]
    data = load_experiments(paths, MAN)
    out = tmp_path / "fit"
    made = write_fit_outputs(out, fit, data)
    p, rest = read_params_toml(made.params)
    assert p == fit.params
    assert rest["provenance"]["input_sha256"] == [hashlib.sha256(x.read_bytes()).hexdigest() for x in paths]
    assert rest["settings"]["fit"]["gamma_grid"] == pytest.approx(list(settings.gamma_grid))
    doc = json.loads((made.report / "metrics.json").read_text(encoding="utf-8"),
                     parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    assert doc["params"]["arm"]["stiffness_Nm_per_rad"] == pytest.approx(fit.params.stiffness.tolist())
    assert len(doc["experiments"]) == 2
    for name in ("summary.md", "report.html", "measured_vs_predicted.png", "cost_landscape.png", "intervals.png"):
        assert (made.report / name).stat().st_size > 0
    assert [st["name"] for st in doc["step_metrics"]] == ["s0", "s1"]
    assert "## Step responses, measured / model" in (made.report / "summary.md").read_text(encoding="utf-8")
    assert (made.report / "measured_vs_predicted.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    before = (out / "params.toml").read_bytes()
    with pytest.raises(OutputExistsError, match="--force"):
        write_fit_outputs(out, fit, data)
    assert (out / "params.toml").read_bytes() == before
    # a failure while writing leaves the old folder and no temporary sibling behind
    import sysid.identify.plots

    def broken(*_a, **_k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(sysid.identify.plots, "save_figure", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        write_fit_outputs(out, fit, data, force=True)
    assert (out / "params.toml").read_bytes() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["fit", "s0.mcap", "s1.mcap"]


def test_step_metrics_of_the_fit_records_match_the_truth(quick_fit, steps):
    """002's step metrics in the fit report against the same metrics of the noise-free simulation."""
    from sensing.pipeline.outputs import step_response_metrics
    from sysid.identify.actuator import step_metrics_table

    data, _, fit = quick_fit
    got = step_response_metrics(fit.params, data, fit.fit_report.predictions)
    assert [g["name"] for g in got] == [e.name for e in data.experiments] and len(got) == 2
    t_u, u = step_commands(1.0, t_step=0.5, duration=3.0, rate_hz=66.7, m=2)
    t_step = float(t_u[np.argmax(u[:, 0] != 0)])  # the first 66.7 Hz command sample after 0.5 s
    for g, (_, sim), amp in zip(got, steps, (400.0, 900.0)):
        assert g["t_step_s"] == pytest.approx(t_step, abs=1e-6)  # the recording's clock: ns stamps
        truth = step_metrics_table(sim.t, sim.q, t_step, np.zeros(2), rest_state(TRUTH, np.full(2, amp)))
        for seg, tr in zip(g["segments"], truth):
            # the fitted model's step: its rise and settling times within 2 frames (20 ms) and 5
            # frames of the truth's (0.56-0.97 s and 1.0-1.7 s here; measured: within 6 and 20 ms)
            assert seg["model"]["rise_time_s"] == pytest.approx(tr.rise_time, abs=0.02)
            assert seg["model"]["settling_time_s"] == pytest.approx(tr.settling_time, abs=0.05)
            # from the smoothed measured q the rise time carries the noise of the final value (its
            # last 5 %, ~2 mrad): a 90 % crossing on the slow tail moves by up to ~60 ms (measured)
            assert seg["measured"]["rise_time_s"] == pytest.approx(tr.rise_time, abs=0.1)
            # the measured steady state against the fitted model's equilibrium: the fit's scale
            # error plus the noise of the final 5 % (measured 0.7-1.7 %)
            assert seg["measured"]["steady_state_error_percent"] < 3.0


def test_fit_is_the_identifier_on_the_measured_q(quick_fit):
    """fit_arm adds reading and bookkeeping, no numerics: the same fit as ArmIdentifier by hand."""
    from sysid.identify.arm import ArmIdentifier

    data, settings, _ = quick_fit
    fit = fit_arm(data, arm_guess(data, masses_kg=0.034), FitSettings.from_dict({"swap_check": False}, base=settings))
    exps = data.with_measured_q()
    assert sum(e.source["n_smoothed_q"] for e in exps) > 0  # dropped frames take the smoothed value
    for e, mq in zip(exps, data.measured_q):
        have = np.all(np.isfinite(mq), axis=1)
        np.testing.assert_array_equal(e.q[have], mq[have])
    est = ArmIdentifier(arm_guess(data, masses_kg=0.034), gamma_grid=np.linspace(0.05, 0.3, 6), n_refine=1,
                        max_nfev=30, random_state=0).fit(list(exps), commands=list(data.commands))
    np.testing.assert_array_equal(fit.params.stiffness, est.params_.stiffness)
    np.testing.assert_array_equal(fit.params.actuation.gamma, est.params_.actuation.gamma)
    assert fit.fit_report.fit_percent.shape == (2,)


def test_swap_check_keeps_the_better_of_the_two_valleys(quick_fit):
    """The restart from d/k and gamma exchanged is kept only when its output error is lower."""
    _, _, fit = quick_fit
    chk = fit.result.diagnostics["swap_check"]
    grid, swapped = chk["output_rms_rad_grid_start"], chk["output_rms_rad_swapped_start"]
    assert chk["kept"] == ("swapped" if swapped < grid else "grid")
    assert fit.result.metrics["output_rms_rad"] == pytest.approx(min(grid, swapped), rel=1e-12)
    # the start of the check is each segment's d/k of the grid start's result
    assert len(chk["start_gamma_s"]) == 2 and all(g > 0 for g in chk["start_gamma_s"])


def test_validation_of_the_truth_is_bounded_by_the_noise(tmp_path):
    """The true arm's fit against the raw measurement is exactly 100 (1 - rms(noise) / std(q))."""
    t_u, u = random_steps(6.0, 66.7, 0.75, -900.0, 900.0, 2, seed=4)
    u = np.round(u)
    rec, sim = simulated(t_u, u, 6.0, 21, q0=rest_state(TRUTH, u[0]))
    data = load_experiments([rec], MAN)
    rep = validate_arm(TRUTH, data)
    e, mq = data.experiments[0], data.measured_q[0]
    t_abs = (int(e.source["t0_ns"]) + np.round(e.t * 1e9).astype(np.int64)) * 1e-9
    q_true = np.stack([np.interp(t_abs, sim.t, sim.q[:, i]) for i in range(2)], axis=1)
    ok = np.all(np.isfinite(mq), axis=1)
    noise = mq[ok] - q_true[ok]
    floor = 100.0 * (1.0 - np.sqrt(np.mean(noise**2, axis=0)) / mq[ok].std(axis=0))
    # the simulation from rest reproduces the recorded truth to ~1e-5 rad: 0.05 points
    np.testing.assert_allclose(measured_fit_percent(rep, data), floor, atol=0.05)
    assert np.all(rep.fit_percent > floor)  # the smoothed q has less noise than the frames
    made = write_validation_outputs(tmp_path / "val", rep, data)
    doc = json.loads((made.folder / "validation.json").read_text(encoding="utf-8"))
    assert doc["fit_percent"] == pytest.approx(rep.fit_percent.tolist())
    with pytest.raises(OutputExistsError):
        write_validation_outputs(tmp_path / "val", rep, data)


def test_experiment_set_concatenates_and_checks(steps):
    a = load_experiments([steps[0][0]], MAN)
    b = load_experiments([steps[1][0]], MAN)
    ab = a + b
    assert len(ab) == 2 and ab.experiments[1] is b.experiments[0]
    with pytest.raises(DataError, match="no experiments"):
        ExperimentSet((), (), ())
