"""The stream's ceiling per trainer rank: pre-rendered 224 x 224 batches from N local senders
into one rank's receive path, rendering left out.

    python benchmarks/stream_bench.py                       # about 3 minutes
    python benchmarks/stream_bench.py --senders 1 2 4 --seconds 6 --rounds 3

Each sender process encodes one batch of 64 random 224 x 224 crops as a generator replica
would (``encode_batch``) and pushes it again and again without copying, as fast as the
rank takes them. The rank is the trainer's own ``StreamSource`` (its receive thread
decodes every frame, checks its camera and makes the batch's tensors) and a main thread
that takes batches with ``next()`` and does nothing else, so what it measures is what the
receive path can deliver to a step. For each transport (tcp on loopback, ZeroMQ's ipc), each
way of making the tensors (``trainer.data.stream.RECEIVE``: ``copy``, the path before issue 37;
``view``, the message's own memory) and each number of senders, over ``--seconds`` after a
warm-up, in alternating rounds:

- crops/s and GB/s delivered to ``next()``;
- the CPU, in cores, of the receive thread (decoding, the tensors, the queue), of the
  process's other threads (ZeroMQ's I/O thread, which reads the socket) and of the main
  thread, each from its own CPU clock over the same window.

The rank's process and the senders share this machine's cores (the senders take what
they need to send as fast as the rank takes), so the ceiling found is this machine's
loopback with its cores shared, not the socket's alone.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import record  # noqa: E402

SIZE = 224
BATCH = 64
CROP_BYTES = SIZE * SIZE * 3


def child_sender(addr: str, index: int, rate: float) -> None:
    """Push one encoded batch to ``addr`` until stopped (SIGTERM): as fast as it is taken, or
    ``rate`` batches a second."""
    import zmq

    from protocols import BatchHeader, Camera, Pose, SampleInfo, encode_batch, poses_array

    poses = [Pose(x=1.0, y=2.0, altitude=2500.0, yaw=0.0)] * BATCH
    header = BatchHeader(
        region="bench",
        replica=f"sender-{index}",
        sequence=0,
        batch_size=BATCH,
        camera=Camera(),
        image_shape=(BATCH, SIZE, SIZE, 3),
        samples=tuple(SampleInfo(scene_id="s", seed=i) for i in range(BATCH)),
    )
    rng = np.random.default_rng(index)
    images = rng.integers(0, 256, size=(BATCH, SIZE, SIZE, 3), dtype=np.uint8)
    parts = encode_batch(header, images, poses_array(poses))
    ctx = zmq.Context()
    sock = ctx.socket(zmq.PUSH)
    sock.setsockopt(zmq.SNDHWM, 4)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(addr)
    try:
        due = time.perf_counter()
        while True:
            sock.send_multipart(parts, copy=False)
            if rate > 0:
                due += 1.0 / rate
                time.sleep(max(0.0, due - time.perf_counter()))
    finally:
        sock.close(0)
        ctx.term()


def _thread_cpu(thread: threading.Thread) -> float:
    assert thread.ident is not None
    return time.clock_gettime(time.pthread_getcpuclockid(thread.ident))


def measure(
    transport: str, receive: str, senders: int, seconds: float, paced: float = 0.0
) -> dict[str, float]:
    """One configuration: what the rank received in ``seconds`` after a warm-up, the senders
    unpaced or, with ``paced``, sending that many crops a second together."""
    from trainer.data.stream import StreamSource

    addr = (
        "tcp://127.0.0.1:0"
        if transport == "tcp"
        else f"ipc:///tmp/hinted-stream-bench-{os.getpid()}.ipc"
    )
    src = StreamSource(addr, receive=receive, timeout_s=60.0)
    src.accept_first_camera()
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                __file__,
                "--child",
                src.endpoint,
                str(i),
                str(paced / BATCH / senders),
            ]
        )
        for i in range(senders)
    ]
    try:
        warm_until = time.perf_counter() + 1.0
        while time.perf_counter() < warm_until:  # every sender connected and sending
            src.next()
        received = src.received
        main = threading.main_thread()
        t0, p0 = time.perf_counter(), time.process_time()
        r0, m0 = _thread_cpu(src._thread), _thread_cpu(main)
        n = 0
        while time.perf_counter() - t0 < seconds:
            src.next()
            n += 1
        wall = time.perf_counter() - t0
        recv_cpu = _thread_cpu(src._thread) - r0
        main_cpu = _thread_cpu(main) - m0
        other_cpu = time.process_time() - p0 - recv_cpu - main_cpu
        if src.rejected:
            raise SystemExit(f"frames were rejected: {dict(src.rejected)}")
        assert src.received >= received
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(30)
        src.close()
    crops = n * BATCH / wall
    return {
        "crops_per_s": crops,
        "gb_per_s": crops * CROP_BYTES / 1e9,
        "receive_thread_cores": recv_cpu / wall,
        "io_threads_cores": max(other_cpu, 0.0) / wall,
        "main_thread_cores": main_cpu / wall,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--senders", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--transports", nargs="+", default=["tcp", "ipc"], choices=["tcp", "ipc"])
    ap.add_argument("--receive", nargs="+", default=["copy", "view"], choices=["copy", "view"])
    ap.add_argument(
        "--paced", type=float, default=10_000.0,
        help="also measure each transport and receive path with the senders together sending "
        "this many crops/s (2 senders): what the receive path costs at that rate (0: not)",
    )  # fmt: skip
    ap.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child_sender(args.child[0], int(args.child[1]), float(args.child[2]))

    import logging

    logging.basicConfig(level=logging.ERROR)  # a sender's disconnect at the end is expected
    configs = [(t, r, n) for t in args.transports for r in args.receive for n in args.senders]
    runs: dict[tuple[str, str, int], list[dict[str, float]]] = {c: [] for c in configs}
    for i in range(args.rounds):
        for c in configs:
            m = measure(*c, args.seconds)
            runs[c].append(m)
            print(
                f"round {i + 1}: {c[0]}, {c[1]}, {c[2]} sender(s): {m['crops_per_s']:,.0f} "
                f"crops/s, {m['gb_per_s']:.2f} GB/s, receive thread "
                f"{m['receive_thread_cores']:.2f} cores, I/O {m['io_threads_cores']:.2f}",
                flush=True,
            )

    paced_configs = [(t, r, 2) for t in args.transports for r in args.receive] if args.paced else []
    paced: dict[tuple[str, str, int], list[dict[str, float]]] = {c: [] for c in paced_configs}
    for i in range(args.rounds):
        for c in paced_configs:
            m = measure(*c, args.seconds, paced=args.paced)
            paced[c].append(m)
            print(
                f"round {i + 1}, paced at {args.paced:,.0f} crops/s: {c[0]}, {c[1]}: "
                f"{m['crops_per_s']:,.0f} crops/s, receive thread {m['receive_thread_cores']:.2f}"
                f" cores, I/O {m['io_threads_cores']:.2f}",
                flush=True,
            )

    def med(c: tuple[str, str, int], key: str) -> float:
        return statistics.median(m[key] for m in runs[c])

    rows: list[list[Any]] = []
    for c in configs:
        base = (c[0], "copy", c[2])
        ratio = [
            a["crops_per_s"] / b["crops_per_s"] for a, b in zip(runs[c], runs[base], strict=True)
        ] if base in runs else [float("nan")]  # fmt: skip
        rows.append([
            c[0], c[1], c[2],
            round(max(m["crops_per_s"] for m in runs[c])), round(med(c, "crops_per_s")),
            round(med(c, "gb_per_s"), 2), round(statistics.median(ratio), 2),
            round(med(c, "receive_thread_cores"), 2), round(med(c, "io_threads_cores"), 2),
            round(med(c, "main_thread_cores"), 2),
        ])  # fmt: skip
    columns = [
        "transport", "receive", "senders", "crops/s best", "crops/s median", "GB/s median",
        "/ copy, per round", "receive thread (cores)", "I/O threads (cores)", "main (cores)",
    ]  # fmt: skip
    print("\n| " + " | ".join(columns) + " |")
    for row in rows:
        print("| " + " | ".join(f"{v:,}" if isinstance(v, int) else str(v) for v in row) + " |")
    best = max(configs, key=lambda c: med(c, "crops_per_s"))
    figures = {
        "rounds": args.rounds,
        "seconds_per_measure": args.seconds,
        "crop": f"{SIZE} x {SIZE} x 3 uint8, batches of {BATCH}",
        "ceiling_crops_per_s_median": round(med(best, "crops_per_s")),
        "ceiling_gb_per_s_median": round(med(best, "gb_per_s"), 2),
        "ceiling_reached_by": f"{best[0]}, {best[1]}, {best[2]} sender(s)",
        "ceiling_receive_thread_cores": round(med(best, "receive_thread_cores"), 2),
    }
    title = f"one rank's receive path, pre-rendered {SIZE} x {SIZE} batches of {BATCH}"
    tables = [record.table(title, columns, rows)]
    if paced_configs:
        prow = []
        for c in paced_configs:
            ms = paced[c]
            path = [m["receive_thread_cores"] + m["io_threads_cores"] for m in ms]
            prow.append([
                c[0], c[1], round(statistics.median(m["crops_per_s"] for m in ms)),
                round(statistics.median(m["receive_thread_cores"] for m in ms), 3),
                round(statistics.median(m["io_threads_cores"] for m in ms), 3),
                round(statistics.median(path), 3),
            ])  # fmt: skip
            figures[f"paced_{c[0]}_{c[1]}_receive_path_cores"] = prow[-1][-1]
        pcols = ["transport", "receive", "crops/s delivered", "receive thread (cores)",
                 "I/O threads (cores)", "receive path (cores)"]  # fmt: skip
        ptitle = f"the same, the 2 senders paced at {args.paced:,.0f} crops/s together"
        print("\n| " + " | ".join(pcols) + " |")
        for row in prow:
            print("| " + " | ".join(str(v) for v in row) + " |")
        tables.append(record.table(ptitle, pcols, prow))
    record.write("stream_bench", figures, tables)


if __name__ == "__main__":
    main()
