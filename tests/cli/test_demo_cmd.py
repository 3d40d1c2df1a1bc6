"""``softarm demo`` through the command-line entry point."""

from __future__ import annotations

import numpy as np
import pytest

from cli.main import main
from sysid.params import arm_001


def test_demo_prints_the_step_summary(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo"]) == 0
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    header = lines[1].split()
    assert header == ["ticks", "segment", "q_final_rad", "gain_u_over_k_rad", "diff_%", "rise_time_s"]
    rows = [ln.split() for ln in lines[3:18]]
    assert [r[0] for r in rows] == ["300"] * 5 + ["600"] * 5 + ["900"] * 5
    params = arm_001()
    for r in rows:
        seg = int(r[1]) - 1
        expected = params.actuation.gain[seg] * float(r[0]) / params.stiffness[seg]
        assert float(r[3]) == pytest.approx(expected, abs=1e-5)  # printed with 5 decimals
        # 3.5 s after the step the slowest actuator (gamma = 0.25 s) is within ~4e-5 of its
        # final value; the table rounds to 1e-5 rad
        assert float(r[2]) == pytest.approx(expected, rel=2e-4, abs=1e-5)
        assert 0.1 < float(r[5]) < 2.0  # rise times of a 0.1-0.25 s double pole behind a 0.19 s arm
    timing = [ln.split() for ln in lines[21:24]]
    assert [t[0] for t in timing] == ["300", "600", "900"]
    assert all(np.isfinite(float(t[3])) for t in timing)
    assert "simulating a 600-tick step" in captured.err


def test_demo_rejects_a_zero_step(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--amplitude", "0"]) == 2
    assert "non-zero" in capsys.readouterr().err
