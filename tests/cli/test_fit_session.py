"""``softarm fit run.mcap+run.c3d``: commands from an MCAP log, marker clusters from a C3D file."""

from __future__ import annotations

import hashlib
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from cli.main import main
from sensing.io import read_recording
from sensing.io.manifest import SourceRole
from sysid.identify.results import read_params_toml

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "sensing" / "io"))
from test_sessions import LAYOUT, STEPS, c3d_mcap_session, marker_manifest  # noqa: E402


def test_fit_on_a_c3d_and_mcap_session(tmp_path, capsys):
    raw = read_recording(STEPS / "step_300.mcap")
    mcap, c3d, offset = c3d_mcap_session(tmp_path / "run", raw)
    man = replace(marker_manifest(LAYOUT), sources=(SourceRole("run.mcap"), SourceRole("run.c3d", offset_s=offset)))
    (tmp_path / "run" / "manifest.toml").write_text(man.to_toml(), encoding="utf-8")  # found beside the files
    out = tmp_path / "fit"
    assert main(["fit", f"{mcap}+{c3d}", "--mass-kg", "0.034", "--gamma-grid", "0.04:0.4:3", "--n-refine", "1",
                 "--max-nfev", "5", "--no-swap-check", "--no-figures", "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    k = np.asarray(summary["stiffness_Nm_per_rad"])
    alpha = np.asarray(summary["gain_per_unit"])
    truth_alpha = np.array([0.00016, 0.00024, 0.0002, 0.00025, 0.00023])  # datasets/arm001-steps/truth.toml
    # the single-MCAP path with these settings gives alpha / k within 0.8 % of the truth
    # (tests/cli/test_mocap_conventions.py); the markers add ~5 mrad of q noise, and 3 % leaves
    # room for that and BLAS differences.
    np.testing.assert_allclose(alpha / k, truth_alpha / 0.56, rtol=0.03)
    _, rest = read_params_toml(out / "params.toml")
    assert rest["provenance"]["input_sha256"] == [hashlib.sha256(p.read_bytes()).hexdigest() for p in (mcap, c3d)]
