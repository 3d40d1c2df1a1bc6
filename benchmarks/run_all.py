"""Run every benchmark in this folder, one after the other, each in its own process.

Usage: ``python benchmarks/run_all.py [name ...]`` (default: all).  Each script prints its figures
and the ratio against the baseline it runs in the same process; nothing here asserts a timing.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ORDER = ("simulate", "fit", "actuators", "ingest", "observer", "contact", "sensor", "sensor_sessions", "mismatch", "sensor_clock")


def main(argv: list[str]) -> int:
    names = argv or list(ORDER)
    unknown = [n for n in names if not (HERE / f"{n}.py").is_file()]
    if unknown:
        print(f"unknown benchmark(s): {', '.join(unknown)}; available: {', '.join(ORDER)}", file=sys.stderr)
        return 2
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", MPLBACKEND="Agg")
    failed = []
    for name in names:
        print(f"\n=== benchmarks/{name}.py ===", flush=True)
        t0 = time.perf_counter()
        rc = subprocess.call([sys.executable, str(HERE / f"{name}.py")], env=env)
        print(f"=== {name}: exit {rc}, {time.perf_counter() - t0:.1f} s wall ===", flush=True)
        if rc:
            failed.append(name)
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
