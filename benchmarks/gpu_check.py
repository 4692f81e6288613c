"""The prepared GPU run: one script, at most about 8 minutes on one GPU, one table.

    python benchmarks/gpu_check.py                 # on a GPU machine (16 cores: 14 generators)
    python benchmarks/gpu_check.py --smoke         # the same path on the CPU, under a minute

It measures, in order:

1. GoogLeNet training images/s at batch 64, bf16 autocast, channels-last, on synthetic
   tensors (a pre-made batch: no data wait);
2. the same fed through the stream by N local generator processes (N = cores - 2 by
   default, the default filter), with the fraction of step time spent waiting for data,
   and the generators' busy cores meanwhile: what one generator core delivers, and so how
   many it would take to feed 8 such GPUs;
3. PoseNet2 and Hinted Residual trained for equal wall-clock shares of the time left
   (``--budget-minutes`` in all) at 224 x 224 on the built-in synthetic region, fed by
   the same generators, then evaluated beside the mean pose (``hinted-farm up``).

The table goes to stdout and, with ``--out``, to ``OUT/gpu_check.md`` with the machine's
description; a run on a GPU also writes ``benchmarks/results/gpu_check.json``. ``--smoke`` swaps in the small CNN, 32 x 32 crops, a 512 px synthetic region,
one generator and seconds of training: it checks the path, it measures nothing.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import socket
import sys
import time
from pathlib import Path
from unittest import mock

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import record  # noqa: E402


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def synthetic_rate(backbone: str, batch: int, size: int, steps: int, tmp: Path) -> float:
    """Training images/s on one pre-made batch (bf16 and channels-last on CUDA: the Trainer's)."""
    import torch

    from benchmarks.trainer_bench import fixed_batch
    from trainer.data.stream import LocalSource
    from trainer.nets.models import ModelConfig
    from trainer.train import TrainConfig, Trainer

    b = fixed_batch(batch, size)
    cfg = TrainConfig(
        model=ModelConfig(kind="hinted_residual", backbone=backbone),  # type: ignore[arg-type]
        steps=10**9,
        whitening_poses=batch,
        eval_every=0,
    )
    trainer = Trainer(cfg, LocalSource(lambda i: b), tmp / "synthetic")
    tb = trainer.source.next()
    for _ in range(3):
        trainer.train_step(tb)  # warm-up: cuDNN autotuning, allocator
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(steps):
        trainer.train_step(tb)
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    return steps * batch / (time.perf_counter() - t)


def stream_rate(
    backbone: str, batch: int, size: int, seconds: float, n_gen: int, gen_args: list[str], tmp: Path
) -> tuple[float, float, float]:
    """(images/s, fraction of step time waiting, the generators' busy cores) trained from
    ``n_gen`` local generators (the default filter)."""
    from orchestration.processes import spawn_generators, stop
    from trainer.data.stream import StreamSource
    from trainer.nets.models import ModelConfig
    from trainer.train import TrainConfig, Trainer

    src = StreamSource("tcp://127.0.0.1:*", timeout_s=600)
    args = [f"--width={size}", f"--height={size}", f"--batch-size={batch}", *gen_args]
    procs = spawn_generators(n_gen, src.endpoint, "", args, log_dir=tmp / "logs")
    try:
        cfg = TrainConfig(
            model=ModelConfig(kind="hinted_residual", backbone=backbone),  # type: ignore[arg-type]
            steps=10**9,
            whitening_poses=batch,
            eval_every=0,
        )
        trainer = Trainer(cfg, src, tmp / "stream")
        for _ in range(3):
            trainer.train_step(src.next())  # warm-up; the generators fill their queues
        cpu0 = sum(record.cpu_seconds(p.pid) for p in procs)
        waited, seen, t = 0.0, 0, time.perf_counter()
        while time.perf_counter() - t < seconds:
            b = src.next()
            waited += b.wait_s
            seen += len(b.poses)
            trainer.train_step(b)
        total = time.perf_counter() - t
        busy = (sum(record.cpu_seconds(p.pid) for p in procs) - cpu0) / total
        return seen / total, waited / total, busy
    finally:
        stop(procs)
        src.close()


def machine() -> str:
    import torch

    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU (CPU)"
    return (
        f"{gpu}; {os.cpu_count()} cores; {platform.platform()}; Python "
        f"{platform.python_version()}; torch {torch.__version__}"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="the same path on the CPU, in seconds")
    ap.add_argument("--budget-minutes", type=float, default=5.0, help="step 3's training, in all")
    ap.add_argument("--generators", type=int, default=None, help="default: cores - 2")
    ap.add_argument("--out", type=Path, default=None, help="write gpu_check.md and the runs here")
    ap.add_argument("--tmp", type=Path, default=Path("/tmp/hinted-gpu-check"))
    args = ap.parse_args(argv)
    import torch

    smoke = args.smoke
    if not smoke and not torch.cuda.is_available():
        print("gpu_check: no CUDA device here; run it on a GPU machine, or --smoke on a CPU",
              file=sys.stderr)  # fmt: skip
        return 2
    backbone, size, batch = ("small", 32, 8) if smoke else ("googlenet", 224, 64)
    n_gen = args.generators or (1 if smoke else max(1, (os.cpu_count() or 4) - 2))
    tmp = args.out or args.tmp
    tmp.mkdir(parents=True, exist_ok=True)
    cache = tmp / "cache"
    # for the generators it starts (they read the environment); put back on return, so a
    # caller in the same process (the test suite) does not inherit them
    env = {
        "HINTED_CACHE_DIR": str(cache),  # the generators' region, built once
        "HINTED_SYNTHETIC_SIZE": "512" if smoke else "4096",
        **({"HINTED_ALTITUDE": "300,400"} if smoke else {}),  # fits the small region
    }
    with mock.patch.dict(os.environ, env):  # restores the environment as it was
        return _check(args, smoke, tmp, backbone, size, batch, n_gen)


def _check(
    args: argparse.Namespace,
    smoke: bool,
    tmp: Path,
    backbone: str,
    size: int,
    batch: int,
    n_gen: int,
) -> int:
    gen_args: list[str] = []
    rows: list[tuple[str, str]] = []
    t0 = time.perf_counter()

    rate = synthetic_rate(backbone, batch, size, 5 if smoke else 60, tmp)
    rows.append(
        (f"1. {backbone}, batch {batch}, {size} px, synthetic tensors", f"{rate:,.0f} images/s")
    )
    print(rows[-1], flush=True)

    srate, wait, busy = stream_rate(backbone, batch, size, 5 if smoke else 45, n_gen, gen_args, tmp)
    rows.append((
        f"2. the same through the stream, {n_gen} local generators",
        f"{srate:,.0f} images/s, {100 * wait:.0f} % of step time waiting ({srate / rate:.2f} of 1.)",
    ))  # fmt: skip
    # what one generator core renders and sends, from what they did while feeding step 2
    per_core = srate / busy if busy > 0 else float("nan")
    rows.append((
        "2b. the generators meanwhile",
        f"{busy:.2f} of their {n_gen} cores busy ({100 * busy / n_gen:.0f} %): "
        f"{per_core:,.0f} images/s a busy generator core",
    ))  # fmt: skip
    need = 8 * rate / per_core if per_core > 0 else float("nan")
    rows.append((
        "2c. to feed 8 such GPUs at step 1's rate",
        f"{8 * rate:,.0f} images/s: about {need:,.0f} generator cores at 2b's rate "
        f"({math.ceil(need / 8) if need == need else '?'} a GPU; this host has {os.cpu_count()}), "
        "and each rank receiving its GPU's share (benchmarks/stream_bench.py: one rank's ceiling)",
    ))  # fmt: skip
    for row in rows[-3:]:
        print(row, flush=True)
    figures: dict[str, object] = {
        "backbone": backbone, "batch": batch, "size": size, "generators": n_gen,
        "synthetic_images_per_s": round(rate, 1), "stream_images_per_s": round(srate, 1),
        "stream_wait_fraction": round(wait, 3), "generator_busy_cores": round(busy, 2),
        "images_per_s_per_generator_core": round(per_core, 1),
        "generator_cores_for_8_gpus": round(need, 1),
    }  # fmt: skip

    from orchestration.farm import main as farm

    spent = (time.perf_counter() - t0) / 60
    minutes = 0.05 if smoke else max(0.5, (args.budget_minutes - spent) / 2)
    port = _port()
    farm_args = [
        "up", f"--generators={n_gen}", f"--minutes={minutes:.2f}", f"--out={tmp / 'farm'}",
        f"--backbone={backbone}", f"--size={size}", f"--batch-size={batch}",
        f"--eval-count={32 if smoke else 1000}", "--lr=1e-4",
        f"--stream-address=tcp://127.0.0.1:{port}", f"--eval-address=tcp://127.0.0.1:{port + 1}",
    ]  # fmt: skip
    rc = farm(farm_args)
    if rc != 0:
        print(
            f"gpu_check: the training farm failed (status {rc}); see {tmp / 'farm'}",
            file=sys.stderr,
        )
        return rc
    for r in json.loads((tmp / "farm" / "eval" / "results.json").read_text()):
        m = r["median"]
        trained = (
            "no training" if r["name"].startswith("mean pose") else f"{minutes:.1f} min of training"
        )
        rows.append((
            f"3. {r['name']}, {trained}",
            f"{m['lateral_m']:.0f} m, {m['heading_deg']:.1f} deg, {m['altitude_m']:.0f} m "
            f"(median lateral, heading, altitude)",
        ))  # fmt: skip

    table = [
        f"gpu_check {'(smoke: checks the path, measures nothing) ' if smoke else ''}"
        f"{time.strftime('%Y-%m-%d %H:%M')}, {machine()}, {(time.perf_counter() - t0) / 60:.1f} min",
        "",
        "| measure | result |",
        "|---|---|",
        *(f"| {a} | {b} |" for a, b in rows),
    ]
    print("\n".join(table))
    if args.out:
        (args.out / "gpu_check.md").write_text("\n".join(table) + "\n")
    if not smoke:  # the figures beside the other benchmarks' (benchmarks/results/)
        import torch

        figures["gpu"] = torch.cuda.get_device_name(0)
        record.write("gpu_check", figures, [record.table("gpu_check", ["measure", "result"],
                                                          [list(r) for r in rows])])  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
