"""``softarm inspect`` through the command-line entry point, on files written in tmp_path."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from cli.main import main
from sensing.io.manifest import Manifest


def _csv(path):
    t = np.arange(100) * 0.01
    df = pd.DataFrame({"t": t, "cmd.u0": np.round(100 * np.sin(t)), "cmd.u1": np.round(100 * np.cos(t)),
                       "kirigami.a": np.sin(3 * t), "tip.x": 0.1 + 0 * t})
    df.loc[10:12, "kirigami.a"] = np.nan
    df.to_csv(path, index=False)
    return path


def test_inspect_lists_channels_and_writes_a_draft(tmp_path, capsys):
    log = _csv(tmp_path / "run.csv")
    out = tmp_path / "draft.toml"
    assert main(["inspect", str(log), "--manifest-out", str(out)]) == 0
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    assert lines[0].split()[:4] == ["channel", "kind", "type", "unit"]
    rows = {ln.split()[0]: ln.split() for ln in lines[2:]}
    assert set(rows) == {"cmd", "kirigami", "tip"}
    # columns: channel kind type(2 words) unit fields count rate duration gaps missing largest_gap
    assert rows["kirigami"][-6:] == ["100", "100", "0.99", "1", "3", "0.04"]
    m = Manifest.load(out)
    assert [(c.channel, c.field) for c in m.commands] == [("cmd", 0), ("cmd", 1)]
    assert m.sensors == ("kirigami",)
    assert "wrote draft manifest" in captured.err


def test_inspect_does_not_clobber_without_force(tmp_path, capsys):
    log = _csv(tmp_path / "run.csv")
    out = tmp_path / "draft.toml"
    out.write_text("# mine\n")
    assert main(["inspect", str(log), "--manifest-out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert out.read_text() == "# mine\n"
    assert main(["inspect", str(log), "--manifest-out", str(out), "--force"]) == 0
    assert out.read_text().startswith("# softarm manifest draft")


def test_inspect_errors_are_one_line_with_exit_code_2(tmp_path, capsys):
    bad = tmp_path / "run.xyz"
    bad.write_text("1,2\n")
    assert main(["inspect", str(bad)]) == 2
    assert "unknown file type" in capsys.readouterr().err
    nt = tmp_path / "nt.csv"
    nt.write_text("a,b\n1,2\n3,4\n")
    assert main(["inspect", str(nt)]) == 2
    assert "time_column" in capsys.readouterr().err
    assert main(["inspect", str(nt), "--time-column", "a", "--time-unit", "s"]) == 0
    assert capsys.readouterr().out.splitlines()[2].split()[0] == "b"


def test_inspect_mcap_lists_topics(tmp_path, capsys):
    try:
        import sensing.io.mcap_io  # noqa: F401
    except ImportError:
        pytest.skip("sensing.io.mcap_io is not available in this checkout")
    from mcap.writer import Writer

    path = tmp_path / "arm.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start("", "test")
        sid = w.register_schema("cmd", "jsonschema", json.dumps({"type": "object"}).encode())
        cid = w.register_channel("/arm/cmd", "json", sid)
        for i in range(10):
            w.add_message(cid, log_time=i * 100_000_000, publish_time=i * 100_000_000,
                          data=json.dumps({"u": float(i)}).encode())
        w.finish()
    out = tmp_path / "d.toml"
    assert main(["inspect", str(path), "--manifest-out", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.splitlines()[0].split()[:3] == ["topic", "type", "count"]
    assert "/arm/cmd" in text
    assert [c.channel for c in Manifest.load(out).commands] == ["/arm/cmd"]
