"""FitResult and params.toml: round trips through the file, provenance checksums, no clobbering."""

from __future__ import annotations

import hashlib
import tomllib

import numpy as np
import pytest

import sysid
from sysid.errors import FileFormatError, OutputExistsError
from sysid.identify.arm import ArmIdentifier
from sysid.identify.experiment import Experiment
from sysid.identify.regression import ScaleReference
from sysid.identify.results import FitResult, Interval, read_params_toml, toml_safe, write_params_toml
from sysid.model.params import Actuation, ArmParams
from sysid.simulate.integrator import simulate, step_commands


@pytest.fixture(scope="module")
def small_fit() -> ArmIdentifier:
    """A real (fast) identification of a two-segment arm, so every table the fit fills is written."""
    truth = ArmParams(n_segments=2, lengths=0.1, masses=0.1, stiffness=0.5, damping=0.1,
                      actuation=Actuation("segment_torque", gain=[2e-4, 3e-4], gamma=[0.08, 0.12],
                                          command_unit="tick"))
    rng = np.random.default_rng(0)
    exps, cmds = [], []
    for amp in (500.0, 1000.0):
        t_u, u = step_commands(amp, t_step=0.2, duration=1.5, rate_hz=66.7, m=2)
        t = np.arange(0.0, 1.5 + 1e-9, 0.01)
        q = simulate(truth, t_u, u, t_out=t).q + rng.normal(scale=0.003, size=(t.size, 2))
        exps.append(Experiment(t=t, u=u[np.searchsorted(t_u, t, side="right") - 1], q=q))
        cmds.append((t_u, u))
    return ArmIdentifier(truth, gamma_grid=np.linspace(0.04, 0.2, 5), n_refine=1,
                         scale_reference=ScaleReference("stiffness", 0.5)).fit(exps, commands=cmds)


def test_round_trip_with_provenance(tmp_path, small_fit):
    inp = [tmp_path / "run1.mcap", tmp_path / "run2.csv"]
    inp[0].write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)))
    inp[1].write_text("t,q\n0,0\n")
    out = write_params_toml(tmp_path / "params.toml", small_fit.result_, inputs=inp,
                            settings={"cli": "softarm fit", "force": False})
    params, rest = read_params_toml(out)
    assert params == small_fit.params_  # floats written with repr precision: exact
    assert ArmParams.load(out) == small_fit.params_  # an ordinary ArmParams file
    prov = rest["provenance"]
    assert prov["softarm_version"] == sysid.__version__
    assert prov["input_sha256"] == [hashlib.sha256(p.read_bytes()).hexdigest() for p in inp]
    assert prov["input_files"] == [str(p) for p in inp]
    assert rest["settings"]["cli"] == "softarm fit"
    assert rest["settings"]["scale_reference"] == {"parameter": "stiffness", "value": 0.5, "index": 0}
    for key, iv in small_fit.result_.intervals.items():
        back = rest["intervals"][key]
        assert isinstance(back, Interval)
        np.testing.assert_array_equal(back.low, iv.low)
        np.testing.assert_array_equal(back.high, iv.high)
        assert back.unit == iv.unit
    kd = rest["ratio_intervals"]["stiffness_over_damping_per_s"]
    np.testing.assert_array_equal(kd.estimate, small_fit.result_.ratio_intervals["stiffness_over_damping_per_s"].estimate)
    assert rest["diagnostics"]["scale_fixed_by_reference"] is True
    assert rest["metrics"]["output_rmse_rad"] == small_fit.result_.metrics["output_rmse_rad"]
    assert rest["landscape"]["n_points"] == 25


def test_no_clobber_and_force(tmp_path, small_fit):
    path = tmp_path / "params.toml"
    write_params_toml(path, small_fit.result_)
    first = path.read_text()
    with pytest.raises(OutputExistsError, match="--force"):
        write_params_toml(path, small_fit.result_, settings={"changed": True})
    assert path.read_text() == first  # untouched
    write_params_toml(path, small_fit.result_, settings={"changed": True}, force=True)
    assert tomllib.loads(path.read_text())["settings"]["changed"] is True
    assert [p.name for p in tmp_path.iterdir()] == ["params.toml"]  # no temporary files left


def test_missing_input_and_bad_files(tmp_path, small_fit):
    with pytest.raises(FileFormatError, match="checksum"):
        write_params_toml(tmp_path / "p.toml", small_fit.result_, inputs=[tmp_path / "nope.mcap"])
    assert not (tmp_path / "p.toml").exists()
    with pytest.raises(FileFormatError, match="no such params file"):
        read_params_toml(tmp_path / "absent.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("format_version = 1\n[arm\n")
    with pytest.raises(FileFormatError, match="not valid TOML"):
        read_params_toml(bad)


def test_fit_result_and_toml_safe():
    p = small = ArmParams(n_segments=1, lengths=0.1, masses=0.1, stiffness=0.5, damping=0.1,
                          actuation=Actuation("segment_torque", gain=[1.0], gamma=[0.0]))
    iv = Interval([2.0], [1.0], [4.0], [0.35])
    assert iv.relative_half_width[0] == pytest.approx(0.75)
    assert iv.contains(3.9).all() and not iv.contains(4.1).any()
    res = FitResult(params=small, intervals={"x": iv})
    assert res.scale_weakly_identified is False
    with pytest.raises(sysid.ParameterError):
        FitResult(params="not params")
    safe = toml_safe({"a": None, "b": (1, np.float64(2.5)), "c": np.array([1, 2]), "d": [{"k": 1}],
                      "e": np.bool_(True), "f": ScaleReference("gain", 1.0, 0)})
    assert safe == {"b": [1, 2.5], "c": [1, 2], "d": {"0": {"k": 1}}, "e": True,
                    "f": {"parameter": "gain", "value": 1.0, "index": 0}}
    assert p.to_toml(extra={"s": safe})  # the writer accepts it
