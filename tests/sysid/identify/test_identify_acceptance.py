"""Identification acceptance on recordings written by the simulator, read back the way a user reads theirs.

Every recording is simulated (:mod:`sysid.simulate.integrator`), turned into what a lab writes
(:func:`sensing.mocap.synthetic.mocap_recording`: TF frames at 100 Hz with 0.3 mm / 0.3 deg noise and 1 %
dropped frames, commands at 66.7 Hz), written as ROS 2 MCAP (:func:`sensing.io.mcap_io.write_mcap`)
beside a manifest, and read back through :func:`sensing.pipeline.load.load_experiments`
(``read_recording`` + manifest -> mocap -> RTS estimate -> Experiment).  The truth is the arm that
was simulated.  The protocol is 001 §IV-B's: steps of 300, 600 and 900 ticks on all actuators, 4 s
each, plus a 12 s random-step record held out for validation (never fitted).

Random truths (per-segment stiffness, the rest +-50 % around 001's values) and the coverage of the
intervals are at the end.  There the known load is two hold-and-release records (+-0.5 N at the tip,
10 s each, then released): per-segment stiffness needs that much scale information, as the
docstring there measures.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from sensing.io.manifest import ArmGeometry, CommandRole, FrameRole, LoadRole, Manifest, Units
from sensing.pipeline import FitSettings, arm_guess, fit_arm, load_experiments, validate_arm
from sysid.errors import NotIdentifiableError
from sysid.identify.output_error import rest_state
from sysid.model.params import Actuation, arm_001, arm_002
from sysid.simulate.contact import PointForcePulse
from sysid.simulate.integrator import random_steps, simulate, step_commands

STEPS = (300.0, 600.0, 900.0)  # [tick] 001 §IV-B
MASS_001 = 0.034  # [kg] 001's measured segment mass: known to the fit, not identified
LOAD_N = (0.0, 0.2)  # [N] known tip force of the static record (base frame)
TIP = (4, 0.063)  # (0-based segment, arc length [m]) of 001's tip


def manifest_for(n: int, m: int, unit: str, lengths: float, load: bool = False) -> Manifest:
    """The manifest a user writes for these recordings: /commands fields, /tf/base, /tf/end<j>."""
    return Manifest(
        commands=tuple(CommandRole(index=j, channel="/commands", field=j, unit=unit) for j in range(m)),
        frames=tuple(FrameRole(index=j, channel="/tf/base" if j == 0 else f"/tf/end{j}") for j in range(n + 1)),
        loads=(LoadRole(name="tip", channel="/load/tip", fields=("fx", "fy", "fz"), segment=n,
                        arc_length_m=lengths),) if load else (),
        units=Units(position="m", up_axis="z"),
        arm=ArmGeometry(n_segments=n, lengths_m=(lengths,) * n),
    )


def record(truth, t_u, u, duration, seed, *, q0=None, external=(), extra=None):
    """A simulated run as a lab recording (frames and commands as the logger saw them)."""
    from sensing.mocap.synthetic import mocap_recording

    sim = simulate(truth, t_u, u, duration, output_rate_hz=1000.0, q0=q0, external=external, rtol=1e-8,
                   atol=1e-10)
    rec = mocap_recording(sim.t, sim.frames(), t_u, u, mocap_rate_hz=100.0, command_rate_hz=None,
                          pos_noise_m=3e-4, rot_noise_deg=0.3, drop_fraction=0.01, seed=seed,
                          extra_channels=extra, command_unit=truth.actuation.command_unit)
    return rec


def write_set(folder: Path, recs: dict, manifest: Manifest) -> list[Path]:
    """Write recordings as MCAP with their manifest.toml beside them (a dataset folder)."""
    from sensing.io.mcap_io import write_mcap

    folder.mkdir(parents=True, exist_ok=True)
    (folder / "manifest.toml").write_text(manifest.to_toml(), encoding="utf-8")
    return [write_mcap(rec, folder / f"{name}.mcap") for name, rec in recs.items()]


def step_records(truth, seed0):
    out = {}
    for k, amp in enumerate(STEPS):
        t_u, u = step_commands(amp, t_step=0.5, duration=4.0, rate_hz=66.7, m=truth.n_actuators)
        out[f"step_{amp:.0f}"] = record(truth, t_u, u, 4.0, seed0 + k)
    return out


def known_load_record(truth, seed, duration=3.0):
    """At rest with zero commands under a known constant tip force (a calibrated weight)."""
    from sensing.io.recording import Channel

    t_u = np.arange(int(math.floor(duration * 66.7 + 1e-9)) + 1) / 66.7
    u = np.zeros((t_u.size, truth.n_actuators))
    f = np.asarray(LOAD_N)
    q0 = rest_state(truth, u[0], f, TIP)
    pulse = PointForcePulse(segment=TIP[0], s=TIP[1], t_start=0.0, t_end=math.inf, force=tuple(f))
    t_load = np.arange(int(round(duration * 100.0)) + 1) / 100.0
    load = Channel(np.round(t_load * 1e9).astype(np.int64), np.tile([f[0], f[1], 0.0], (t_load.size, 1)),
                   unit="N", source="/load/tip", fields=("fx", "fy", "fz"))
    return record(truth, t_u, u, duration, seed, q0=q0, external=(pulse,), extra={"/load/tip": load})


def hold_and_release_record(truth, seed, force_y, hold=10.0, decay=4.0):
    """A known tip force held, then released: a weight on a string over a pulley, cut at ``hold`` [s].

    Zero commands throughout; the arm starts at rest under the load.  The string's load cell logs
    at 1 kHz on the recording's clock; the release falls between two mocap frames (3.7 ms after one).
    """
    from sensing.io.recording import Channel

    duration = hold + decay
    t_release = hold + 0.0037
    t_u = np.arange(int(math.floor(duration * 66.7 + 1e-9)) + 1) / 66.7
    u = np.zeros((t_u.size, truth.n_actuators))
    f = np.array([0.0, force_y])
    q0 = rest_state(truth, u[0], f, TIP)
    pulse = PointForcePulse(segment=TIP[0], s=TIP[1], t_start=0.0, t_end=t_release, force=tuple(f))
    t_cell = np.arange(int(round(duration * 1000.0)) + 1) / 1000.0
    f_cell = np.where((t_cell < t_release)[:, None], [f[0], f[1], 0.0], 0.0)
    load = Channel(np.round(t_cell * 1e9).astype(np.int64), f_cell, unit="N", source="/load/tip",
                   fields=("fx", "fy", "fz"))
    return record(truth, t_u, u, duration, seed, q0=q0, external=(pulse,), extra={"/load/tip": load})


def validation_record(truth, seed):
    """12 s of random steps (new independent levels on every actuator every 0.75 s, +-900 ticks)."""
    t_u, u = random_steps(12.0, 66.7, 0.75, -900.0, 900.0, truth.n_actuators, seed=seed)
    u = np.round(u)
    return record(truth, t_u, u, 12.0, seed + 1, q0=rest_state(truth, u[0]))


def ratios(p):
    return p.stiffness / p.damping, p.actuation.gain / p.stiffness


# ============================================================================ 001's arm over MCAP
@pytest.fixture(scope="module")
def arm001_files(tmp_path_factory):
    truth = arm_001()
    root = tmp_path_factory.mktemp("arm001")
    man = manifest_for(5, 5, "tick", 0.063)
    steps = write_set(root / "steps", step_records(truth, 100), man)
    load = write_set(root / "load", {"known_load": known_load_record(truth, 200)}, manifest_for(5, 5, "tick", 0.063,
                                                                                                load=True))
    val = write_set(root / "validation", {"random_steps": validation_record(truth, 300)}, man)
    return truth, steps, load, val


@pytest.fixture(scope="module")
def fit001(arm001_files):
    truth, steps, _, _ = arm001_files
    data = load_experiments(steps)  # manifest.toml beside the files
    fit = fit_arm(data, arm_guess(data, masses_kg=MASS_001), FitSettings(n_refine=1))
    return truth, data, fit


@pytest.mark.slow
def test_001_mcap_ratios_and_time_constants(fit001):
    truth, data, fit = fit001
    # the user path delivered what the recordings hold: 3 records of 4 s at 100 Hz, commands kept
    # on their 66.7 Hz clock, ~1 % of the samples bridged over dropped frames
    assert len(data) == 3 and all(abs(e.duration - 4.0) < 0.02 for e in data.experiments)
    assert all(abs(np.median(np.diff(c[0])) - 1 / 66.7) < 1e-6 for c in data.commands)
    kd, ak = ratios(fit.params)
    kd_t, ak_t = ratios(truth)
    # the tolerances: k/d and alpha_i/k within 3 %, gamma_i within 10 %.  What the data
    # allow: k/d ~ +-2.5 % (95 %, pooled over 5 segments at ~7 mrad of q noise), alpha/k ~ +-0.2 %
    np.testing.assert_allclose(kd, kd_t, rtol=0.03)
    np.testing.assert_allclose(ak, ak_t, rtol=0.03)
    np.testing.assert_allclose(fit.params.actuation.gamma, truth.actuation.gamma, rtol=0.10)
    # without a load the absolute scale rests on the small inertia: the fit must say so
    assert fit.result.scale_weakly_identified
    assert any("scale" in w for w in fit.warnings)


@pytest.mark.slow
def test_001_mcap_validation_on_the_held_out_run(fit001, arm001_files):
    _, _, fit = fit001
    _, _, _, val = arm001_files
    held_out = load_experiments(val)
    rep = validate_arm(fit.params, held_out)
    # the criterion: fit >= 95 % on every segment (against the smoothed mocap q, whose
    # remaining noise, ~2 mrad on std(q) ~0.1 rad, leaves room for the model error only)
    assert np.all(rep.fit_percent >= 95.0)


@pytest.mark.slow
def test_001_mcap_known_load_fixes_stiffness_and_damping(arm001_files):
    truth, steps, load, _ = arm001_files
    data = load_experiments(steps) + load_experiments(load)
    assert data.n_known_load == 1
    e = data.experiments[-1]
    # the manifest's [load.tip] arrived as the force in the base frame, at the tip
    assert e.f_ext_point == TIP
    np.testing.assert_allclose(np.median(e.f_ext, axis=0), LOAD_N, atol=2e-3)  # base orientation noise ~0.02 deg
    fit = fit_arm(data, arm_guess(data, masses_kg=MASS_001), FitSettings(n_refine=1))
    # 300 static samples of a 0.2 N tip load fix k to ~0.6 % (95 %); d follows through k/d
    np.testing.assert_allclose(fit.params.stiffness, truth.stiffness, rtol=0.05)
    np.testing.assert_allclose(fit.params.damping, truth.damping, rtol=0.05)
    kd, ak = ratios(fit.params)
    np.testing.assert_allclose(kd, ratios(truth)[0], rtol=0.03)
    np.testing.assert_allclose(ak, ratios(truth)[1], rtol=0.03)
    assert not fit.result.scale_weakly_identified


def test_zero_commands_are_not_identifiable(tmp_path):
    """A recording in which nothing is commanded cannot identify anything: one clear line."""
    truth = arm_001()
    t_u = np.arange(int(2.0 * 66.7) + 1) / 66.7
    rec = record(truth, t_u, np.zeros((t_u.size, 5)), 2.0, 7)
    files = write_set(tmp_path / "idle", {"idle": rec}, manifest_for(5, 5, "tick", 0.063))
    data = load_experiments(files)
    with pytest.raises(NotIdentifiableError, match=r"^no excitation: every command is constant.*record step"):
        fit_arm(data, arm_guess(data, masses_kg=MASS_001))


# ============================================================================ 002's tendon arm
@pytest.mark.slow
def test_002_tendon_arm_young_modulus_and_damping_constant(tmp_path):
    """002's ring-section arm hanging under gravity, steps of the tip tendon pair (density assumed).

    Only the tendon pair ending at the tip is driven (the other two are slack and left out of the
    model), so the fit identifies k = E I / l, d = E_mu I / l (shared: one material), the tendon
    gain (1: commands are forces) and its time constant.  Gravity with the masses of 1070 kg/m^3
    (assumed, 002 gives no density) fixes the absolute scale.
    """
    base = arm_002(density_kg_m3=1070.0)
    truth = base.replace(actuation=Actuation(kind="tendon", gain=[1.0], gamma=[0.0], command_unit="N",
                                             tendon_offset=[0.025], tendon_end_segment=(6,)))
    q0 = rest_state(truth, np.zeros(1))  # the sagging cantilever
    recs = {}
    for k, amp in enumerate((60.0, 120.0, -90.0)):  # [N] tip tendon steps: 0.04-0.08 rad per segment
        t_u, u = step_commands(amp, t_step=0.5, duration=3.0, rate_hz=66.7, m=1)
        recs[f"tip_step_{k}"] = record(truth, t_u, u, 3.0, 500 + k, q0=q0)
    files = write_set(tmp_path / "arm002", recs, manifest_for(6, 1, "N", 0.5 / 6))
    data = load_experiments(files)
    guess = arm_guess(data, params=truth.replace(stiffness=1.0, damping=1.0))  # geometry, masses, routing
    fit = fit_arm(data, guess, FitSettings(gamma_grid=(0.0, 0.01, 0.02, 0.05, 0.1), n_refine=2))
    inertia = math.pi / 4.0 * (0.05**4 - 0.025**4)  # I = pi/4 (R^4 - r^4) [m^4]
    seg = 0.5 / 6
    e_mod = fit.params.stiffness * seg / inertia
    e_mu = fit.params.damping * seg / inertia
    # the tolerance, 5 %; the 95 % intervals are ~ +-0.3 % (E) and ~ +-4 % (E_mu)
    np.testing.assert_allclose(e_mod, 7.32e5, rtol=0.05)
    np.testing.assert_allclose(e_mu, 36.6e3, rtol=0.05)
    assert not fit.result.scale_weakly_identified


# ============================================================================ random truths
def random_truth(seed: int):
    """Per-segment stiffness; damping (shared, as 001's), gains and time constants per actuator,
    each uniform within +-50 % of 001's values."""
    rng = np.random.default_rng(seed)
    base = arm_001()

    def draw(x, n):
        return np.asarray(x, dtype=np.float64) * rng.uniform(0.5, 1.5, n)

    return base.replace(stiffness=draw(0.56, 5), damping=float(draw(0.1066, 1)[0]),
                        actuation_gain=draw(base.actuation.gain, 5), actuation_gamma=draw(base.actuation.gamma, 5))


PER_SEGMENT = FitSettings(share_stiffness=False, share_damping=True, n_refine=1, swap_check=True)


LOAD_RANDOM_N = 0.5  # [N] tip force of the hold-and-release records (a 51 g weight over a pulley)


def random_trial(seed: int, root: Path | None):
    """Fit one random truth: the issue's three steps plus two known-load records.

    The known-load records hold +-0.5 N at the tip for 10 s each and then release it (4 s of free
    decay).  ``root`` given: the records go through MCAP files; else the same recordings stay in
    memory.
    """
    truth = random_truth(seed)
    man = manifest_for(5, 5, "tick", 0.063)
    recs = step_records(truth, 10 * seed)
    load = {"load_pos": hold_and_release_record(truth, 10 * seed + 5, LOAD_RANDOM_N),
            "load_neg": hold_and_release_record(truth, 10 * seed + 6, -LOAD_RANDOM_N)}
    val = {"random_steps": validation_record(truth, 10 * seed + 8)}
    man_load = manifest_for(5, 5, "tick", 0.063, load=True)
    if root is not None:
        data = load_experiments(write_set(root / "steps", recs, man)) + load_experiments(
            write_set(root / "load", load, man_load))
        held_out = load_experiments(write_set(root / "validation", val, man))
    else:
        data = load_experiments(list(recs.values()), man, names=list(recs)) + load_experiments(
            list(load.values()), man_load, names=list(load))
        held_out = load_experiments(list(val.values()), man, names=["random_steps"])
    fit = fit_arm(data, arm_guess(data, masses_kg=MASS_001), PER_SEGMENT)
    return truth, fit, validate_arm(fit.params, held_out)


@pytest.fixture(scope="module")
def random_fits(tmp_path_factory):
    """Seeded random truths: two through MCAP, one more in memory (the same recordings).

    Three trials keep the suite within its time budget (each is about a minute on 2 cores); the
    README gives the figures of the 22-trial study of this protocol.
    """
    out = []
    for k, seed in enumerate((21, 22, 23)):
        root = tmp_path_factory.mktemp(f"random{seed}") if k < 2 else None
        out.append((seed, root is not None, *random_trial(seed, root)))
    return out


@pytest.mark.slow
def test_random_per_segment_truths_mcap(random_fits):
    """The issue's protocol on random arms with per-segment stiffness, at the issue's tolerances.

    k_i/d and alpha_i/k_i within 3 %, gamma_i within 10 %, k_i and d within 5 %, validation fit
    >= 95 % per segment, in every trial (two through MCAP, one in memory).

    The known-load records are what make k_i/d reachable.  With per-segment stiffness each k_i
    needs its own scale; a tip load bends the tip segment least (0.02 rad at 0.5 N against 7 mrad
    of q noise per frame), and in the steps each segment's d/k trades off against its actuator's
    gamma.  A single 3-s static hold of 0.2 N left k_i/d at 3.1-6.8 % in 4 of 13 trials (95 %
    half-widths up to 6 %).  Holding +-0.5 N for 10 s each pins the tip segment's k (half-width
    ~1.5 %), and the release that ends each hold shows the free decay, d/k without any actuator
    in the way (d's half-width halves).  Measured over 17 other seeded trials of this protocol:
    k_i/d within 1.8 %, k_i within 1.4 %, d within 1.3 %, alpha_i/k_i within 0.41 %, gamma_i
    within 3.4 %, validation fit >= 95.6 %; over seeds 21-25: 2.05 %, 1.7 %, 0.36 %, 0.6 %, 4.1 %,
    >= 97.0 %.
    """
    assert sum(via for _, via, *_ in random_fits) == 2
    for seed, _, truth, fit, rep in random_fits:
        p = fit.params
        kd, ak = ratios(p)
        kd_t, ak_t = ratios(truth)
        # the tolerances; the 95 % half-widths the fits report are <= ~2 % (k_i/d, tip),
        # <= 0.8 % (alpha_i/k_i), <= ~4 % (gamma_i)
        np.testing.assert_allclose(kd, kd_t, rtol=0.03, err_msg=f"seed {seed}")
        np.testing.assert_allclose(ak, ak_t, rtol=0.03, err_msg=f"seed {seed}")
        np.testing.assert_allclose(p.actuation.gamma, truth.actuation.gamma, rtol=0.10, err_msg=f"seed {seed}")
        np.testing.assert_allclose(p.stiffness, truth.stiffness, rtol=0.05, err_msg=f"seed {seed}")
        np.testing.assert_allclose(p.damping, truth.damping, rtol=0.05, err_msg=f"seed {seed}")
        assert np.all(rep.fit_percent >= 95.0), f"seed {seed}"
        assert not fit.result.scale_weakly_identified


@pytest.mark.slow
def test_random_truth_intervals_cover(random_fits):
    """The 95 % intervals contain the truth >= 90 % of the time, pooled over the seeded trials.

    Three trials x 26 intervals (k_i, d, alpha_i, gamma_i, k_i/d, alpha_i/k_i); pooled over the
    22-trial study the coverage was 96.9 %.  They hold because
    the fit uses the configuration measured at each frame (independent errors); fitted to the
    smoothed estimate the same intervals were ~5 times narrower and covered about half the time.
    """
    hits: dict[str, list[bool]] = {}
    for _, _, truth, fit, _ in random_fits:
        res = fit.result
        true = {"stiffness_Nm_per_rad": truth.stiffness, "damping_Nms_per_rad": truth.damping,
                "gain_Nm_per_unit": truth.actuation.gain, "gamma_s": truth.actuation.gamma,
                "stiffness_over_damping_per_s": truth.stiffness / truth.damping,
                "gain_over_stiffness_rad_per_unit": truth.actuation.gain / truth.stiffness}
        for key, iv in list(res.intervals.items()) + list(res.ratio_intervals.items()):
            inside = iv.contains(true[key])
            hits.setdefault(key, []).extend(inside[:1].tolist() if key == "damping_Nms_per_rad" else inside.tolist())
    pooled = np.mean([h for v in hits.values() for h in v])
    # 78 intervals at a true 95 %: below 90 % with probability ~3e-2 if independent (the seeds are
    # fixed, so the outcome is the same on every run); the
    # intervals of one trial are correlated, which widens that, hence no per-family bound
    assert pooled >= 0.90, {k: float(np.mean(v)) for k, v in hits.items()}


# ============================================================================ recorded actuator outputs
PRESSURE_KPA_PER_TICK = 0.055  # [kPa/tick] chamber pressure per command tick (900 ticks: ~50 kPa)
PRESSURE_NOISE_KPA = 0.1  # [kPa] pressure transducer noise (0.2 % of the range)


def with_pressures(truth, rec, t_u, u, seed):
    """The recording plus each chamber's pressure at 100 Hz: ambient + k_p x_j(gamma_j), with noise."""
    from sensing.io.recording import Channel
    from sysid.identify.actuator import filter_commands

    t = np.arange(int(round(float(t_u[-1]) * 100.0)) + 1) / 100.0
    x = filter_commands(t, t_u, u, truth.actuation.gamma, truth.actuation.dead_time)
    y = 101.3 + PRESSURE_KPA_PER_TICK * x + np.random.default_rng(seed).normal(scale=PRESSURE_NOISE_KPA, size=x.shape)
    ch = Channel(np.round(t * 1e9).astype(np.int64), y, unit="kPa", source="/pressure",
                 fields=tuple(f"p{j}" for j in range(u.shape[1])))
    return rec.with_channels({"/pressure": ch})


@pytest.mark.slow
def test_recorded_pressures_give_gamma_and_sharp_per_segment_ratios(tmp_path):
    """Per-segment random arm, the three steps only, with each chamber's pressure recorded.

    Fitting each actuator from command to pressure first fixes gamma_j, so the steps no longer
    have to tell d/k from gamma: k_i/d comes out within the issue's 3 % with no known load at all
    (measured: within 0.85 %, 95 % half-widths 1.2-3.3 %); the absolute scale still rests on the
    inertia (k_i +1-2.3 %, half-width 5 %).
    """
    from dataclasses import replace

    from sensing.io.manifest import ActuatorOutputRole
    from sensing.pipeline.outputs import write_fit_outputs

    truth = random_truth(24)  # the trial whose tip segment was hardest with the known loads (2.05 %)
    recs = {}
    for k, amp in enumerate(STEPS):
        t_u, u = step_commands(amp, t_step=0.5, duration=4.0, rate_hz=66.7, m=5)
        recs[f"step_{amp:.0f}"] = with_pressures(truth, record(truth, t_u, u, 4.0, 240 + k), t_u, u, 250 + k)
    man = manifest_for(5, 5, "tick", 0.063)
    man = replace(man, actuator_outputs=tuple(ActuatorOutputRole(index=j, channel="/pressure", field=f"p{j}",
                                                                 unit="kPa") for j in range(5)))
    data = load_experiments(write_set(tmp_path / "steps", recs, man))
    assert data.actuators_with_outputs == [0, 1, 2, 3, 4]
    lines: list[str] = []
    fit = fit_arm(data, arm_guess(data, masses_kg=MASS_001), replace(PER_SEGMENT, swap_check=False),
                  progress=lines.append)
    act = fit.actuators
    # 0.1 kPa of noise on ~17-50 kPa steps, 3 x 400 samples: gamma to ~0.1 % (bound 2 %), the
    # pressure gain to ~0.1 % (bound 1 %), the ambient offset to ~0.01 kPa
    np.testing.assert_allclose(act.gamma, truth.actuation.gamma, rtol=0.02)
    np.testing.assert_allclose(act.gain, PRESSURE_KPA_PER_TICK, rtol=0.01)
    np.testing.assert_allclose(act.offset, 101.3, atol=0.05)
    np.testing.assert_array_equal(fit.params.actuation.gamma, act.gamma)  # held in the arm fit
    iv = fit.result.intervals["gamma_s"]  # with the actuator fit's own standard errors
    assert iv.method == "held (given std)" and np.all(iv.high > iv.low)
    assert np.all(iv.contains(truth.actuation.gamma))  # measured |error| / std: 0.2-1.2
    assert any("actuators from their recorded outputs" in ln for ln in lines)
    kd, ak = ratios(fit.params)
    kd_t, ak_t = ratios(truth)
    # the tolerances, now from the steps alone
    np.testing.assert_allclose(kd, kd_t, rtol=0.03)
    np.testing.assert_allclose(ak, ak_t, rtol=0.03)
    # no load: the absolute scale rests on the inertia alone, and the intervals say it is wider
    # than the ratios (measured with the sandwich intervals and step_300 held out: +-3.5 % against
    # k_i/d's median +-1.4 %; the classic intervals, fitted to all three steps, gave +-5.1 % against
    # 1.5 %: they miss that adjacent segments' q noise is anticorrelated, which the common scale
    # averages away)
    res = fit.result
    kd_iv = res.ratio_intervals["stiffness_over_damping_per_s"]
    assert res.diagnostics["scale_ci_relative_half_width"] > 2.0 * np.median(kd_iv.high / kd_iv.estimate - 1)
    # the report says where gamma came from
    out = write_fit_outputs(tmp_path / "fit", fit, data)
    assert "actuators.png" in out.files
    assert "from their recorded outputs" in (out.report / "summary.md").read_text()
    from sysid.identify.results import read_params_toml

    _, extra = read_params_toml(out.params)
    np.testing.assert_allclose(extra["settings"]["actuator_fit"]["gamma_s"], act.gamma, rtol=1e-12)
    # --actuator-outputs off: back to the joint fit (gamma refined with the arm)
    off = fit_arm(data, arm_guess(data, masses_kg=MASS_001), replace(PER_SEGMENT, actuator_outputs="off",
                                                                      swap_check=False, n_refine=1))
    assert off.actuators is None


def test_interval_check_skips_undetermined_parameters():
    """An interval spanning more than a factor 100 is flagged without simulating its far ends."""
    from sysid.identify import identifiability as ident

    rng = np.random.default_rng(6)
    a = rng.normal(size=(200, 2)) * [1.0, 1e-3]  # the second column barely matters: its sd is ~1000x
    y = a @ [1.0, 0.5] + rng.normal(scale=0.1, size=200)
    x = np.linalg.lstsq(a, y, rcond=None)[0]
    an = ident.output_error_analysis(x, a, a @ x - y, ["stiffness", "damping"], log_mask=[True, True])
    evaluated = []

    def fun(v):
        evaluated.append(np.array(v))
        return a @ v - y

    chk = ident.interval_check(fun, an)
    # damping's interval moves log(damping) by ~z * 0.1 * 1000 / 1: far beyond ln(100)
    assert chk["unreliable"] == ["damping"] and not chk["reliable"]
    assert math.isnan(chk["ratio_low"]["damping"])
    # only the estimate and the two ends of stiffness were evaluated (exact quadratic: ratio 1)
    assert len(evaluated) == 3
    assert chk["ratio_low"]["stiffness"] == pytest.approx(1.0, rel=1e-9)
