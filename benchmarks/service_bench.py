"""Generator service benchmark: stream crops/s per replica core, receive GB/s, preview latency.

Run on demand (``make bench``). Measured side by side in one run:

1. one replica process pinned to one core renders 224 x 224 batches of 64 from
   the synthetic region at 2-3 km and pushes them over tcp loopback to a
   receiver (this process, on the other core) that decodes every frame; the
   same replica first renders the same number of batches with no socket, so the
   ratio is the stream's overhead;
2. a sender pushes one pre-rendered batch again and again (zero-copy) and the
   receiver decodes them: bytes per second over tcp loopback and over ipc;
3. ``hinted-generator preview`` under uvicorn with one worker on 127.0.0.1,
   asked for 224 x 224 PNG crops of random valid poses one after another:
   p50 and p99 latency and requests per second, against the same crops
   rendered and PNG-encoded in this process (the floor).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import zmq

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import record  # noqa: E402
from benchmarks.record import table  # noqa: E402
from generator.render.context import RenderContext  # noqa: E402
from protocols import decode_batch  # noqa: E402

ROUNDS = 3
CACHE = Path(os.environ.get("HINTED_BENCH_DIR", "/tmp/hinted-bench")) / "cache"


def child_replica(addr: str, batches: int) -> None:
    import cv2

    from generator.scenes.cache import SceneCache
    from generator.scenes.synthetic import synthetic_region
    from generator.serve.batches import BatchMaker, batch_seeds
    from generator.serve.stream import SampleStream, SocketOptions
    from protocols import Camera, Split

    cv2.setNumThreads(1)
    region = synthetic_region(cache=SceneCache(CACHE))
    maker = BatchMaker(region, RenderContext(Camera(), (2000.0, 3000.0)), split=Split.train)
    buf = np.empty((64, 224, 224, 3), np.uint8)
    maker.batch(batch_seeds(1, "warm", 0, 64), buf, replica="warm", sequence=0)  # map pages
    offline, streamed, blocked = [], [], 0.0
    ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
    for r in range(ROUNDS):
        t = time.perf_counter()
        for i in range(batches):
            maker.batch(batch_seeds(r, "offline", i, 64), buf, replica="offline", sequence=i)
        offline.append(batches * 64 / (time.perf_counter() - t))
        stream = SampleStream(
            maker, SocketOptions(addr), batch_size=64, replica=f"bench-{r}", max_batches=batches
        )
        t = time.perf_counter()
        stream.run()
        streamed.append(batches * 64 / (time.perf_counter() - t))
        blocked += stream.stats.blocked_s
    ctx.term()  # waits until the last batches are out
    print(json.dumps({"offline": offline, "streamed": streamed, "blocked_s": blocked}))


def child_blaster(addr: str, batches: int) -> None:
    from protocols import BatchHeader, Camera, Pose, SampleInfo, encode_batch, poses_array

    poses = [Pose(x=1.0, y=2.0, altitude=2500.0, yaw=0.0)] * 64
    header = BatchHeader(
        region="bench",
        replica="blaster",
        sequence=0,
        batch_size=64,
        camera=Camera(),
        image_shape=(64, 224, 224, 3),
        samples=tuple(SampleInfo(scene_id="s", seed=0) for _ in poses),
    )
    images = np.random.default_rng(0).integers(0, 256, size=(64, 224, 224, 3), dtype=np.uint8)
    parts = encode_batch(header, images, poses_array(poses))
    ctx = zmq.Context()
    sock = ctx.socket(zmq.PUSH)
    sock.setsockopt(zmq.SNDHWM, 4)
    sock.connect(addr)
    for _ in range(batches):
        sock.send_multipart(parts, copy=False)
    sock.close(linger=60_000)
    ctx.term()


def pinned(core: int, *args: str) -> list[str]:
    return ["taskset", "-c", str(core), sys.executable, __file__, *args]


def stream_rate(batches: int) -> dict[str, Any]:
    ctx = zmq.Context()
    pull = ctx.socket(zmq.PULL)
    pull.setsockopt(zmq.RCVHWM, 4)
    port = pull.bind_to_random_port("tcp://127.0.0.1")
    proc = subprocess.Popen(
        pinned(0, "--child", "replica", f"tcp://127.0.0.1:{port}", str(batches)),
        stdout=subprocess.PIPE,
        text=True,
    )
    for _ in range(ROUNDS * batches):  # every frame is received and decoded
        deadline = time.monotonic() + 300
        while not pull.poll(1000):
            if proc.poll() is not None:  # a dead replica: say so now, not after 5 minutes
                raise RuntimeError(f"the replica exited with status {proc.returncode}")
            if time.monotonic() > deadline:
                raise RuntimeError("the replica sent nothing for 5 minutes")
        decode_batch(pull.recv_multipart(copy=False))
    out = json.loads(proc.communicate(timeout=120)[0].strip().splitlines()[-1])
    pull.close(0)
    ctx.term()
    return out


def receive_rate(addr_kind: str, batches: int) -> float:
    ctx = zmq.Context()
    pull = ctx.socket(zmq.PULL)
    pull.setsockopt(zmq.RCVHWM, 4)
    if addr_kind == "tcp":
        port = pull.bind_to_random_port("tcp://127.0.0.1")
        addr = f"tcp://127.0.0.1:{port}"
    else:
        addr = f"ipc:///tmp/hinted-bench-{os.getpid()}.ipc"
        pull.bind(addr)
    proc = subprocess.Popen(pinned(0, "--child", "blaster", addr, str(batches)))
    nbytes, t0 = 0, None
    for i in range(batches):
        if not pull.poll(60_000):
            raise RuntimeError("the sender stalled")
        b = decode_batch(pull.recv_multipart(copy=False))
        if i == 0:
            t0 = time.perf_counter()
        else:
            nbytes += b.images.nbytes + b.poses.nbytes
    rate = nbytes / (time.perf_counter() - t0)  # type: ignore[operator]
    proc.wait(60)
    pull.close(0)
    ctx.term()
    return rate


def preview_latency(requests: int) -> dict[str, float]:
    import cv2
    import httpx

    from generator.render.camera import PoseSampler
    from generator.render.renderer import Renderer
    from generator.scenes.cache import SceneCache
    from generator.scenes.synthetic import synthetic_region
    from generator.serve.preview import _png
    from protocols import Camera

    region = synthetic_region(cache=SceneCache(CACHE))
    cam = Camera()
    poses = PoseSampler(cam, region.grid, region.validity, (2000.0, 3000.0)).sample_many(
        7, requests
    )
    scene = region.scenes[0]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "HINTED_CACHE_DIR": str(CACHE)}
    cmd = [
        sys.executable,
        "-m",
        "generator.cli",
        "preview",
        "--preview-port",
        str(port),
        "--log-level",
        "WARNING",
    ]
    server = subprocess.Popen(
        pinned(0)[:3] + cmd[0:1] + cmd[1:],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30)
        deadline = time.monotonic() + 300
        while True:
            try:
                if client.get("/health").status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline or server.poll() is not None:
                raise RuntimeError("the preview server did not start")
            time.sleep(0.2)
        params = [
            {"scene": scene.id, "x": p.x, "y": p.y, "altitude": p.altitude, "yaw": p.yaw}
            for p in poses
        ]
        for q in params[:20]:
            client.get("/preview", params=q)
        lat = []
        t = time.perf_counter()
        for q in params:
            t1 = time.perf_counter()
            r = client.get("/preview", params=q)
            lat.append(time.perf_counter() - t1)
            assert r.status_code == 200, r.text
        rps = len(params) / (time.perf_counter() - t)
    finally:
        server.terminate()
        server.wait(30)
    cv2.setNumThreads(1)
    renderer = Renderer(scene, RenderContext(cam))
    floor = []
    for p in poses:
        t1 = time.perf_counter()
        _png(renderer.render(p))
        floor.append(time.perf_counter() - t1)
    q = statistics.quantiles(lat, n=100)
    return {
        "p50_ms": 1000 * statistics.median(lat),
        "p99_ms": 1000 * q[98],
        "rps": rps,
        "floor_p50_ms": 1000 * statistics.median(floor),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, default=40)
    ap.add_argument("--requests", type=int, default=400)
    ap.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        kind, addr, n = args.child
        return child_replica(addr, int(n)) if kind == "replica" else child_blaster(addr, int(n))

    from generator.scenes.cache import SceneCache
    from generator.scenes.synthetic import synthetic_region

    os.sched_setaffinity(0, {1})  # the receiver and the client on the other core
    t = time.perf_counter()
    synthetic_region(cache=SceneCache(CACHE))
    print(f"synthetic region ready in {time.perf_counter() - t:.1f} s (cache {CACHE})")

    s = stream_rate(args.batches)
    off, st = s["offline"], s["streamed"]
    print(
        f"\n1. one replica on one core, 224 x 224, batches of 64, tcp loopback, {ROUNDS} x {args.batches} batches"
    )
    print(f"   {'':34}{'best':>8}{'median':>8}  crops/s")
    print(f"   {'sample + render, no socket':34}{max(off):8.0f}{statistics.median(off):8.0f}")
    print(f"   {'streamed to a decoding receiver':34}{max(st):8.0f}{statistics.median(st):8.0f}")
    print(f"   streamed / no socket, best against best: {max(st) / max(off):.2f}")
    print(f"   time blocked on back-pressure in the replica: {s['blocked_s']:.2f} s")

    tcp = receive_rate("tcp", 200)
    ipc = receive_rate("ipc", 200)
    print("\n2. pre-rendered 9.6 MB batches, decoded by the receiver")
    print(f"   tcp loopback: {tcp / 1e9:6.2f} GB/s ({tcp / (224 * 224 * 3):.0f} crops/s)")
    print(f"   ipc:          {ipc / 1e9:6.2f} GB/s   tcp/ipc {tcp / ipc:.2f}")

    p = preview_latency(args.requests)
    print(
        f"\n3. REST preview, uvicorn, one worker, {args.requests} sequential 224 x 224 PNG requests"
    )
    print(f"   p50 {p['p50_ms']:.1f} ms, p99 {p['p99_ms']:.1f} ms, {p['rps']:.0f} requests/s")
    print(
        f"   render + PNG in process (the floor): p50 {p['floor_p50_ms']:.1f} ms; HTTP overhead x{p['p50_ms'] / p['floor_p50_ms']:.1f}"
    )
    rows = [
        ["one replica core, streamed to a decoding receiver", f"{max(st):,.0f} crops/s best, {statistics.median(st):,.0f} median"],
        ["the same replica, no socket", f"{max(off):,.0f} best, {statistics.median(off):,.0f} median"],
        ["streamed / no socket, best against best", f"{max(st) / max(off):.2f}"],
        ["receive, pre-rendered batches, tcp loopback", f"{tcp / 1e9:.2f} GB/s ({tcp / (224 * 224 * 3):,.0f} crops/s)"],
        ["receive, ipc", f"{ipc / 1e9:.2f} GB/s (tcp / ipc {tcp / ipc:.2f})"],
        ["preview latency, 224 x 224 PNG", f"p50 {p['p50_ms']:.1f} ms, p99 {p['p99_ms']:.1f} ms, {p['rps']:.0f} requests/s"],
        ["render + PNG in process", f"p50 {p['floor_p50_ms']:.1f} ms (HTTP costs x{p['p50_ms'] / p['floor_p50_ms']:.1f})"],
    ]  # fmt: skip
    figures = {
        "rounds": ROUNDS, "batches_per_round": args.batches, "requests": args.requests,
        "streamed_crops_per_s_best": round(max(st)), "offline_crops_per_s_best": round(max(off)),
        "blocked_s": round(s["blocked_s"], 2), "tcp_gb_per_s": round(tcp / 1e9, 2),
        "ipc_gb_per_s": round(ipc / 1e9, 2), "preview_p50_ms": round(p["p50_ms"], 1),
        "preview_p99_ms": round(p["p99_ms"], 1), "floor_p50_ms": round(p["floor_p50_ms"], 1),
    }  # fmt: skip
    record.write(
        "service_bench", figures, [table("the generator service", ["measure", "result"], rows)]
    )


if __name__ == "__main__":
    main()
