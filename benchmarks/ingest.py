"""MCAP ingest speed and memory: softarm's ``read_mcap`` against the plain mcap ROS 2 decoding loop.

A generated recording (default 10 minutes) is written to a temporary MCAP file:

* ``/tf``: one ``tf2_msgs/msg/TFMessage`` per stamp at 120 Hz, 6 transforms each;
* 12 sensor topics ``/sensors/s00`` ... ``/sensors/s11``: ``std_msgs/msg/Float64MultiArray`` of one
  value at 100 Hz;
* 5 command topics ``/commands/u0`` ... ``/commands/u4``: ``Float64MultiArray`` of one value at
  66.7 Hz.

Both sides read the same file in the same process:

* baseline: ``make_reader(f, decoder_factories=[DecoderFactory()])`` iterating
  ``iter_decoded_messages`` (messages decoded, nothing kept);
* softarm: ``read_mcap(path)`` (decoding and the complete :class:`~sensing.io.recording.Recording`).

Printed: messages/s and MB/s (uncompressed message payload) of each, the time ratio softarm /
baseline (target <= 1.5), and the tracemalloc peak of ``read_mcap`` against the uncompressed
payload (target <= 3x).  Timing runs and the memory run are separate (tracemalloc slows Python).

Run: ``python benchmarks/ingest.py [--minutes 10] [--repeat 3]``.
"""

from __future__ import annotations

import argparse
import gc
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from sensing.io.mcap_io import POSE_FIELDS, McapRecordingWriter, read_mcap
from sensing.io.recording import Channel

T0_NS = 1_700_000_000_000_000_000


def _stamps(rate_hz: float, minutes: float) -> np.ndarray:
    n = int(minutes * 60 * rate_hz)
    return T0_NS + np.round(np.arange(n) * (1e9 / rate_hz)).astype(np.int64)


def make_recording(path: Path, minutes: float, seed: int = 0) -> dict[str, float]:
    """Write the benchmark file; returns message counts, write time [s] and uncompressed payload [bytes]."""
    rng = np.random.default_rng(seed)
    counts: dict[str, float] = {"tf": 0, "sensors": 0, "commands": 0}
    t_start = time.perf_counter()
    with McapRecordingWriter(path, force=True) as w:
        t = _stamps(120.0, minutes)
        frames = {}
        for j in range(6):
            q = rng.normal(size=(t.size, 4))
            q /= np.linalg.norm(q, axis=1, keepdims=True)
            pose = np.concatenate([rng.normal(scale=0.1, size=(t.size, 3)), q], axis=1)
            frames[f"seg{j}"] = Channel(t, pose, unit="m", source="/tf", fields=POSE_FIELDS, kind="pose")
        w.write_transforms("/tf", frames, parents={f"seg{j}": ("base" if j == 0 else f"seg{j - 1}")
                                                   for j in range(6)})
        counts["tf"] = t.size
        ts = _stamps(100.0, minutes)
        for i in range(12):
            w.write_samples(f"/sensors/s{i:02d}", ts, rng.normal(size=(ts.size, 1)), fields=("r",), unit="ohm")
            counts["sensors"] += ts.size
        tc = _stamps(66.7, minutes)
        for i in range(5):
            w.write_samples(f"/commands/u{i}", tc, rng.uniform(0, 100, size=(tc.size, 1)), fields=("p",),
                            unit="kPa", kind="command")
            counts["commands"] += tc.size
    counts["write_s"] = time.perf_counter() - t_start
    counts["payload_bytes"] = payload_bytes(path)
    counts["messages"] = counts["tf"] + counts["sensors"] + counts["commands"]
    return counts


def payload_bytes(path: Path) -> int:
    """Sum of the message data lengths (the uncompressed payload) [bytes]."""
    from mcap.reader import make_reader

    total = 0
    with open(path, "rb") as f:
        for _schema, _channel, message in make_reader(f).iter_messages(log_time_order=False):
            total += len(message.data)
    return total


def plain_loop(path: Path) -> int:
    """The mcap ROS 2 decoding loop; returns the number of messages decoded."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    n = 0
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _item in reader.iter_decoded_messages():
            n += 1
    return n


def softarm_ingest(path: Path) -> int:
    rec = read_mcap(path)
    return int(rec.metadata["message_count"])


def _best(fn, path: Path, repeat: int) -> tuple[float, int]:
    times = []
    n = 0
    for _ in range(repeat):
        gc.collect()
        t0 = time.perf_counter()
        n = fn(path)
        times.append(time.perf_counter() - t0)
    return min(times), n


def main(argv: list[str] | None = None) -> dict[str, float]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="recording length [min]")
    ap.add_argument("--repeat", type=int, default=1, help="timing repetitions (best is reported)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        info = make_recording(path, args.minutes)
        t_write = info["write_s"]
        size = path.stat().st_size
        mb = info["payload_bytes"] / 1e6
        print(f"recording: {args.minutes:g} min, {info['messages']} messages "
              f"(tf {info['tf']}, sensors {info['sensors']}, commands {info['commands']}), "
              f"payload {mb:.1f} MB uncompressed, file {size / 1e6:.1f} MB (zstd)")
        print(f"McapRecordingWriter   : {t_write:8.2f} s  {info['messages'] / t_write:12,.0f} msg/s  (writing)")
        t_soft, n_soft = _best(softarm_ingest, path, args.repeat)
        t_base, n_base = _best(plain_loop, path, args.repeat)
        if n_soft != n_base:
            raise SystemExit(f"message counts differ: softarm {n_soft}, plain loop {n_base}")
        gc.collect()
        tracemalloc.start()
        read_mcap(path)
        _cur, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    ratio = t_soft / t_base
    mem = peak / info["payload_bytes"]
    print(f"plain mcap ROS 2 loop : {t_base:8.2f} s  {n_base / t_base:12,.0f} msg/s  {mb / t_base:8.1f} MB/s")
    print(f"softarm read_mcap     : {t_soft:8.2f} s  {n_soft / t_soft:12,.0f} msg/s  {mb / t_soft:8.1f} MB/s")
    print(f"time ratio softarm / plain loop: {ratio:.3f}  (target <= 1.5)")
    print(f"peak memory (tracemalloc) of read_mcap: {peak / 1e6:.1f} MB = {mem:.2f} x payload  (target <= 3)")
    return {"t_plain_s": t_base, "t_softarm_s": t_soft, "ratio": ratio, "peak_over_payload": mem,
            "messages": float(n_soft), "payload_MB": mb}


if __name__ == "__main__":
    main()
