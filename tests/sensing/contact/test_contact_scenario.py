"""The simulated contact scenario: wall physics, truth, pulses as designed, lab-format round trips."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sensing.contact.scenario import (
    TRUTH_PREFIX,
    scenario_manifest,
    scenario_recording,
    simulate_scenario,
    wall_and_pulses,
    write_scenario,
)
from sysid.errors import OutputExistsError, ParameterError
from sysid.model.params import arm_001, arm_002
from sysid.model.planar import PlanarPCC
from sysid.simulate.contact import PointForcePulse, Wall

FREE_S, PERIOD_S = 5.0, 4.0


@pytest.fixture(scope="module")
def run():
    return simulate_scenario(wall_and_pulses(arm_001(), duration_s=FREE_S + 2 * PERIOD_S, seed=7))


def test_wall_forces_follow_the_contact_law(run):
    sc = run.scenario
    wall = next(e for e in sc.external if isinstance(e, Wall))
    k = [i for i, c in enumerate(run.contacts) if c[0] == "wall"][0]
    seg, s = run.contacts[k][1:]
    model = PlanarPCC(sc.params)
    p = run.points[:, k]
    v = np.einsum("nij,nj->ni", model.jacobian(run.sim.q, seg, s), run.sim.qd)
    nrm = np.array(wall.normal)
    tan = np.array([-nrm[1], nrm[0]])
    depth = -(p - wall.point) @ nrm
    fn = np.where(depth > 0, np.maximum(0.0, wall.stiffness * depth - wall.damping * (v @ nrm)), 0.0)
    ft = -wall.friction * fn * np.tanh((v @ tan) / wall.slip_velocity)
    expected = fn[:, None] * nrm + ft[:, None] * tan
    f = run.sim.contact_force[:, k]
    # the same law evaluated by numpy on the simulator's own states: round-off only
    np.testing.assert_allclose(f, expected, rtol=0, atol=1e-12 * max(1.0, np.abs(expected).max()))
    assert np.count_nonzero(fn > 0) > 200  # the arm does press on the wall
    assert np.all(f[fn > 0] @ nrm > 0)  # pushes, never pulls
    assert np.all(np.abs(f @ tan) <= wall.friction * (f @ nrm) + 1e-15)  # inside the friction cone


def test_true_external_torque_is_the_sum_of_the_contact_forces(run):
    model = PlanarPCC(run.scenario.params)
    tau = np.zeros_like(run.sim.tau_ext)
    for k, (_, seg, s) in enumerate(run.contacts):
        tau += model.external_torque(run.sim.q, run.sim.contact_force[:, k], seg, s)
    np.testing.assert_allclose(run.sim.tau_ext, tau, rtol=0, atol=1e-13)  # J^T f, two implementations


def test_pulses_are_side_pushes_at_the_planned_times(run):
    sc = run.scenario
    pulses = [e for e in sc.external if isinstance(e, PointForcePulse)]
    assert [p.segment for p in pulses] == [1, 2]  # segments 1 .. n-1 in turn
    f_scale = float(np.mean(0.25 * sc.params.stiffness)) / 0.315  # amplitude * alpha / total length
    model = PlanarPCC(sc.params)
    for i, p in enumerate(pulses):
        assert p.t_start == pytest.approx(FREE_S + i * PERIOD_S + 0.6 * PERIOD_S, abs=1e-12)
        assert p.t_end - p.t_start == pytest.approx(0.5, abs=1e-12)
        assert p.s == 0.063
        assert 0.5 * f_scale - 1e-12 <= math.hypot(*p.force) <= f_scale + 1e-12
        # direction: within pulse_angle_deg (5) of the direction the arm yields to most, on the
        # configuration in the middle of the pulse; the design used a run with a first guess of
        # the pulses, so allow 3 degrees for the pulse's own change of the bending
        k = int(round(0.5 * (p.t_start + p.t_end) * 1000))
        lead = np.linalg.svd(model.jacobian(run.sim.q[k], p.segment, p.s))[0][:, 0]
        cos = abs(np.dot(lead, p.force)) / math.hypot(*p.force)
        assert math.degrees(math.acos(min(1.0, cos))) <= 5.0 + 3.0


def test_true_contacts_alternate_and_spare_the_lead_in(run):
    kinds = [c.kind for c in run.truth]
    assert kinds == ["wall", "pulse", "wall", "pulse"]
    assert all(c.start_s >= FREE_S for c in run.truth)  # the calibration stretch is contact-free
    for c in run.truth:
        if c.kind == "wall":  # pressed during the push phase, released when the commands turn back
            period = math.floor((c.start_s - FREE_S) / PERIOD_S)
            t0 = FREE_S + period * PERIOD_S
            assert t0 + 0.25 * PERIOD_S < c.start_s < t0 + 0.5 * PERIOD_S
            assert c.end_s < t0 + 0.5 * PERIOD_S + 0.3
        else:
            assert c.segment in (1, 2) and c.end_s - c.start_s == pytest.approx(0.5 - 1e-3, abs=1e-9)
        assert c.peak_force_norm_N > 0.05


def test_recording_round_trips_through_mcap_and_csv(run, tmp_path):
    from sensing.io import read_recording

    rec = scenario_recording(run, seed=3)
    files = write_scenario(run, tmp_path / "scenario", recording=rec)
    assert {p.name for p in (tmp_path / "scenario").iterdir()} == {
        "scenario.mcap", "scenario.csv", "manifest.toml", "truth.json", "params_truth.toml"}
    for fmt in ("mcap", "csv"):
        back = read_recording(files[fmt])
        for name in (f"{TRUTH_PREFIX}/tau_ext", f"{TRUTH_PREFIX}/q", f"{TRUTH_PREFIX}/contact/0/force",
                     "/commands", "/tf/end3"):
            np.testing.assert_array_equal(back[name].t_ns, rec[name].t_ns)
            np.testing.assert_array_equal(back[name].values, rec[name].values)  # float64 written exactly
    truth_tau = read_recording(files["mcap"])[f"{TRUTH_PREFIX}/tau_ext"]
    step = int(round(1000 / 200))
    np.testing.assert_array_equal(truth_tau.values, run.sim.tau_ext[::step])
    # the logged commands are the issued ones, on their own clock
    cmd = rec["/commands"]
    np.testing.assert_array_equal(cmd.values, run.scenario.u)
    np.testing.assert_array_equal(cmd.t_ns, np.round(run.scenario.t_u * 1e9).astype(np.int64))
    # the manifest maps them to the canonical roles; frames sit on the simulated ones within the noise
    mapped = read_recording(files["mcap"], manifest=files["manifest"])
    assert mapped.names == [f"command/{j}" for j in range(5)] + [f"frame/{j}" for j in range(6)]
    end5 = mapped["frame/5"]
    tip = run.sim.point(4, 0.063)[np.round(end5.t_s * 1000).astype(int)]
    assert np.abs(end5.values[:, :2] - tip).max() < 6 * 3e-4  # 0.3 mm position noise, 6 sd
    truth = json.loads(files["truth"].read_text())
    assert len(truth["events"]) == len(run.truth) and truth["contacts"][-1]["kind"] == "wall"
    assert "[command.4]" in scenario_manifest(run.scenario.params)


def test_write_scenario_never_clobbers(run, tmp_path):
    rec = scenario_recording(run, seed=3)
    out = tmp_path / "s"
    write_scenario(run, out, recording=rec, formats=("csv",))
    with pytest.raises(OutputExistsError, match="--force"):
        write_scenario(run, out, recording=rec, formats=("csv",))
    write_scenario(run, out, recording=rec, formats=("mcap",), force=True)
    assert (out / "scenario.mcap").is_file() and not (out / "scenario.csv").exists()
    with pytest.raises(ParameterError, match="formats"):
        write_scenario(run, tmp_path / "t", recording=rec, formats=("bag",))


def test_scenario_settings_are_checked():
    with pytest.raises(ParameterError, match="amplitude"):
        wall_and_pulses(arm_002())  # tendon arm: the command amplitude must be given
    with pytest.raises(ParameterError, match="wall_fraction"):
        wall_and_pulses(arm_001(), wall_fraction=1.2)
    with pytest.raises(ParameterError, match="pulse_segments"):
        wall_and_pulses(arm_001(), pulse_segments=[7])
    with pytest.raises(ParameterError, match="period_s"):
        wall_and_pulses(arm_001(), duration_s=6.0, period_s=4.0, free_s=5.0)
