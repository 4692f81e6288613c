"""Where each benchmark's figures go: ``benchmarks/results/<name>.json``, committed.

One file a benchmark, rewritten by each full run: the date, the command, the machine (CPU,
cores, memory, the load when it started, library versions) and the figures, as named
values and as tables. The documentation site renders these files (docs/hooks.py, the
Benchmarks page); nothing copies their figures by hand. A quick run (``run_all.py
--quick``, which sets ``HINTED_BENCH_NO_RECORD``) checks that a benchmark runs and writes
nothing.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import os
import platform
import shlex
import sys
import tempfile
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
NO_RECORD = "HINTED_BENCH_NO_RECORD"
_LOAD_AT_START = os.getloadavg()[0]  # a benchmark imports this module as it starts


def machine() -> dict[str, Any]:
    """The machine the figures come from, and how busy it was as the run began."""
    cpu = "unknown CPU"
    flags: set[str] = set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and cpu == "unknown CPU":
                cpu = line.split(":", 1)[1].strip()
            elif line.startswith("flags") and not flags:
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    mem_gib = None
    with contextlib.suppress(OSError, ValueError, IndexError):
        mem_gib = round(int(Path("/proc/meminfo").read_text().split()[1]) / 2**20, 1)
    versions = {"python": platform.python_version()}
    for mod in ("numpy", "cv2", "rasterio", "zmq", "torch"):
        try:
            versions[mod] = str(__import__(mod).__version__)
        except ImportError:
            versions[mod] = "missing"
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "memory_gib": mem_gib,
        "bfloat16": sorted(flags & {"amx_bf16", "avx512_bf16"}) or "none native",
        "load_average_1min": round(_LOAD_AT_START, 2),
        "platform": platform.platform(),
        "versions": versions,
    }


def cpu_seconds(pid: int) -> float:
    """A process's CPU seconds so far (user and system, its threads included); 0 once gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def table(title: str, columns: list[str], rows: list[list[Any]]) -> dict[str, Any]:
    return {"title": title, "columns": columns, "rows": rows}


def write(name: str, figures: dict[str, Any], tables: list[dict[str, Any]]) -> Path | None:
    """Write ``benchmarks/results/<name>.json`` whole (a temporary file renamed into place),
    unless this is a quick run. The path written, or None."""
    if os.environ.get(NO_RECORD):
        return None
    record = {
        "benchmark": name,
        "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "command": shlex.join(["python", *sys.argv]),
        "machine": machine(),
        "figures": figures,
        "tables": tables,
    }
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / f"{name}.json"
    fd, tmp = tempfile.mkstemp(prefix=f".{name}.", dir=RESULTS)
    with os.fdopen(fd, "w") as fh:
        json.dump(record, fh, indent=1)
        fh.write("\n")
    os.replace(tmp, out)
    print(f"\nfigures written to {out}")
    return out
