"""``softarm demo --quick``: every stage runs on the bundled data and writes what it promises."""

from __future__ import annotations

import base64
import contextlib
import io
import json
import re
import warnings
from pathlib import Path

import numpy as np
import pytest

from cli.main import main
from sensing.io.mcap_io import read_mcap
from sysid.identify.results import read_params_toml

BUNDLED = Path(__file__).resolve().parents[2] / "datasets"


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, str]:
    import torch

    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("demo") / "out"
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = main(["demo", "--quick", "--out", str(out)])
    assert code == 0, stderr.getvalue()
    return out, json.loads(stdout.getvalue()), stderr.getvalue()


@pytest.mark.slow
def test_every_stage_ran_and_progress_was_shown(demo_run):
    out, summary, err = demo_run
    assert set(summary["stages"].values()) == {"done"}
    for word in ("fit:", "validate:", "train-sensor:", "estimate:", "observe:", "controller check:", "3d arm:"):
        assert word in err
    for name in ("params.toml", "validation.json", "events.json", "closed_loop.json", "summary.json",
                 "report.html", "sensor_model/card.json"):
        assert (out / name).is_file(), name


@pytest.mark.slow
def test_the_fit_recovers_the_truth_arm(demo_run):
    out, summary, _ = demo_run
    params, tables = read_params_toml(out / "params.toml")
    # the quick grid (8 gammas) still refines by output error: the known load fixes the scale, and the
    # 001 truth (k = 0.56 N m/rad, alpha = 1e-3 [0.16 .. 0.25]) is recovered within a few per cent
    assert params.stiffness[0] == pytest.approx(0.56, rel=0.05)
    np.testing.assert_allclose(params.actuation.gain, 1e-3 * np.array([0.16, 0.24, 0.2, 0.25, 0.23]), rtol=0.05)
    assert len(tables["provenance"]["input_sha256"]) == 4  # three steps and the known-load record
    assert all(f > 90.0 for f in summary["validate"]["fit_percent"])  # held-out fit [%]


@pytest.mark.slow
def test_estimates_sit_on_the_raw_clocks(demo_run):
    out, _, _ = demo_run
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        raw_test = read_mcap(BUNDLED / "sensorarm" / "test.mcap")
        raw_contact = read_mcap(BUNDLED / "arm001-contact" / "contact.mcap")
        qhat = read_mcap(out / "estimates" / "sensorarm_test.qhat.mcap")
        obs = read_mcap(out / "estimates" / "contact.observer.mcap")
    # q-hat is stamped on the sensor clock of the raw recording, sample for sample
    np.testing.assert_array_equal(qhat["/estimate/q"].t_ns, raw_test["/sensors/raw"].t_ns)
    # the observer output lies inside the contact record's mocap span
    tf = raw_contact["/tf/end5"].t_ns
    t = obs["observer/tau_ext"].t_ns
    assert tf[0] <= t[0] and t[-1] <= tf[-1] and obs["observer/tau_ext"].width == 5


@pytest.mark.slow
def test_report_is_self_contained_with_every_plot(demo_run):
    out, summary, _ = demo_run
    html = (out / "report.html").read_text(encoding="utf-8")
    for title in ("1. Fit", "2. Validation", "3. Sensor model", "4. Contact observer", "5. Controller check"):
        assert title in html
    images = re.findall(r'<img [^>]*src="data:image/png;base64,([A-Za-z0-9+/=]+)"', html)
    assert len(images) >= 10  # fit x3, validation x2, sensor, observer, tracking x2, surface
    for b64 in images:
        assert base64.b64decode(b64).startswith(b"\x89PNG\r\n\x1a\n")
    assert not re.search(r'(src|href)="(https?:|file:|/)', html)  # nothing loaded from elsewhere
    assert summary["observe"]["found"] >= 1
    l2 = summary["controller_check"]["tracking_mismatched_l2_rad"]
    assert l2["0.0"] > l2["0.3"]  # integral action helps on the mismatched arm


@pytest.mark.slow
def test_the_spatial_section_validates_on_a_held_out_record(demo_run):
    from sensing.pipeline.spatial_datasets import sopra_truth

    out, summary, err = demo_run
    assert "3d arm:" in err and "s CPU" in err  # the stage's cost is in the progress output
    html = (out / "report.html").read_text(encoding="utf-8")
    assert "6. Spatial arm (3D)" in html and "1. Fit" in html  # beside the planar sections
    sp = summary["spatial"]
    assert sp["held_out_record"] not in sp["fit_records"]
    assert sp["held_out_basis"] == "held-out"  # read back from params.toml's provenance, not assumed
    # the smoothed q carries ~0.03 mm of noise on dx, dy and ~0.2 mm on dL: the true arm scores ~97 %
    # on a record it never saw, so 95 % leaves the fitted arm 2 points
    assert len(sp["held_out_fit_percent"]) == 6 and min(sp["held_out_fit_percent"]) >= 95.0
    truth = sopra_truth()
    # the first segment's stiffnesses, the gains and gamma are sharp (~1 % half-widths): 5 % is several of them
    assert sp["fitted"]["bending_stiffness[0]"][0] == pytest.approx(truth.bending_stiffness[0], rel=0.05)
    assert sp["fitted"]["gamma"][0] == pytest.approx(truth.actuation.gamma[0], rel=0.05)
    for name in ("spatial_fit/params.toml", "spatial_validation.json", "figures/spatial_heldout_q.png",
                 "figures/spatial_intervals.png"):
        assert (out / name).is_file(), name


@pytest.mark.slow
def test_a_second_run_needs_force(demo_run):
    out, _, _ = demo_run
    before = (out / "report.html").read_bytes()
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        assert main(["demo", "--quick", "--out", str(out)]) == 2
    assert "--force" in err.getvalue()
    assert (out / "report.html").read_bytes() == before
