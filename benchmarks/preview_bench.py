"""The REST preview against TiTiler 2.4 on the same scene, side by side in one run.

    pip install -e '.[bench]'                  # TiTiler (titiler.core 2.4), for this alone
    python benchmarks/preview_bench.py         # about 4 minutes
    python benchmarks/preview_bench.py --requests 100 --rounds 1

The scene is the built-in synthetic region's first scene, from the benchmarks' cache
(``$HINTED_BENCH_DIR``), written once as a tiled GeoTIFF with internal overviews (2x to
32x, averaged: what TiTiler draws from) from the same 8-bit level 0 the preview renders
from. Both servers run at once, each under uvicorn with one worker pinned to core 0; this
process, the client, is on core 1. The requests are the same valid poses at 2-3 km:

- the preview: ``GET /preview`` at the pose, 224 x 224 PNG, the default filter;
- TiTiler: ``GET /cog/bbox/...`` at the footprint's bounding box in the scene's CRS, 224 x
  224 PNG (TiTiler draws axis-aligned boxes; the preview rotated footprints).

Each round asks both, in turn, for every pose one after another (sequential) and then with
8 requests in flight (a thread pool over one keep-alive connection each): p50 and p99 of
each request's time. Last, where the preview's time goes, in this process on the same
poses: the render, the PNG encoding, and what is left of the sequential p50 (the HTTP
server, the app and the client).
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import record  # noqa: E402

BENCH = Path(os.environ.get("HINTED_BENCH_DIR", "/tmp/hinted-bench"))
CACHE = BENCH / "cache"
CONCURRENT = 8
SIZE = 224


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def child_titiler(port: int) -> None:
    """TiTiler's COG endpoints under uvicorn, one worker (the ``--child`` process)."""
    import uvicorn
    from fastapi import FastAPI
    from titiler.core.factory import TilerFactory

    app = FastAPI()
    app.include_router(TilerFactory().router, prefix="/cog")

    @app.get("/health")
    def health() -> dict[str, str]:
        return {"status": "ok"}

    uvicorn.run(app, host="127.0.0.1", port=port, log_level="warning", workers=1)


def write_geotiff(scene: Any, path: Path) -> None:
    """Level 0 of ``scene`` as a tiled GeoTIFF with averaged internal overviews, once."""
    import rasterio
    from rasterio.enums import Resampling

    if path.is_file():
        return
    level0 = scene.levels[0]
    grid = scene.grid
    tmp = path.with_suffix(".part.tif")
    profile = {
        "driver": "GTiff", "width": grid.width, "height": grid.height, "count": 3,
        "dtype": "uint8", "crs": grid.crs, "transform": grid.transform, "tiled": True,
        "blockxsize": 512, "blockysize": 512, "interleave": "pixel", "photometric": "RGB",
    }  # fmt: skip
    with rasterio.open(tmp, "w", **profile) as dst:
        dst.write(level0.transpose(2, 0, 1))
        dst.build_overviews([2, 4, 8, 16, 32], Resampling.average)
    os.replace(tmp, path)


def _start(
    cmd: list[str], env: dict[str, str], port: int, cwd: Path = ROOT
) -> subprocess.Popen[bytes]:
    import httpx

    proc = subprocess.Popen(
        ["taskset", "-c", "0", *cmd], env=env, cwd=cwd, stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )  # fmt: skip
    deadline = time.monotonic() + 600  # the preview builds the ladder's rungs on a cold cache
    while True:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/health", timeout=5).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
            raise SystemExit(f"{cmd[:4]} exited with {proc.returncode}:\n{err[-2000:]}")
        if time.monotonic() > deadline:
            proc.kill()
            raise SystemExit(f"{cmd[:4]} did not answer /health within 10 minutes")
        time.sleep(0.3)


def _latencies(base: str, urls: list[str], concurrent: int) -> list[float]:
    """Each request's seconds, ``concurrent`` in flight, every answer checked to be a PNG."""
    import threading

    import httpx

    local = threading.local()

    def one(url: str) -> float:
        client = getattr(local, "client", None)
        if client is None:
            client = local.client = httpx.Client(base_url=base, timeout=60)
        t = time.perf_counter()
        r = client.get(url)
        dt = time.perf_counter() - t
        if r.status_code != 200 or not r.content.startswith(b"\x89PNG"):
            raise SystemExit(f"{base}{url[:120]}: {r.status_code} {r.text[:300]}")
        return dt

    with ThreadPoolExecutor(concurrent) as pool:
        list(pool.map(one, urls[: 4 * concurrent]))  # connections open, caches warm
        return list(pool.map(one, urls))


def _p(xs: list[float], q: int) -> float:
    return 1000 * statistics.quantiles(xs, n=100)[q - 1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--requests", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument(
        "--baseline", type=Path, metavar="TREE",
        help="also serve the preview from another checkout (a git worktree of an earlier "
        "commit), side by side: what a change to the preview gained",
    )  # fmt: skip
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child_titiler(args.child)
    try:
        import titiler.core
    except ImportError:
        raise SystemExit("TiTiler is missing: pip install -e '.[bench]'") from None

    import cv2

    from generator.render.camera import PoseSampler
    from generator.render.context import RenderContext
    from generator.render.renderer import Renderer
    from generator.scenes.cache import SceneCache
    from generator.scenes.synthetic import synthetic_region
    from generator.serve.preview import _png
    from protocols import Camera, footprint_corners

    os.sched_setaffinity(0, {1})
    region = synthetic_region(cache=SceneCache(CACHE))
    scene = region.scenes[0]
    tif = BENCH / f"{scene.id}.tif"
    write_geotiff(scene, tif)
    cam = Camera(width=SIZE, height=SIZE)
    poses = PoseSampler(cam, region.grid, region.validity, (2000.0, 3000.0)).sample_many(
        11, args.requests
    )
    crs = scene.grid.crs
    preview_urls, titiler_urls = [], []
    for p in poses:
        preview_urls.append(
            f"/preview?scene={scene.id}&x={p.x}&y={p.y}&altitude={p.altitude}&yaw={p.yaw}"
            f"&width={SIZE}&height={SIZE}"
        )
        c = footprint_corners(p, cam)
        x0, y0, x1, y1 = c[:, 0].min(), c[:, 1].min(), c[:, 0].max(), c[:, 1].max()
        titiler_urls.append(
            f"/cog/bbox/{x0:.2f},{y0:.2f},{x1:.2f},{y1:.2f}/{SIZE}x{SIZE}.png"
            f"?url={tif}&coord_crs={crs}&dst_crs={crs}"
        )

    # one client holds 8 requests in flight: the preview's per-client bound (8) would answer
    # a request that arrives as another's slot is being let go with 429
    env = {
        **os.environ, "HINTED_CACHE_DIR": str(CACHE), "GDAL_CACHEMAX": "512",
        "HINTED_PREVIEW_MAX_PER_CLIENT": str(4 * CONCURRENT),
    }  # fmt: skip
    pp, tp = _port(), _port()

    def preview(port: int, env: dict[str, str], tree: Path = ROOT) -> subprocess.Popen[bytes]:
        # python -m puts the working folder first on the path: the tree's own code is served
        cmd = [sys.executable, "-m", "generator.cli", "preview", "--preview-port", str(port),
               "--log-level", "WARNING"]  # fmt: skip
        return _start(cmd, {**env, "PYTHONPATH": str(tree)}, port, cwd=tree)

    servers = [preview(pp, env), _start([sys.executable, __file__, "--child", str(tp)], env, tp)]
    targets = [("preview", pp, preview_urls), ("titiler", tp, titiler_urls)]
    if args.baseline:
        bp = _port()
        servers.append(preview(bp, env, args.baseline.resolve()))
        targets.append(("baseline", bp, preview_urls))
    lat: dict[tuple[str, int], list[float]] = {}
    per_round: dict[tuple[str, int], list[float]] = {}
    cpu: dict[tuple[str, int], list[float]] = {}  # the server's CPU ms a request, each round
    try:
        for r in range(args.rounds):
            for conc in (1, CONCURRENT):
                for (name, port, urls), server in zip(targets, servers, strict=True):
                    c0 = record.cpu_seconds(server.pid)
                    xs = _latencies(f"http://127.0.0.1:{port}", urls, conc)
                    cpu.setdefault((name, conc), []).append(
                        1000 * (record.cpu_seconds(server.pid) - c0) / (len(urls) + 4 * conc)
                    )
                    lat.setdefault((name, conc), []).extend(xs)
                    per_round.setdefault((name, conc), []).append(statistics.median(xs))
                    print(
                        f"round {r + 1}: {name}, {conc} in flight: p50 "
                        f"{1000 * statistics.median(xs):.1f} ms, p99 {_p(xs, 99):.1f} ms",
                        flush=True,
                    )
    finally:
        for s in servers:
            s.terminate()
        for s in servers:
            s.wait(30)

    # where the preview's time goes, in process (this core, the same poses)
    cv2.setNumThreads(1)
    ctx = RenderContext(cam)
    renderer = Renderer(scene, ctx)
    render, encode = [], []
    for p in poses:
        t = time.perf_counter()
        img = renderer.render(p, max_invalid=ctx.max_invalid)
        t1 = time.perf_counter()
        _png(img)
        render.append(t1 - t)
        encode.append(time.perf_counter() - t1)

    rows: list[list[Any]] = []
    figures: dict[str, Any] = {
        "requests": args.requests, "rounds": args.rounds, "size": f"{SIZE} x {SIZE} PNG",
        "filter": ctx.filter, "titiler": titiler.core.__version__,
    }  # fmt: skip
    for conc in (1, CONCURRENT):
        pv, tt = lat[("preview", conc)], lat[("titiler", conc)]
        ratio = [
            a / b for a, b in zip(per_round[("preview", conc)], per_round[("titiler", conc)], strict=True)
        ]  # fmt: skip
        named = [("preview", pv), ("TiTiler", tt)]
        if args.baseline:
            named.append((f"preview from {args.baseline}", lat[("baseline", conc)]))
            gain = [
                a / b for a, b in zip(per_round[("preview", conc)], per_round[("baseline", conc)], strict=True)
            ]  # fmt: skip
            figures[f"preview_over_baseline_p50_{conc}_in_flight"] = round(
                statistics.median(gain), 2
            )
        keys = {"preview": "preview", "TiTiler": "titiler"}
        for name, xs in named:
            server_ms = statistics.median(cpu[(keys.get(name, "baseline"), conc)])
            rows.append([
                name, conc, round(1000 * statistics.median(xs), 2), round(_p(xs, 99), 2),
                round(server_ms, 2),
            ])  # fmt: skip
        figures[f"preview_over_titiler_p50_{conc}_in_flight"] = round(statistics.median(ratio), 2)
    render_ms, encode_ms = 1000 * statistics.median(render), 1000 * statistics.median(encode)
    http_ms = 1000 * statistics.median(lat[("preview", 1)]) - render_ms - encode_ms
    figures |= {
        "preview_render_ms_p50": round(render_ms, 2),
        "preview_png_ms_p50": round(encode_ms, 2),
        "preview_http_and_app_ms_p50": round(http_ms, 2),
    }
    columns = ["server", "in flight", "p50 (ms)", "p99 (ms)", "server CPU a request (ms)"]
    title = f"{SIZE} x {SIZE} PNG crops of the same {args.requests} poses, {args.rounds} rounds"
    print("\n| " + " | ".join(columns) + " |")
    for row in rows:
        print("| " + " | ".join(str(v) for v in row) + " |")
    print(figures)
    record.write("preview_bench", figures, [record.table(title, columns, rows)])


if __name__ == "__main__":
    main()
