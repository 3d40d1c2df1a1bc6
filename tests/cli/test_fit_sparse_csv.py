"""``softarm fit`` on a PlotJuggler-style wide CSV (one row per stamp of any signal, empty cells
elsewhere) made from a simulated arm, against the same recording written as MCAP."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cli.main import main
from sysid.errors import ParameterError

POSE = ("x", "y", "z", "qx", "qy", "qz", "qw")
QUICK = ["--mass-kg", "0.034", "--gamma-grid", "0.04:0.4:3", "--n-refine", "1", "--max-nfev", "5",
         "--no-swap-check", "--no-figures", "--min-duration-s", "0.5"]


def _truth():
    from sysid.model.params import Actuation, ArmParams

    return ArmParams(n_segments=2, lengths=0.063, masses=0.034, stiffness=0.56, damping=0.1066,
                     actuation=Actuation(kind="segment_torque", gain=1e-3 * np.array([0.2, 0.25]), gamma=[0.1, 0.15],
                                         command_unit="tick"), gravity=None)


def _write_wide_csv(rec, path) -> None:
    """The recording as PlotJuggler exports it: ``__time`` [s] over the union of every channel's
    stamps, ``/tf/<body>/<field>`` and ``/commands/data[<j>]`` columns, empty where not sampled."""
    bodies = [n for n in rec.channels if n.startswith("/tf/")]
    stamps = np.union1d(rec["/commands"].t_ns, np.concatenate([rec[n].t_ns for n in bodies]))
    cols: dict[str, np.ndarray] = {}
    for name, fields in [*((b, POSE) for b in bodies), ("/commands", None)]:
        ch = rec[name]
        idx = np.searchsorted(stamps, ch.t_ns)
        for j in range(ch.width):
            cell = np.full(stamps.size, "", dtype=object)
            cell[idx] = [repr(float(v)) for v in ch.values[:, j]]  # repr: the exact float64
            cols[f"{name}/{fields[j]}" if fields else f"{name}/data[{j}]"] = cell
    lines = [",".join(["__time", *cols])]
    lines += [",".join([f"{t * 1e-9:.6f}", *(c[i] for c in cols.values())]) for i, t in enumerate(stamps)]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


@pytest.fixture(scope="module")
def wide(tmp_path_factory):
    """A 3 s record of two segments: mocap at 100 Hz (1 % of body samples dropped), commands
    logged at 33.3 Hz on their own clock; as MCAP and as a wide sparse CSV, each with a manifest."""
    from sensing.io.manifest import ArmGeometry, CommandRole, FrameRole, Manifest
    from sensing.io.mcap_io import write_mcap
    from sensing.mocap.synthetic import mocap_recording
    from sysid.simulate.integrator import simulate

    d = tmp_path_factory.mktemp("wide")
    t_u = np.arange(0.0, 3.0, 0.02)
    u = np.zeros((t_u.size, 2))
    u[t_u >= 0.3, 0], u[t_u >= 1.2, 1], u[t_u >= 2.0, 0] = 300.0, 250.0, -150.0
    sim = simulate(_truth(), t_u, u, 3.0, output_rate_hz=1000.0)
    rec = mocap_recording(sim.t, sim.frames(), t_u, u, command_rate_hz=33.3, seed=3, command_unit="tick")
    write_mcap(rec, d / "run.mcap")
    _write_wide_csv(rec, d / "run.csv")
    geo = ArmGeometry(n_segments=2, lengths_m=(0.063, 0.063))
    body = ["/tf/base", "/tf/end1", "/tf/end2"]
    (d / "mcap.toml").write_text(Manifest(
        commands=tuple(CommandRole(index=j, channel="/commands", field=j, unit="tick") for j in range(2)),
        frames=tuple(FrameRole(index=j, channel=b) for j, b in enumerate(body)), arm=geo).to_toml(), encoding="utf-8")
    # the CSV's own names: "/commands/data[j]" is field j of channel /commands/data
    (d / "csv.toml").write_text(Manifest(
        commands=tuple(CommandRole(index=j, channel="/commands/data", field=j, unit="tick") for j in range(2)),
        frames=tuple(FrameRole(index=j, columns=tuple(f"{b}/{f}" for f in POSE)) for j, b in enumerate(body)),
        arm=geo).to_toml(), encoding="utf-8")
    return d, rec


def test_fit_on_plotjuggler_wide_csv_matches_the_mcap_path(wide, tmp_path, capsys):
    from sensing.pipeline import load_experiments
    from sysid.identify.results import read_params_toml

    d, _ = wide
    csv = load_experiments(d / "run.csv", d / "csv.toml")
    mc = load_experiments(d / "run.mcap", d / "mcap.toml")
    assert [e.t.size for e in csv.experiments] == [e.t.size for e in mc.experiments]
    # the CSV carries the MCAP's float64 poses exactly (repr) and its stamps to 1 us (exact for the
    # 100 Hz mocap clock): q agrees far inside the mocap noise (~5e-3 rad for 0.3 deg per body)
    for a, b in zip(csv.measured_q, mc.measured_q):
        np.testing.assert_allclose(a, b, atol=1e-9, equal_nan=True)
    for a, b in zip(csv.experiments, mc.experiments):
        np.testing.assert_allclose(a.q, b.q, atol=1e-6)
        np.testing.assert_array_equal(a.u, b.u)  # the held commands, no NaN inside the run

    out_csv, out_mcap = tmp_path / "fit_csv", tmp_path / "fit_mcap"
    assert main(["fit", str(d / "run.csv"), "--manifest", str(d / "csv.toml"), *QUICK,
                 "--measurement-var", "2.5e-5", "--out", str(out_csv)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert main(["fit", str(d / "run.mcap"), "--manifest", str(d / "mcap.toml"), *QUICK,
                 "--measurement-var", "2.5e-5", "--out", str(out_mcap)]) == 0
    summary_mcap = json.loads(capsys.readouterr().out)
    p_csv, rest = read_params_toml(out_csv / "params.toml")
    p_mcap, _ = read_params_toml(out_mcap / "params.toml")
    # the same measured q and commands give the same fit; 1e-4 relative allows for the
    # optimiser's steps reacting to last-digit differences of the smoother on another clock parse
    for a, b in ((p_csv.stiffness, p_mcap.stiffness), (p_csv.damping, p_mcap.damping),
                 (p_csv.actuation.gain, p_mcap.actuation.gain), (p_csv.actuation.gamma, p_mcap.actuation.gamma)):
        np.testing.assert_allclose(a, b, rtol=1e-4)
    # the same records fitted alike (percent points)
    assert summary["in_sample_fit_percent"] == pytest.approx(summary_mcap["in_sample_fit_percent"], abs=1e-3)
    # the given noise variance is what the smoother used, and is recorded
    assert rest["settings"]["fit"]["measurement_var"] == pytest.approx(2.5e-5)
    assert rest["settings"]["estimation"]["measurement_var"] == pytest.approx([2.5e-5])


def test_measurement_var_is_estimated_or_used_on_irregular_stamps(wide):
    from sensing.io.recording import Channel, Recording
    from sensing.pipeline import load_experiments
    from sensing.pipeline.settings import FitSettings

    d, rec = wide
    # mocap stamped on receipt: +-4 ms jitter on a 10 ms clock leaves no runs of evenly spaced samples
    rng = np.random.default_rng(0)
    jit = {n: Channel(c.t_ns + rng.integers(-4_000_000, 4_000_000, c.n_samples), c.values, unit=c.unit,
                      source=c.source, fields=c.fields, kind=c.kind) if n.startswith("/tf/") else c
           for n, c in rec.channels.items()}
    irregular = Recording(jit, (), dict(rec.metadata))
    # the noise is estimated on the actual stamps (third divided differences).  Each estimate from
    # ~300 frames has a relative spread of about sqrt(4.6 / 300) = 12 %, their ratio about 18 %:
    # a factor 2 either way is ~4 of those, and still tells a noise estimate from a failed one
    regular = load_experiments(d / "run.mcap", d / "mcap.toml").experiments[0].source["measurement_var"]
    estimated = load_experiments(irregular, d / "mcap.toml").experiments[0].source["measurement_var"]
    np.testing.assert_allclose(np.log(estimated), np.log(regular), atol=np.log(2.0))
    data = load_experiments(irregular, d / "mcap.toml", measurement_var=2.5e-5)
    assert data.experiments[0].source["measurement_var"] == pytest.approx([2.5e-5, 2.5e-5])
    # the setting: one variance or one per coordinate [rad^2], > 0
    assert FitSettings.from_dict({"measurement_var": [1e-6, 2e-6]}).measurement_var == (1e-6, 2e-6)
    with pytest.raises(ParameterError, match="measurement_var"):
        FitSettings(measurement_var=-1.0)
