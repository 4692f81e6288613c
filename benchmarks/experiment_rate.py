"""The experiment's own setting, end to end: training images/s of ``hinted-train`` with its
local generators on the same cores (OSCD Pisa, 64 x 64, small CNN, batch 64, Hinted
Residual, 2 generators), for the step's arithmetic (float32, bfloat16 autocast) and torch's
intra-op threads, in alternating rounds in one run.

Each round starts one ``hinted-train`` per variant, trains ``--steps`` steps with no
evaluation, and reads the rate of its log lines after the first ``--skip`` steps (start-up
and the whitening fit excluded). The variants take turns, so that a change in the shared
machine's load falls on all of them alike.

    python benchmarks/experiment_rate.py --rounds 2 --steps 800
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import record  # noqa: E402

TILES = ROOT.parent / "shared" / "data" / "sentinel2-oscd"
# (label, precision, threads); threads None: torch's default, one per core
VARIANTS = (
    ("float32, default threads", "float32", None),
    ("bfloat16, default threads", "bfloat16", None),
    ("bfloat16, 1 thread", "bfloat16", 1),
)
RATE = re.compile(r"step (\d+)[/,].* images_per_s=([0-9.]+)")


def one_run(precision: str, threads: int | None, steps: int, skip: int, tmp: Path) -> float:
    out = tmp / "run"
    shutil.rmtree(out, ignore_errors=True)
    gen = [f"--generator-arg={a}" for a in (
        f"--tiles={TILES}", "--region=pisa", "--width=64", "--height=64", "--batch-size=64",
        "--altitude", "300", "600",
    )]  # fmt: skip
    cmd = [sys.executable, "-m", "orchestration.train_cli", "--out", str(out), "--kind", "hinted_residual",
           "--backbone", "small", "--steps", str(steps), "--lr", "3e-4", "--precision", precision,
           "--eval-every", "0", "--log-every", "100", "--checkpoint-every", str(steps),
           "--generators", "2", *gen]  # fmt: skip
    env = dict(os.environ)
    if threads is not None:
        env["HINTED_TRAINER_THREADS"] = str(threads)
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1800)
    if p.returncode != 0:
        raise SystemExit(f"hinted-train failed ({p.returncode}):\n{p.stderr[-3000:]}")
    rates = [float(r) for s, r in RATE.findall(p.stderr) if int(s) > skip]
    if not rates:
        raise SystemExit(f"no rates after step {skip} in the log:\n{p.stderr[-3000:]}")
    return statistics.median(rates)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--steps", type=int, default=800)
    ap.add_argument("--skip", type=int, default=100, help="steps left out of the rate")
    args = ap.parse_args()
    if not TILES.is_dir():
        raise SystemExit(f"{TILES}: the OSCD samples are missing (../shared/data, see its README)")
    rates: dict[str, list[float]] = {label: [] for label, _, _ in VARIANTS}
    with tempfile.TemporaryDirectory(prefix="hinted-rate-") as tmp:
        for i in range(args.rounds):
            for label, precision, threads in VARIANTS:
                rate = one_run(precision, threads, args.steps, args.skip, Path(tmp))
                rates[label].append(rate)
                print(f"round {i + 1}: {label}: {rate:.0f} images/s", flush=True)
    base = rates[VARIANTS[0][0]]
    print(f"\n{os.cpu_count()} cores; median over each run's log intervals, then over rounds")
    print("| variant | images/s, each round | median | / float32, side by side |")
    print("|---|---|---:|---:|")
    rows = []
    for label, r in rates.items():
        ratios = [a / b for a, b in zip(r, base, strict=True)]
        each = ", ".join(f"{x:,.0f}" for x in r)
        rows.append([label, each, round(statistics.median(r)), round(statistics.median(ratios), 2)])
        print(f"| {label} | {each} | {rows[-1][2]:,} | {rows[-1][3]:.2f}x |")
    figures = {"rounds": args.rounds, "steps": args.steps, "skipped_steps": args.skip}
    figures |= {f"{p}_{t or 'default'}_threads_over_float32": row[3]
                for (_, p, t), row in zip(VARIANTS, rows, strict=True)}  # fmt: skip
    columns = ["variant", "images/s, each round", "median", "/ float32, side by side"]
    title = "hinted-train with 2 local generators, OSCD Pisa, 64 x 64, small CNN: images/s"
    record.write("experiment_rate", figures, [record.table(title, columns, rows)])


if __name__ == "__main__":
    main()
