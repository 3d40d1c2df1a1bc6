"""``softarm fit`` and ``softarm validate`` on the bundled spatial dataset ``sopra_sim`` (a hanging trunk).

One fit on a small subset (``random_1``: 6 s of random pressures; its last 30 % held out), shared
time constant and six least-squares evaluations to keep it to seconds, then checks against the
truth the dataset was simulated from (``truth.toml``), the files the fit writes, a validation on
the record the fit never saw and the command-line errors.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from cli.main import main
from sensing.pipeline.spatial_datasets import sopra_truth
from sysid.model.spatial_params import SpatialArmParams

SOPRA = Path(__file__).resolve().parents[2] / "datasets" / "sopra_sim"
MANIFEST = SOPRA / "manifest.toml"
FIT = ["--manifest", str(MANIFEST), "--mass-kg", "0.12", "--gamma-mode", "shared", "--max-nfev", "6"]
Z95, Z999 = 1.959964, 3.290527  # two-sided normal quantiles of 95 % and 99.9 %


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    import contextlib
    import io

    out = tmp_path_factory.mktemp("spatial") / "fit"
    buf_out, buf_err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(buf_out), contextlib.redirect_stderr(buf_err):
        code = main(["fit", str(SOPRA / "random_1.mcap"), *FIT, "--out", str(out)])
    assert code == 0, buf_err.getvalue()
    return out, json.loads(buf_out.getvalue()), buf_err.getvalue()


def _truth_values() -> dict[str, float]:
    t = sopra_truth()
    vals = {}
    for fam, arr in (("bending_stiffness", t.bending_stiffness), ("elongation_stiffness", t.elongation_stiffness),
                     ("bending_damping", t.bending_damping), ("elongation_damping", t.elongation_damping)):
        vals.update({f"{fam}[{i}]": float(v) for i, v in enumerate(arr)})
    vals.update({f"gain[{j}]": float(v) for j, v in enumerate(t.actuation.gain)})
    vals["gamma"] = float(t.actuation.gamma[0])
    return vals


def test_fit_recovers_the_truth_within_its_noise_intervals(fitted):
    _, summary, err = fitted
    assert "fit: held out (auto): random_1 after 4.20 s" in err and "read random_1" in err
    truth = _truth_values()
    assert set(summary["fitted"]) == set(truth)  # 4 x 2 stiffness/damping, 6 gains, one shared gamma
    for name, (est, lo, hi) in summary["fitted"].items():
        # the 95 % intervals come from the residuals (HAC sandwich); the model class is exact, so they
        # carry the mocap noise only.  Widened to 99.9 % (x 3.29/1.96) every one of the 15 holds the
        # truth with probability ~0.985 for any noise draw (not only this seed's)
        sd = (np.log(hi) - np.log(lo)) / (2 * Z95)  # positive entries: log-scale intervals
        assert abs(np.log(est) - np.log(truth[name])) <= Z999 * sd, (name, est, lo, hi, truth[name])
    # the sharply determined ones, against the truth directly: the first segment's stiffnesses and gains
    # and the time constant carry ~1 % (their intervals' half-widths); 3 % is three of them
    for name in ("bending_stiffness[0]", "elongation_stiffness[0]", "gain[0]", "gain[1]", "gain[2]", "gamma"):
        assert summary["fitted"][name][0] == pytest.approx(truth[name], rel=0.03), name
    assert summary["model_mismatch"] is False and summary["intervals_reliable"] is True
    np.testing.assert_allclose(summary["gravity_base_m_per_s2"], sopra_truth().gravity_vector, atol=0.02)


def test_params_toml_is_a_spatial_arm_with_intervals_and_the_held_out_plan(fitted):
    out, summary, _ = fitted
    p = SpatialArmParams.load(out / "params.toml")
    assert p.n_segments == 2 and p.actuation.kind == "chamber" and p.actuation.command_unit == "bar"
    np.testing.assert_allclose(p.bending_stiffness, summary["bending_stiffness_Nm_per_rad"], rtol=1e-12)
    doc = tomllib.loads((out / "params.toml").read_text(encoding="utf-8"))
    gains = doc["intervals"]["gain"]
    assert gains["names"] == [f"gain[{j}]" for j in range(6)] and gains["level"] == 0.95
    assert all(lo < est < hi for est, lo, hi in zip(gains["estimate"], gains["low"], gains["high"]))
    assert doc["diagnostics"]["model_mismatch"] is False
    m = doc["metrics"]
    assert len(m["held_out_fit_percent"]) == 6 and len(m["in_sample_fit_percent"]) == 6
    assert m["holdout"]["parts"]["0"] == {"record": "random_1", "whole": False, "from_s": pytest.approx(4.2),
                                          "file": str(SOPRA / "random_1.mcap")}
    assert doc["provenance"]["input_sha256"] and doc["settings"]["fit"]["gamma_mode"] == "shared"
    # in-sample: the simulation against the smoothed q is at its noise floor there (~97 %: dx noise after
    # the smoother ~0.03 mm against ~1 mm of motion; dL 0.2 mm against ~8 mm)
    assert min(m["in_sample_fit_percent"]) > 95.0


def test_report_and_figures_label_held_out_and_in_sample(fitted):
    out, _, _ = fitted
    rep = out / "report"
    for name in ("summary.md", "report.html", "metrics.json", "timings.json", "q_random_1.png",
                 "measured_vs_simulated.png"):
        assert (rep / name).is_file(), name
    assert (rep / "q_random_1.png").read_bytes().startswith(b"\x89PNG")
    md = (rep / "summary.md").read_text(encoding="utf-8")
    assert "## Held-out" in md and "## In-sample" in md and "held out (auto): random_1 after 4.20 s" in md
    html = (rep / "report.html").read_text(encoding="utf-8")
    assert "Held-out fit" in html and "In-sample fit" in html and "data:image/png;base64" in html


def test_figure_legends_name_each_part():
    from sensing.pipeline.spatial_fit import RecordTrace
    from sensing.pipeline.spatial_outputs import plot_measured_vs_simulated, plot_record

    t = np.arange(100) * 0.01
    q = np.outer(np.sin(t), np.ones(6)) * 1e-3
    tr = RecordTrace("r", t, q, q, q, t >= 0.7)
    fig = plot_record(tr)
    labels = [txt.get_text() for txt in fig.axes[0].get_legend().get_texts()]
    assert {"held-out part", "simulated (held-out)", "simulated (in-sample)"} <= set(labels)
    assert "30 % held-out, 70 % in-sample" in fig._suptitle.get_text()
    labels = [txt.get_text() for txt in plot_measured_vs_simulated([tr]).axes[0].get_legend().get_texts()]
    assert labels == ["in-sample", "held-out"]


def test_validate_on_the_held_out_record_scores_above_95_percent(fitted, tmp_path, capsys):
    out, _, _ = fitted
    capsys.readouterr()
    assert main(["validate", str(out / "params.toml"), str(SOPRA / "random_2.mcap"), "--manifest", str(MANIFEST),
                 "--out", str(tmp_path / "val")]) == 0
    v = json.loads(capsys.readouterr().out)
    assert v["fit_basis"] == "held-out" and v["model"] == "spatial"
    # the smoothed q carries ~0.03 mm of noise on dx, dy (motion ~1.2 mm rms) and ~0.2 mm on dL (~7 mm):
    # a perfect model scores ~97 % (the truth arm: 97.1-97.6 %); 95 % leaves the fit 2 points
    assert min(v["fit_percent"]) >= 95.0, v["fit_percent"]
    # against the raw measured q the noise caps the fit; the fitted arm sits at that cap (within 1 point)
    assert np.all(np.asarray(v["fit_percent_vs_measured_q"]) >= np.asarray(v["noise_ceiling_fit_percent"]) - 1.0)
    val = json.loads((tmp_path / "val" / "validation.json").read_text(encoding="utf-8"))
    assert val["basis"] == "held-out" and (tmp_path / "val" / "q_random_2.png").is_file()


def test_validate_on_a_fitted_record_says_in_sample(fitted, tmp_path, capsys):
    out, _, _ = fitted
    capsys.readouterr()
    assert main(["validate", str(out / "params.toml"), str(SOPRA / "random_1.mcap"), "--manifest", str(MANIFEST),
                 "--out", str(tmp_path / "val"), "--no-figures"]) == 0
    cap = capsys.readouterr()
    assert json.loads(cap.out)["fit_basis"] == "in-sample" and "not a validation" in cap.err


def test_fit_never_clobbers_and_refuses_planar_options(fitted, capsys):
    out, _, _ = fitted
    before = (out / "params.toml").read_bytes()
    capsys.readouterr()
    assert main(["fit", str(SOPRA / "random_1.mcap"), *FIT, "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err
    assert (out / "params.toml").read_bytes() == before
    assert main(["fit", str(SOPRA / "random_1.mcap"), *FIT, "--known-stiffness", "0.3",
                 "--out", str(out.parent / "other")]) == 2
    err = capsys.readouterr().err
    assert "--known-stiffness: not taken by the fit of a spatial arm" in err and len(err.strip().splitlines()) == 1
    assert not (out.parent / "other").exists()


def test_bad_spatial_manifest_is_one_line_before_any_reading(tmp_path, capsys):
    bad = MANIFEST.read_text(encoding="utf-8").replace("chamber_area_m2 = 5e-05\n", "")
    (tmp_path / "m.toml").write_text(bad, encoding="utf-8")
    assert main(["fit", str(SOPRA / "step_1.mcap"), "--manifest", str(tmp_path / "m.toml"), "--mass-kg", "0.12",
                 "--out", str(tmp_path / "fit")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "[arm] chamber_area_m2: missing" in err and "write chamber_area_m2" in err
    planar = Path(__file__).resolve().parents[2] / "datasets" / "arm001-steps"
    assert main(["fit", str(planar / "step_300.mcap"), "--mass-kg", "0.034", "--gamma-mode", "shared",
                 "--out", str(tmp_path / "fit2")]) == 2
    assert "--gamma-mode: for spatial arms only" in capsys.readouterr().err
    # a planar params file on spatial records: refused by the planar loader, not misread as curvatures
    assert main(["validate", str(planar.parent / "arm001-steps" / "truth.toml"), str(SOPRA / "step_1.mcap"),
                 "--manifest", str(MANIFEST), "--out", str(tmp_path / "val")]) == 2
    assert "describes a spatial arm" in capsys.readouterr().err
