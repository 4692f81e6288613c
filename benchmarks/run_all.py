"""Run every benchmark in one go and print what machine the numbers come from.

    python benchmarks/run_all.py            # the full runs (several minutes)
    python benchmarks/run_all.py --quick    # fewer rounds: checks that each runs, not a measurement

Each benchmark compares its pipelines side by side in one process run and
prints the ratios (see benchmarks/README.md): the renderer against the naive
rasterio pipeline (crops/s per core, memory of two processes sharing a scene),
the generator service (stream throughput, receive rate, REST preview latency),
one trainer rank's receive path (its ceiling from local senders, tcp and ipc), and the
trainer (step throughput, and the fraction of step time spent waiting
for data from a local replica). Nothing else should run meanwhile: these
machines are shared, and a second job halves every rate.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
BENCHES: dict[str, tuple[list[str], list[str]]] = {
    # name: (full arguments, quick arguments)
    "render_bench.py": (
        [],
        ["--size", "4096", "--crops", "300", "--naive-crops", "20", "--rounds", "2"],
    ),
    "service_bench.py": ([], ["--batches", "6", "--requests", "60"]),
    "stream_bench.py": ([], ["--rounds", "1", "--seconds", "0.5", "--senders", "1"]),
    "trainer_bench.py": ([], ["--steps", "3"]),
    "match_scale.py": ([], ["--sides", "928", "--templates", "1", "--queries", "1"]),
}


def machine() -> str:
    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = ""
    try:
        kb = int(Path("/proc/meminfo").read_text().split()[1])
        mem = f", {kb / 2**20:.0f} GiB"
    except (OSError, ValueError, IndexError):
        pass
    import numpy

    versions = [f"Python {platform.python_version()}", f"numpy {numpy.__version__}"]
    for mod in ("cv2", "rasterio", "zmq", "torch"):
        try:
            versions.append(f"{mod} {__import__(mod).__version__}")
        except ImportError:
            versions.append(f"{mod} missing")
    return f"{cpu}, {os.cpu_count()} cores{mem}; {platform.platform()}; {', '.join(versions)}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a smoke run, not a measurement")
    ap.add_argument("--only", nargs="+", choices=sorted(BENCHES), help="run only these")
    args = ap.parse_args()
    print(f"{time.strftime('%Y-%m-%d %H:%M')}  {machine()}", flush=True)
    failed = []
    for name, (full, quick) in BENCHES.items():
        if args.only and name not in args.only:
            continue
        print(f"\n=== {name} {'(quick)' if args.quick else ''}", flush=True)
        t = time.perf_counter()
        # a quick run checks that each runs; it writes no figures (benchmarks/record.py)
        env = {**os.environ, **({"HINTED_BENCH_NO_RECORD": "1"} if args.quick else {})}
        cmd = [sys.executable, str(HERE / name), *(quick if args.quick else full)]
        rc = subprocess.call(cmd, env=env)
        print(f"=== {name}: exit {rc}, {time.perf_counter() - t:.0f} s", flush=True)
        if rc != 0:
            failed.append(name)
    if failed:
        print(f"\nfailed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
