"""Corrupted files: every reader raises a SoftarmError subclass or returns a recording, and never
hangs.  C3D bytes reach ezc3d only through read_c3d, i.e. after its own validation."""

from __future__ import annotations

import contextlib
import signal
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sensing.io import read_recording
from sensing.io.c3d_io import read_c3d
from sensing.io.motive import read_motive_csv
from sensing.io.recording import Channel, Recording
from sensing.io.tables import read_csv, read_parquet, write_parquet
from sensing.io.vicon import read_vicon_csv
from sysid.errors import SoftarmError

# bounded and reproducible: a fixed number of derandomized examples per reader
FUZZ = settings(max_examples=40, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
HANG_S = 10  # one read of these small files takes milliseconds; 10 s means it is stuck


@contextlib.contextmanager
def _no_hang():
    def on_alarm(signum, frame):
        raise TimeoutError(f"reader still running after {HANG_S} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, HANG_S)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


@st.composite
def _mutated(draw, base: bytes, head: int | None = None):
    """``base`` with 1-6 random edits (byte flips, deletions, insertions, truncation, swapped lines);
    ``head`` limits most edits to the first bytes (a binary file's header)."""
    b = bytearray(base)
    for _ in range(draw(st.integers(1, 6))):
        if not b:
            break
        lim = len(b) if head is None or draw(st.booleans()) and draw(st.booleans()) else min(head, len(b))
        i = draw(st.integers(0, lim - 1))
        op = draw(st.sampled_from(["flip", "delete", "insert", "truncate", "swap"]))
        if op == "flip":
            b[i] = draw(st.integers(0, 255))
        elif op == "delete":
            del b[i:i + draw(st.integers(1, 40))]
        elif op == "insert":
            b[i:i] = draw(st.binary(min_size=1, max_size=12) | st.sampled_from(
                [b",", b"\n", b"nan", b"-nan", b",,,", b'"', b"1e999", b"\r\n", b"\x00"]))
        elif op == "truncate":
            del b[i:]
        else:
            lines = bytes(b).split(b"\n")
            if len(lines) > 2:
                j = draw(st.integers(0, len(lines) - 2))
                lines[j], lines[j + 1] = lines[j + 1], lines[j]
                b = bytearray(b"\n".join(lines))
    return bytes(b)


def _check(reader, path) -> None:
    with warnings.catch_warnings(), _no_hang():
        warnings.simplefilter("ignore")
        try:
            rec = reader(path)
        except SoftarmError:
            return
    assert isinstance(rec, Recording)


def _csv_text() -> bytes:
    rows = ["t,arm.x,arm.y,arm.z,u"] + [f"{0.01 * i:.2f},{np.sin(i):.6f},{i},{-i},{i % 3}" for i in range(30)]
    rows[5] = "0.04,-nan,4,-4,"
    return ("\n".join(rows) + "\n").encode()


def _motive_text() -> bytes:
    head = ("Format Version,1.21,Take Name,T,Capture Frame Rate,120.000000,Export Frame Rate,120.000000,"
            "Capture Start Time,2016-01-05 03.49.50.755 PM,Total Frames in Take,8,Total Exported Frames,8,"
            "Rotation Type,Quaternion,Length Units,Meters,Coordinate Space,Global")
    lines = [head, "", ",,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,"
             "Marker,Marker,Marker", ",,B,B,B,B,B,B,B,B,M,M,M", ',,"1","1","1","1","1","1","1","1","2","2","2"',
             ",,Rotation,Rotation,Rotation,Rotation,Position,Position,Position,Error Per Marker,Position,Position,"
             "Position", "Frame,Time,X,Y,Z,W,X,Y,Z,,X,Y,Z"]
    lines += [f"{i},{i / 120:.6f},0,0,0,1,{0.1 * i:.6f},0.2,0.3,0.0001,1,2,{'' if i == 3 else 3}" for i in range(8)]
    return ("\r\n".join(lines) + "\r\n").encode()


def _vicon_text() -> bytes:
    lines = ["Devices,,,", "200,,,", ",,Plate - Force,,", "Frame,Sub Frame,Fx,Fy,Fz", ",,N,N,N"]
    lines += [f"{f},{s},{f},{s},1" for f in (1, 2, 3) for s in (0, 1)]
    lines += [",,,", "Trajectories,,,", "100,,,", ",,a:m,,", "Frame,Sub Frame,X,Y,Z", ",,mm,mm,mm"]
    lines += [f"{f},0,{f},2,{'' if f == 2 else 3}" for f in (1, 2, 3)]
    return ("\n".join(lines) + "\n").encode()


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz")
    t = np.arange(20) * 5_000_000
    rec = Recording({"a": Channel(t, np.column_stack([np.sin(t * 1e-9), t * 1e-9]), fields=("x", "y"))})
    pq_bytes = write_parquet(rec, d / "s.parquet").read_bytes()
    c3d_bytes = b""
    try:
        import ezc3d

        c = ezc3d.c3d()
        c["parameters"]["POINT"]["RATE"]["value"] = [100]
        c["parameters"]["POINT"]["LABELS"]["value"] = ("m1", "m2")
        pts = np.ones((4, 2, 8))
        pts[:3, 0, 2] = np.nan
        c["data"]["points"] = pts
        c["parameters"]["ANALOG"]["RATE"]["value"] = [400]
        c["parameters"]["ANALOG"]["LABELS"]["value"] = ("v",)
        c["data"]["analogs"] = np.ones((1, 1, 32))
        c.write(str(d / "s.c3d"))
        c3d_bytes = (d / "s.c3d").read_bytes()
    except ImportError:
        pass
    return {"dir": d, "parquet": pq_bytes, "c3d": c3d_bytes}


@FUZZ
@given(data=st.data())
def test_fuzz_csv(samples, data):
    path = samples["dir"] / "f.csv"
    path.write_bytes(data.draw(_mutated(_csv_text())))
    _check(read_csv, path)
    _check(read_recording, path)


@FUZZ
@given(data=st.data())
def test_fuzz_motive(samples, data):
    path = samples["dir"] / "m.csv"
    path.write_bytes(data.draw(_mutated(_motive_text())))
    _check(read_motive_csv, path)
    _check(read_recording, path)


@FUZZ
@given(data=st.data())
def test_fuzz_vicon(samples, data):
    path = samples["dir"] / "v.csv"
    path.write_bytes(data.draw(_mutated(_vicon_text())))
    _check(read_vicon_csv, path)
    _check(read_recording, path)


@FUZZ
@given(data=st.data())
def test_fuzz_parquet(samples, data):
    path = samples["dir"] / "p.parquet"
    path.write_bytes(data.draw(_mutated(samples["parquet"])))
    _check(read_parquet, path)


@settings(FUZZ, max_examples=60)
@given(data=st.data())
def test_fuzz_c3d(samples, data):
    if not samples["c3d"]:
        pytest.skip("ezc3d is needed to write the C3D sample")
    path = samples["dir"] / "c.c3d"
    base = samples["c3d"]
    head = 512 * base[0] + 512 * base[512 * (base[0] - 1) + 2]  # header + parameter blocks
    path.write_bytes(data.draw(_mutated(base, head=head)))
    _check(read_c3d, path)
