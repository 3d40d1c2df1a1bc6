"""``softarm frf`` end to end: a hanging, lightly damped arm recorded by noisy mocap, excited by a multisine."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest

from cli.main import main
from sensing.io.manifest import ArmGeometry, CommandRole, FrameRole, Manifest, Units
from sensing.io.mcap_io import write_mcap
from sensing.mocap.synthetic import mocap_recording
from sysid.identify.frf import linearised_frf, linearised_modes, multisine
from sysid.model.params import Actuation, ArmParams

PERIOD_S, LEAD_IN_S = 10.0, 5.0


@pytest.fixture(scope="module")
def hanging(tmp_path_factory) -> dict:
    """A two-segment arm hanging under gravity (zeta_1 = 0.07), both actuators excited at once by a
    zippered multisine (their own lines), recorded as MCAP mocap (0.3 mm, 0.3 deg noise, 1 % drops)."""
    from sysid.simulate.integrator import simulate

    folder = tmp_path_factory.mktemp("hanging")
    truth = ArmParams(n_segments=2, lengths=0.1, masses=0.05, stiffness=0.3, damping=0.002, gravity=(9.81, 0.0),
                      actuation=Actuation(kind="segment_torque", gain=[2e-4, 2e-4], gamma=[0.05, 0.08],
                                          command_unit="tick"), name="two-segment hanging arm")
    t_u, u = multisine(PERIOD_S, 100.0, 0.2, 10.0, n_inputs=2, rms=200.0, n_periods=3, lead_in_s=LEAD_IN_S, seed=21)
    u = np.round(u)
    sim = simulate(truth, t_u, u, output_rate_hz=500.0)
    rec = mocap_recording(sim.t, sim.frames(), t_u, u, mocap_rate_hz=100.0, command_rate_hz=None, seed=22,
                          command_unit="tick")
    write_mcap(rec, folder / "multisine.mcap")
    man = Manifest(commands=tuple(CommandRole(index=j, channel="/commands", field=j, unit="tick") for j in range(2)),
                   frames=tuple(FrameRole(index=j, channel="/tf/base" if j == 0 else f"/tf/end{j}") for j in range(3)),
                   units=Units(position="m", up_axis="z"), arm=ArmGeometry(n_segments=2, lengths_m=(0.1, 0.1)))
    (folder / "manifest.toml").write_text(man.to_toml(), encoding="utf-8")
    (folder / "truth.toml").write_text(truth.to_toml(), encoding="utf-8")
    return {"folder": folder, "truth": truth, "q_max": float(np.abs(sim.q).max())}


def test_frf_command_recovers_the_first_mode_and_overlays_the_model(hanging, tmp_path, capsys):
    folder, truth = hanging["folder"], hanging["truth"]
    assert hanging["q_max"] < 0.3  # small enough for the linearisation to hold
    out = tmp_path / "frf"
    args = ["frf", str(folder / "multisine.mcap"), "--window", "boxcar", "--block-s", str(PERIOD_S), "--skip-s",
            str(LEAD_IN_S), "--f-max", "12", "--params", str(folder / "truth.toml"), "--out", str(out)]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    for name in ("frf.json", "frf.csv", "modes.toml", "report/report.html", "report/bode_u0.svg",
                 "report/bode_u1.png"):
        assert (out / name).is_file(), name
    want = linearised_modes(truth, np.zeros(2))[0]  # truth: eigenvalues of the linearised true model
    modes = tomllib.loads((out / "modes.toml").read_text(encoding="utf-8"))
    got = modes["mode"]["1"]
    assert got["f_hz"] == pytest.approx(want["f_hz"], rel=0.01)  # the target: f1 within 1 %
    assert got["zeta"] == pytest.approx(want["zeta"], rel=0.10)  # and zeta1 within 10 %
    assert got["f_interval_hz"][0] < got["f_hz"] < got["f_interval_hz"][1]
    assert summary["modes"][0]["f_hz"] == pytest.approx(got["f_hz"], rel=1e-12)
    assert modes["model_mode"]["1"]["f_hz"] == pytest.approx(want["f_hz"], rel=1e-3)  # the commands' mean is ~0
    # the overlay is the linearised model's FRF (with the commands' 10 ms hold) at the estimate's lines
    doc = json.loads((out / "frf.json").read_text(encoding="utf-8"))
    f = np.asarray(doc["f_hz"])
    model = np.asarray(doc["model_H_re"]) + 1j * np.asarray(doc["model_H_im"])
    np.testing.assert_allclose(model, linearised_frf(truth, f, np.zeros(2), hold_s=0.01), rtol=1e-3, atol=1e-9)
    # ... and the estimate agrees with it: 3 % in the Frobenius norm over every estimated FRF value (mocap
    # noise, and the distortion of a response of up to 0.3 rad: 6 % allowed)
    h = np.asarray(doc["H_re"], dtype=float) + 1j * np.asarray(doc["H_im"], dtype=float)
    good = np.isfinite(h)
    assert good.sum() > 150  # 2 commands x 2 q x ~50 lines each
    assert np.linalg.norm((h - model)[good]) / np.linalg.norm(model[good]) < 0.06
    html = (out / "report" / "report.html").read_text(encoding="utf-8")
    assert "Bode plots" in html and "Modes" in html and "model zeta" in html


def test_frf_command_errors_are_one_line(hanging, tmp_path, capsys):
    folder = hanging["folder"]
    out = tmp_path / "frf"
    out.mkdir()
    rec = str(folder / "multisine.mcap")
    assert main(["frf", rec, "--out", str(out), "--no-figures"]) == 2  # exists, no --force
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "--force" in err[0]
    assert main(["frf", rec, "--window", "flat", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "hann or boxcar" in err[0]
    assert main(["frf", rec, "--bands", "2-3", "--out", str(tmp_path / "y")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "lo:hi" in err[0]
