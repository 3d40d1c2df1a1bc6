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


def test_inspect_counts_dropped_frames_and_drafts_a_load_for_a_wrench(tmp_path, capsys):
    from sensing.io.mcap_io import write_mcap
    from sensing.io.recording import Channel, Recording

    t_ns = np.arange(401, dtype=np.int64) * 10_000_000  # 100 Hz, 4 s
    pose = np.tile([0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0], (401, 1))
    keep = np.ones(401, dtype=bool)
    keep[[50, 51, 200, 300, 301]] = False  # 5 of the 401 frames never arrived
    wrench = np.tile([0.0, 0.2, 0.0, 0.0, 0.0, 0.0], (401, 1))
    rec = Recording({
        "/tf/tip": Channel(t_ns[keep], pose[keep], unit="m", source="/tf", kind="pose",
                           fields=("x", "y", "z", "qx", "qy", "qz", "qw")),
        "/cell": Channel(t_ns, wrench, unit="N, N m", source="/cell", fields=("fx", "fy", "fz", "tx", "ty", "tz")),
    }, (), {"frame_ids": {"/cell": "tip"}})
    log = write_mcap(rec, tmp_path / "run.mcap", layout={"/cell": "WrenchStamped"})
    out = tmp_path / "draft.toml"
    assert main(["inspect", str(log), "--manifest-out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.startswith("channel"))
    cols = lines[head].split()
    row = next(ln.split() for ln in lines[head + 2:] if ln.split()[0] == "/tf/tip")
    # the reader records no gap for absent messages; inspect counts them on the 100 Hz clock:
    # three runs (50-51, 200, 300-301), five frames
    assert row[-3:-1] == ["3", "5"] and cols[-3:-1] == ["gaps", "missing"]
    # the wrench (no "force" in its name, unit "N, N m") gets a load role, with its frame declared
    m = Manifest.load(out)
    assert [(ld.channel, ld.fields, ld.frame) for ld in m.loads] == [("/cell", ("fx", "fy", "fz"), "world")]
    assert "header.frame_id 'tip'" in out.read_text(encoding="utf-8")
