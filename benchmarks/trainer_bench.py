"""Trainer benchmark: CPU training images/s per backbone, and time waiting for data.

1. ``Trainer.train_step`` on pre-made 224 x 224 batches (no data wait), for the
   small CNN and GoogLeNet, Hinted Residual head, in one process;
1b. the experiment's own setting, 64 x 64, small CNN, batch 64: the step as it was
   before issue 13 (Adam's per-tensor loop, every figure read each step), as it is
   (fused Adam, figures read at log steps only) and as it is with ``precision="bfloat16"``
   (a bfloat16 autocast on the CPU), in alternating rounds, side by side;
2. the small CNN trained from the stream of one local generator replica
   (``hinted-generator run``, 224 x 224) on the same machine: the fraction of
   step time spent waiting for the next batch.
"""

from __future__ import annotations

import argparse
import math
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import record  # noqa: E402
from benchmarks.record import table  # noqa: E402
from protocols import Batch, BatchHeader, Camera, Pose, SampleInfo, poses_array  # noqa: E402
from trainer.data.stream import LocalSource, StreamSource  # noqa: E402
from trainer.nets.models import ModelConfig  # noqa: E402
from trainer.train import TrainConfig, Trainer, make_optimizer  # noqa: E402


def fixed_batch(n: int, size: int = 224) -> Batch:
    rng = np.random.default_rng(0)
    poses = [
        Pose(
            x=float(500000 + rng.uniform(0, 40000)),
            y=float(5e6 + rng.uniform(0, 40000)),
            altitude=2500.0,
            yaw=float(rng.uniform(-3, 3)),
        )
        for _ in range(n)
    ]
    header = BatchHeader(region="bench", replica="b", sequence=0, batch_size=n,
                         camera=Camera(width=size, height=size), image_shape=(n, size, size, 3),
                         samples=tuple(SampleInfo(scene_id="s", seed=0) for _ in poses))  # fmt: skip
    images = rng.integers(0, 256, size=(n, size, size, 3), dtype=np.uint8)
    return Batch(header, images, poses_array(poses))


def step_rate(backbone: str, batch: int, steps: int, tmp: Path) -> float:
    b = fixed_batch(batch)
    cfg = TrainConfig(
        model=ModelConfig(kind="hinted_residual", backbone=backbone),
        steps=10**9,
        whitening_poses=batch,
        eval_every=0,
    )
    trainer = Trainer(cfg, LocalSource(lambda i: b), tmp / backbone)
    tb = trainer.source.next()
    trainer.train_step(tb)  # warm-up
    t = time.perf_counter()
    for _ in range(steps):
        trainer.train_step(tb)
    return steps * batch / (time.perf_counter() - t)


VARIANTS = ("before", "after", "bf16")


def before_after(rounds: int, steps: int, tmp: Path) -> dict[str, list[float]]:
    """64 x 64 images/s of each variant's step, in alternating rounds in one process."""
    b = fixed_batch(64, 64)
    trainers = {}
    for name in VARIANTS:
        cfg = TrainConfig(
            model=ModelConfig(kind="hinted_residual", backbone="small"),
            steps=10**9,
            whitening_poses=64,
            eval_every=0,
            precision="bfloat16" if name == "bf16" else "auto",
        )
        t = Trainer(cfg, LocalSource(lambda i: b), tmp / f"64-{name}")
        if name == "before":
            t.opt = make_optimizer([*t.model.parameters(), *t.loss.parameters()], cfg.lr, False)
        trainers[name] = (t, t.source.next())
    rates: dict[str, list[float]] = {name: [] for name in VARIANTS}
    for _ in range(rounds):
        for name, (t, tb) in trainers.items():
            for _ in range(3):
                t.train_step(tb)  # warm-up
            start = time.perf_counter()
            for _ in range(steps):
                m = t.train_step(tb)
                if name == "before" and m is not None:
                    _ = {k: float(v) for k, v in m.items()}  # as every step did: .item() each
            rates[name].append(steps * 64 / (time.perf_counter() - start))
    return rates


def stream_wait(steps: int, batch: int, tmp: Path) -> tuple[float, float]:
    src = StreamSource("tcp://127.0.0.1:*", timeout_s=600)
    cmd = [sys.executable, "-m", "generator.cli", "run", "--stream-address", src.endpoint, "--batch-size", str(batch),
           "--reply-address", "", "--log-level", "WARNING"]  # fmt: skip
    gen = subprocess.Popen(cmd)
    try:
        cfg = TrainConfig(
            model=ModelConfig(kind="hinted_residual", backbone="small"),
            steps=10**9,
            whitening_poses=batch,
            eval_every=0,
        )
        trainer = Trainer(cfg, src, tmp / "stream")
        for _ in range(3):
            trainer.train_step(src.next())  # warm-up
        waited, t = 0.0, time.perf_counter()
        for _ in range(steps):
            b = src.next()
            waited += b.wait_s
            trainer.train_step(b)
        total = time.perf_counter() - t
        return waited / total, steps * batch / total
    finally:
        gen.terminate()
        gen.wait(30)
        src.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--tmp", type=Path, default=Path("/tmp/hinted-bench/trainer"))
    ap.add_argument(
        "--parts", default="1,1b,2", help="which parts to run, comma-separated (default: all)"
    )
    args = ap.parse_args()
    parts = set(args.parts.split(","))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, CPU")
    figures: dict[str, Any] = {"steps": args.steps, "torch_threads": torch.get_num_threads()}
    tables: list[dict[str, Any]] = []
    small = math.nan
    if "1" in parts or "2" in parts:  # part 2 reports its rate against part 1's
        small = step_rate("small", 32, args.steps, args.tmp)
    if "1" in parts:
        goog = step_rate("googlenet", 16, max(3, args.steps // 2), args.tmp)
        print("\n1. training step, Hinted Residual head, 224 x 224, pre-made batches")
        print(f"   small CNN, batch 32:  {small:7.1f} images/s")
        print(
            f"   GoogLeNet, batch 16:  {goog:7.1f} images/s   small / GoogLeNet {small / goog:.1f}x"
        )
        figures["small_224_images_per_s"] = round(small, 1)
        figures["googlenet_224_images_per_s"] = round(goog, 1)
        tables.append(
            table(
                "training step, Hinted Residual head, 224 x 224, pre-made batches",
                ["backbone", "batch", "images/s"],
                [["small CNN", 32, round(small, 1)], ["GoogLeNet", 16, round(goog, 1)]],
            )
        )
    if "1b" in parts:
        tables.append(one_b(args, figures))
    if "2" in parts:
        frac, rate = stream_wait(args.steps * 3, 32, args.tmp)
        print(
            "\n2. small CNN fed by one local generator replica (same 2 cores), 224 x 224, batch 32"
        )
        print(
            f"   {rate:.1f} images/s, {100 * frac:.0f} % of step time waiting for data ({rate / small:.2f} of the no-wait rate)"
        )
        figures["streamed_images_per_s"] = round(rate, 1)
        figures["streamed_wait_fraction"] = round(frac, 3)
        figures["streamed_over_premade"] = round(rate / small, 2)
    record.write("trainer_bench", figures, tables)


def one_b(args: argparse.Namespace, figures: dict[str, Any]) -> dict[str, Any]:
    rates = before_after(max(2, args.steps // 2), max(5, args.steps * 2), args.tmp)
    print("\n1b. the experiment's setting: Hinted Residual, small CNN, 64 x 64, batch 64")
    names = {
        "before": "before (Adam loop, figures read every step)",
        "after": "after (fused Adam, figures at log steps)",
        "bf16": "after, --precision bfloat16 (CPU autocast)",
    }
    rows = []
    for name, label in names.items():
        r = rates[name]
        print(f"   {label:44s} best {max(r):7.1f}, median {statistics.median(r):7.1f} images/s")
        rows.append([label, round(max(r), 1), round(statistics.median(r), 1)])
    for name in ("after", "bf16"):
        ratios = [a / b for a, b in zip(rates[name], rates["before"], strict=True)]
        print(
            f"   {name} / before, per round side by side: median {statistics.median(ratios):.2f}x (min {min(ratios):.2f}, max {max(ratios):.2f})"
        )
        figures[f"{name}_over_before_per_round"] = {
            "median": round(statistics.median(ratios), 2),
            "min": round(min(ratios), 2),
            "max": round(max(ratios), 2),
        }
    return table(
        "the experiment's setting: Hinted Residual, small CNN, 64 x 64, batch 64: images/s",
        ["step", "best", "median"],
        rows,
    )


if __name__ == "__main__":
    main()
