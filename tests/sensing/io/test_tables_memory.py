"""Bounded memory of the table readers: files are streamed block by block, a binary file is refused
from its first block, and a huge file never ends in a MemoryError traceback.

The subprocess tests run the reader under an address-space limit (``RLIMIT_AS``) set relative to
what the child already uses after its imports, so the numbers do not depend on the machine."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import textwrap
import tracemalloc
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import sensing.io.tables as tables
import sensing.io.text_blocks as text_blocks
from sensing.io.motive import read_motive_csv
from sensing.io.recording import Channel, Gap, Recording
from sensing.io.tables import ReaderWarning, read_csv, read_parquet, write_csv, write_parquet
from sensing.io.vicon import read_vicon_csv
from sysid.errors import DataError, FileFormatError

ROOT = Path(__file__).resolve().parents[3]
MiB = 1 << 20

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="RLIMIT_AS and sparse files as on Linux")

# The child: imports, one warm-up read (so that lazily imported code is in the baseline), then the
# address-space limit, then the read.  It prints one JSON line; a traceback would show on stderr.
_CHILD = textwrap.dedent("""
    import json, resource, sys
    import numpy as np
    import pandas, pyarrow.parquet
    from sensing.io import tables
    from sysid.errors import SoftarmError

    path, warm, headroom, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
    tables.read_csv(warm)

    def vm_bytes():
        with open("/proc/self/status") as fh:
            return next(int(ln.split()[1]) * 1024 for ln in fh if ln.startswith("VmSize"))

    def rchar():  # bytes this process has read through read(2) and friends
        with open("/proc/self/io") as fh:
            return next(int(ln.split()[1]) for ln in fh if ln.startswith("rchar"))

    limit = vm_bytes() + headroom
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    r0 = rchar()
    try:
        rec = tables.read_csv(path)
    except SoftarmError as err:
        print(json.dumps({"error": str(err), "read_bytes": rchar() - r0}))
        sys.exit(2)
    ch = rec.channels
    np.savez(out, t_ns=ch["arm"].t_ns, arm=ch["arm"].values, u=ch["u"].values)
    print(json.dumps({"ok": True}))
""")


def _run_child(path: Path, tmp_path: Path, headroom: int) -> tuple[subprocess.CompletedProcess, dict]:
    warm = tmp_path / "warm.csv"
    warm.write_text("t,arm.x,u\n0,1,2\n0.1,2,3\n")
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, str(path), str(warm), str(headroom), str(tmp_path / "out.npz")],
        capture_output=True, text=True, timeout=120, env=env, cwd=ROOT,
    )
    lines = proc.stdout.strip().splitlines()
    report = json.loads(lines[-1]) if lines else {}
    return proc, report


def _sparse(path: Path, head: bytes, size: int) -> Path:
    with open(path, "wb") as fh:
        fh.write(head)
        fh.truncate(size)
    if path.stat().st_blocks * 512 > 64 * MiB:  # the file system wrote the hole out
        path.unlink()
        pytest.skip("the temporary file system does not keep sparse files")
    return path


# ------------------------------------------------------------------------------------------ huge files


def test_four_gib_of_nul_bytes_is_refused_from_the_first_block(tmp_path):
    path = _sparse(tmp_path / "zeros.csv", b"", 4 << 30)
    proc, rep = _run_child(path, tmp_path, headroom=256 * MiB)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    msg = rep["error"]
    assert "\n" not in msg and str(path) in msg and "not a text table" in msg and "byte 0" in msg
    # refused from its first 1 MiB block: a few MiB read (the block, the error path's own small
    # reads), never the 4 GiB the whole-file reader read before it looked
    assert rep["read_bytes"] < 16 * MiB


def test_valid_start_then_a_sparse_hole_is_refused_not_a_memory_error(tmp_path):
    head = b"t,arm.x,arm.y,u\n" + b"".join(b"%d,%d.5,%d,1\n" % (i, i, -i) for i in range(2000))
    path = _sparse(tmp_path / "cut.csv", head, 4 << 30)
    proc, rep = _run_child(path, tmp_path, headroom=256 * MiB)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and "MemoryError" not in proc.stderr
    # the hole starts right after the written rows: the error names that byte
    assert f"byte {len(head)}" in rep["error"] and "not a text table" in rep["error"]
    assert rep["read_bytes"] < 16 * MiB  # the hole is in the first block (same bound as above)


def test_200k_rows_parse_in_three_times_their_numeric_size(tmp_path):
    n, k = 200_000, 6
    rng = np.random.default_rng(7)
    t_ns = np.arange(n, dtype=np.int64) * 1_000_000 + 1_000  # 1 kHz, integer nanoseconds
    vals = rng.normal(size=(n, k - 1)) * 10.0 ** rng.integers(-3, 4, size=k - 1)
    path = tmp_path / "big.csv"
    frame = pd.DataFrame(vals, columns=["arm.x", "arm.y", "arm.z", "u.a", "u.b"])
    frame.insert(0, "t_ns", t_ns)
    frame.to_csv(path, index=False)  # floats in their shortest exact (round-trip) form
    numeric = n * k * 8
    # 3x the numeric data + 32 MiB for one block's working memory (1 MiB of text, its lines and
    # the C parser's buffers: ~12 MiB measured) and allocator granularity.  The streaming reader
    # needs ~48 MiB of address space here; the whole-file reader needed ~256 MiB.
    proc, rep = _run_child(path, tmp_path, headroom=3 * numeric + 32 * MiB)
    assert proc.returncode == 0 and rep.get("ok"), proc.stdout + proc.stderr
    got = np.load(tmp_path / "out.npz")
    np.testing.assert_array_equal(got["t_ns"], t_ns)  # integers: exact
    # the shortest round-trip form reads back exactly; the tolerance only allows a last-ulp
    # difference of a parser
    np.testing.assert_allclose(got["arm"], vals[:, :3], rtol=4e-16, atol=0)
    np.testing.assert_allclose(got["u"], vals[:, 3:], rtol=4e-16, atol=0)


def test_memory_error_becomes_one_line_data_error(tmp_path):
    path = tmp_path / "wide.csv"
    path.write_text("t,arm.x\n" + "".join(f"{i},{i}\n" for i in range(50_000)))
    # a headroom too small for the data: the reader must say so in one line, not with a traceback
    proc, rep = _run_child(path, tmp_path, headroom=2 * MiB)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "does not fit in the memory" in rep["error"] and "MiB file" in rep["error"]


# ------------------------------------------------------------------------------------------ binary


def test_binary_without_nul_bytes_is_refused_from_its_first_block(tmp_path):
    rng = np.random.default_rng(3)
    path = tmp_path / "noise.csv"
    path.write_bytes(rng.integers(1, 256, size=3 * MiB, dtype=np.uint8).tobytes())  # no NUL byte
    with pytest.raises(FileFormatError, match="not a text table") as info:
        read_csv(path)
    assert "binary" in str(info.value) and "\n" not in str(info.value)


def test_endless_line_is_refused(tmp_path):
    path = tmp_path / "line.csv"
    path.write_bytes(b"t,a\n" + b"1" * (text_blocks.MAX_LINE_CHARS + 2 * MiB))
    with pytest.raises(FileFormatError, match="longer than 16 Mi characters"):
        read_csv(path)


@pytest.mark.parametrize("reader", [read_motive_csv, read_vicon_csv])
def test_export_readers_refuse_a_nul_hole_after_a_valid_start(tmp_path, reader):
    sys.path.insert(0, str(Path(__file__).parent))
    from test_readers_fuzz import _motive_text, _vicon_text

    head = _motive_text() if reader is read_motive_csv else _vicon_text()
    path = _sparse(tmp_path / "x.csv", head, 2 << 30)
    with pytest.raises(FileFormatError, match=f"NUL bytes \\(the first at byte {len(head)}\\)"):
        reader(path)


# ------------------------------------------------------------------------------------------ blocks


def _recording() -> Recording:
    rng = np.random.default_rng(0)
    t = np.arange(300, dtype=np.int64) * 2_000_000 + 1_700_000_000_000_000_000  # Unix ns: beyond 2**53
    t2 = t[::3] + 7
    arm = rng.normal(size=(t.size, 3))
    arm[40:45] = np.nan
    rec = Recording(
        {"arm": Channel(t, arm, unit="m", source="sim", fields=("x", "y", "z")),
         "u": Channel(t2, rng.normal(size=(t2.size, 1)), unit="V", source="sim")},
        tuple(Gap("arm", int(t[i]), int(t[i]), 1, "nan") for i in range(40, 45)),
    )
    return rec


@pytest.mark.parametrize("block", [1, 7, 4096])
def test_written_csv_reads_back_exactly_at_any_block_size(tmp_path, monkeypatch, block):
    rec = _recording()
    path = write_csv(rec, tmp_path / "r.csv")
    monkeypatch.setattr(text_blocks, "BLOCK_BYTES", block)
    back = read_csv(path)
    for name, ch in rec.channels.items():
        np.testing.assert_array_equal(back[name].t_ns, ch.t_ns)
        np.testing.assert_array_equal(back[name].values, ch.values)  # written with 17 digits: exact
    assert set(back.gaps) == set(rec.gaps)
    assert back.metadata["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("block", [1, 2, 5, 64])
@pytest.mark.parametrize("newline", ["\n", "\r\n", "\r"])
def test_line_breaks_bom_and_bad_rows_across_block_edges(tmp_path, monkeypatch, block, newline):
    rows = ["t [s],pos.x [mm],pos.y [mm],µ"] + [f"{i / 100:.2f},{i},{-2 * i},{i % 5}" for i in range(40)]
    rows[10] = "0.09,x,1,1"  # not a number: skipped (the reader falls back to its tolerant parser)
    rows[20] = "0.19,1,1"  # one field short: skipped
    text = "\ufeff" + newline.join(rows) + newline + "0.40,1"  # a cut-off last line
    path = tmp_path / "e.csv"
    path.write_bytes(text.encode("utf-8"))
    monkeypatch.setattr(text_blocks, "BLOCK_BYTES", block)
    with pytest.warns(ReaderWarning) as got:
        rec = read_csv(path)
    msgs = " | ".join(str(w.message) for w in got)
    assert "skipped 2 malformed rows" in msgs and "truncated last line" in msgs
    keep = [i for i in range(40) if i not in (9, 19)]
    np.testing.assert_array_equal(rec["pos"].t_ns, [i * 10_000_000 for i in keep])
    np.testing.assert_allclose(rec["pos"].values, [[i * 1e-3, -2 * i * 1e-3] for i in keep], rtol=1e-15)
    assert rec["µ"].values[:, 0].tolist() == [i % 5 for i in keep]
    assert rec.metadata["rows_skipped"] == 3


@pytest.mark.parametrize("batch", [1, 100, 1 << 16])
def test_parquet_reads_back_exactly_at_any_batch_size(tmp_path, monkeypatch, batch):
    rec = _recording()
    path = write_parquet(rec, tmp_path / "r.parquet")
    monkeypatch.setattr(tables, "_PARQUET_BATCH_ROWS", batch)
    back = read_parquet(path)  # the stamps exceed 2**53: read exactly, not refused as before
    for name, ch in rec.channels.items():
        np.testing.assert_array_equal(back[name].t_ns, ch.t_ns)
        np.testing.assert_array_equal(back[name].values, ch.values)  # float64 stored as is
    assert set(back.gaps) == set(rec.gaps)


def test_parquet_peak_memory_is_about_three_times_the_data(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    n, k = 200_000, 6
    rng = np.random.default_rng(1)
    cols = {"t_ns": pa.array(np.arange(n, dtype=np.int64) * 1_000_000)}
    for name in ("arm.x", "arm.y", "arm.z", "u.a", "u.b"):
        cols[name] = pa.array(rng.normal(size=n))
    path = tmp_path / "big.parquet"
    pq.write_table(pa.table(cols), path, row_group_size=50_000)
    read_parquet(path)  # warm-up
    tracemalloc.start()
    try:
        rec = read_parquet(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert rec["arm"].values.shape == (n, 3)
    numeric = n * k * 8
    # numpy allocations: the columns, an exact int64 copy of the integer stamps, and the channels
    # being built (~2.7x measured); reading the whole Arrow table first needed ~3.6x
    assert peak < 3.0 * numeric


# ------------------------------------------------------------------------------------------ warnings


@pytest.mark.parametrize(
    "text",
    [
        "t,a.x,a.y\n0,1,inf\n0.1,-inf,2\n0.2,3,4\n",  # inf values
        "t,a.x\n1,1\n1,2\n1,3\n",  # every stamp equal
        "t,a.x\ninf,1\n-inf,2\n",  # no finite stamp
        "t,m.x [mm],m.y [mm],m.z [mm]\n0,inf,1,2\n0.1,1.7e308,1,2\n",  # overflow when scaled
    ],
)
def test_no_numpy_runtime_warnings(tmp_path, text):
    path = tmp_path / "w.csv"
    path.write_text(text)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ReaderWarning)
        warnings.simplefilter("error", RuntimeWarning)
        try:
            read_csv(path)
        except DataError:
            pass
