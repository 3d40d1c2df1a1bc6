"""``softarm fit`` and ``softarm validate`` on recordings made by ``softarm simulate``, in tmp_path."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from cli.main import main
from sysid.identify.results import read_params_toml
from sysid.model.params import ArmParams, arm_001


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """The step records and the held-out record, written by softarm itself (MCAP + manifest)."""
    root = tmp_path_factory.mktemp("softarm")
    for name in ("arm001-steps", "arm001-validation"):
        assert main(["simulate", name, "--out", str(root / name)]) == 0
    return root


@pytest.mark.slow
def test_fit_then_validate(made, tmp_path, capsys):
    steps = sorted((made / "arm001-steps").glob("*.mcap"))
    out = tmp_path / "fit"
    # a 7-value grid keeps this to seconds (7^5 points); the refinement is continuous in gamma
    assert main(["fit", *map(str, steps), "--mass-kg", "0.034", "--gamma-grid", "0.04:0.4:7", "--n-refine", "1",
                 "--out", str(out)]) == 0
    cap = capsys.readouterr()
    summary = json.loads(cap.out)
    assert "fit:" in cap.err and "read step_300" in cap.err  # progress on stderr, JSON on stdout
    # the stages inside the fit: the grid, the refinement (and its end), the interval check
    for stage in ("fit: grid: 16,807 points", "fit: refine 1/1: output error", "fit: refine 1/1: output RMS",
                  "fit: intervals: checking"):
        assert stage in cap.err, stage
    params, rest = read_params_toml(out / "params.toml")
    assert ArmParams.load(out / "params.toml") == params  # an ordinary params file
    assert rest["provenance"]["input_sha256"] == [hashlib.sha256(p.read_bytes()).hexdigest() for p in steps]
    assert rest["settings"]["command"] == "softarm fit"
    assert "progress" not in (out / "params.toml").read_text(encoding="utf-8")  # no function reprs in the file
    truth = arm_001()
    # the tolerances on the scale-free ratios (the scale itself is weak without a load)
    assert params.stiffness[0] / params.damping[0] == pytest.approx(0.56 / 0.1066, rel=0.03)
    np.testing.assert_allclose(params.actuation.gain / params.stiffness, truth.actuation.gain / 0.56, rtol=0.03)
    assert summary["scale_weakly_identified"] is True and summary["warnings"]
    for f in ("metrics.json", "summary.md", "report.html", "measured_vs_predicted.png", "intervals.png"):
        assert (out / "report" / f).is_file()

    val = made / "arm001-validation" / "random_steps.mcap"
    assert main(["validate", str(out / "params.toml"), str(val)]) == 0
    cap = capsys.readouterr()
    res = json.loads(cap.out)
    assert Path(res["folder"]) == out / "validation"
    assert min(res["fit_percent"]) >= 95.0  # the validation criterion
    doc = json.loads((out / "validation" / "validation.json").read_text(encoding="utf-8"))
    assert doc["params_file"]["sha256"] == hashlib.sha256((out / "params.toml").read_bytes()).hexdigest()

    # outputs are never clobbered without --force; the refusal is one line, exit code 2
    before = (out / "params.toml").read_bytes()
    assert main(["validate", str(out / "params.toml"), str(val)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "--force" in err and len(err.splitlines()) == 1
    assert main(["fit", str(steps[0]), "--mass-kg", "0.034", "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err
    assert (out / "params.toml").read_bytes() == before
    assert main(["validate", str(out / "params.toml"), str(val), "--force", "--no-figures"]) == 0
    capsys.readouterr()
    assert not (out / "validation" / "residuals.png").exists()  # replaced by the new folder


def test_unexcited_recording_is_refused_in_one_line(tmp_path, capsys):
    from sensing.io.mcap_io import write_mcap
    from sensing.mocap.synthetic import mocap_recording
    from sysid.simulate.integrator import simulate

    truth = arm_001()
    t_u = np.arange(int(2.0 * 66.7) + 1) / 66.7
    u = np.zeros((t_u.size, 5))
    sim = simulate(truth, t_u, u, 2.0, output_rate_hz=1000.0)
    rec = mocap_recording(sim.t, sim.frames(), t_u, u, command_rate_hz=None, seed=1, command_unit="tick")
    path = write_mcap(rec, tmp_path / "idle.mcap")
    man = tmp_path / "arm.toml"
    man.write_text(_manifest_text(), encoding="utf-8")
    out = tmp_path / "fit"
    assert main(["fit", str(path), "--manifest", str(man), "--mass-kg", "0.034", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    # progress lines ("[  0.1 s] read ...") then exactly one error line saying what and how to fix
    assert all(x.startswith("[") for x in err[:-1])
    assert err[-1].startswith("error: no excitation") and "record step responses" in err[-1]
    assert not out.exists()


def _manifest_text() -> str:
    from sensing.io.manifest import ArmGeometry, CommandRole, FrameRole, Manifest

    return Manifest(
        commands=tuple(CommandRole(index=j, channel="/commands", field=j, unit="tick") for j in range(5)),
        frames=tuple(FrameRole(index=j, channel="/tf/base" if j == 0 else f"/tf/end{j}") for j in range(6)),
        arm=ArmGeometry(n_segments=5, lengths_m=(0.063,) * 5),
    ).to_toml()


def test_bad_settings_fail_before_any_work(tmp_path, capsys):
    f = tmp_path / "fit.toml"
    f.write_text("[fit]\ngama_grid = [0.1]\n", encoding="utf-8")
    missing = tmp_path / "none.mcap"
    assert main(["fit", str(missing), "--settings", str(f), "--mass-kg", "0.034", "--out", str(tmp_path / "o")]) == 2
    assert "unknown key(s) gama_grid" in capsys.readouterr().err
    assert main(["fit", str(missing), "--gamma-grid", "0.1:0.2", "--mass-kg", "0.034",
                 "--out", str(tmp_path / "o")]) == 2
    assert "start:stop:count" in capsys.readouterr().err
    assert main(["fit", str(missing), "--actuator-outputs", "yes", "--mass-kg", "0.034",
                 "--out", str(tmp_path / "o")]) == 2
    assert "actuator_outputs: expected 'auto' or 'off'" in capsys.readouterr().err
    assert main(["fit", str(missing), "--mass-kg", "0.034", "--out", str(tmp_path / "o")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
