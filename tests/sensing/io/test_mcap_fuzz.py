"""Corrupted bytes fed to the MCAP reader: it recovers or raises a SoftarmError, nothing else."""

from __future__ import annotations

import tempfile
import warnings
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sensing.io.mcap_io import POSE_FIELDS, mcap_summary, read_mcap, write_mcap
from sensing.io.recording import Channel, Recording
from sysid.errors import SoftarmError

T0 = 1_700_000_000_000_000_000


def _seed_files() -> list[bytes]:
    """Small valid files: TF, pose, arrays, JSON; zstd and uncompressed; several chunks."""
    rng = np.random.default_rng(11)
    t = T0 + np.arange(40) * 10_000_000
    q = rng.normal(size=(40, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    pose = np.c_[rng.normal(size=(40, 3)), q]
    rec = Recording({
        "/tf/a": Channel(t, pose, source="/tf", fields=POSE_FIELDS, kind="pose"),
        "/tf/b": Channel(t[::2], pose[::2], source="/tf", fields=POSE_FIELDS, kind="pose"),
        "/p": Channel(t, pose, source="/p", fields=POSE_FIELDS, kind="pose"),
        "/s": Channel(t, rng.normal(size=(40, 3)), source="/s"),
        "/j": Channel(t[:10], rng.normal(size=(10, 2)), source="/j", fields=("a", "b")),
    })
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for comp in ("zstd", "none"):
            p = write_mcap(rec, Path(tmp) / f"{comp}.mcap", layout={"/j": "json"}, compression=comp)
            out.append(p.read_bytes())
    return out


SEEDS = _seed_files()


@st.composite
def damaged(draw) -> bytes:
    data = bytearray(SEEDS[draw(st.integers(0, len(SEEDS) - 1))])
    kind = draw(st.sampled_from(["flip", "truncate", "overwrite", "insert", "garbage", "magic+garbage"]))
    if kind == "flip":
        for _ in range(draw(st.integers(1, 8))):
            i = draw(st.integers(0, len(data) - 1))
            data[i] ^= 1 << draw(st.integers(0, 7))
    elif kind == "truncate":
        data = data[: draw(st.integers(0, len(data)))]
    elif kind == "overwrite":
        i = draw(st.integers(0, len(data) - 1))
        chunk = draw(st.binary(min_size=1, max_size=64))
        data[i:i + len(chunk)] = chunk
    elif kind == "insert":
        i = draw(st.integers(0, len(data)))
        data[i:i] = draw(st.binary(min_size=1, max_size=64))
    elif kind == "garbage":
        data = bytearray(draw(st.binary(min_size=0, max_size=512)))
    else:
        data = bytearray(b"\x89MCAP0\r\n" + draw(st.binary(min_size=0, max_size=512)))
    return bytes(data)


def test_corrupted_bytes_recover_or_raise_softarm_errors(tmp_path):
    path = tmp_path / "fuzz.mcap"

    @settings(max_examples=150, deadline=2000, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(data=damaged())
    def check(data: bytes) -> None:
        path.write_bytes(data)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for fn in (read_mcap, mcap_summary):
                try:
                    fn(path)
                except SoftarmError:
                    pass

    check()
