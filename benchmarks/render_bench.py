"""Renderer benchmark: crops per second on one core, against the naive pipeline, and shared memory.

Run on demand (``make bench``), never in the tests. It

1. writes a 10980 x 10980 uint16 GeoTIFF (tiled 512, uncompressed, like a
   Sentinel-2 tile's three 10 m bands; content mirrored from the synthetic
   region) into the work folder, once;
2. prepares it through the scene cache (8-bit conversion and pyramids), once;
3. in one process pinned to one core with ``taskset`` and
   ``cv2.setNumThreads(1)``, renders the same 224 x 224 poses at 2-3 km with the
   renderer and with the naive pipeline (rasterio windowed read of the
   footprint's bounding box, conversion to 8 bits, cv2 rotation, INTER_AREA
   resize), in alternating rounds so both see the same machine load, and
   prints the rates and their ratio;
4. starts two processes that render from the one cached scene and reads each
   one's proportional set size (PSS) from ``/proc/PID/smaps_rollup``.

Timings on a shared machine are noisy: each rate is the best and the median of
several rounds, and the ratio is taken from rates measured side by side.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from generator.cache import PreparedScene, SceneCache  # noqa: E402
from generator.camera import PoseSampler, half_extent  # noqa: E402
from generator.regions import load_scene  # noqa: E402
from generator.render import Renderer, warp_matrix  # noqa: E402
from generator.scenes import SceneSource  # noqa: E402
from protocols import Camera, Pose  # noqa: E402

CAMERA = Camera()  # 224 x 224, 100 degrees
ALTITUDES = (2000.0, 3000.0)


def make_source(path: Path, size: int) -> None:
    """A Sentinel-2-sized uint16 GeoTIFF, tiled 512 and uncompressed."""
    import rasterio
    from rasterio.transform import from_origin

    from generator.synthetic import SyntheticConfig, render_date

    cfg = SyntheticConfig()
    dn = render_date(cfg, cfg.dates[2])  # summer
    reps = math.ceil(size / cfg.size)
    dn = np.pad(
        dn,
        ((0, 0), (0, reps * cfg.size - cfg.size), (0, reps * cfg.size - cfg.size)),
        mode="symmetric",
    )
    dn = np.ascontiguousarray(dn[:, :size, :size])
    tmp = path.with_suffix(".tmp.tif")
    with rasterio.open(
        tmp,
        "w",
        driver="GTiff",
        width=size,
        height=size,
        count=3,
        dtype="uint16",
        crs=cfg.crs,
        transform=from_origin(*cfg.origin, cfg.pixel_size, cfg.pixel_size),
        tiled=True,
        blockxsize=512,
        blockysize=512,
        compress="none",
    ) as ds:
        ds.write(dn)
        for i, name in enumerate(("B04", "B03", "B02"), start=1):
            ds.set_band_description(i, name)
    os.replace(tmp, path)


def naive_render(ds, scene: PreparedScene, pose: Pose, quant: float, offset: float) -> np.ndarray:  # type: ignore[no-untyped-def]
    """The straightforward pipeline: read the bounding box, convert, rotate, crop, resize."""
    from rasterio.windows import Window

    d = scene.descriptor
    p = d.pixel_size
    ex, ey = half_extent(CAMERA, pose.altitude, pose.yaw)
    col0 = math.floor((pose.x - ex - d.bounds.left) / p)
    row0 = math.floor((d.bounds.top - pose.y - ey) / p)
    col1 = math.ceil((pose.x + ex - d.bounds.left) / p)
    row1 = math.ceil((d.bounds.top - pose.y + ey) / p)
    dn = ds.read([1, 2, 3], window=Window(col0, row0, col1 - col0, row1 - row0))
    refl = (dn.astype(np.float32) + offset) / quant
    rgb = (1.0 + np.rint(254.0 * np.clip(refl / 0.3, 0.0, 1.0))).astype(np.uint8)
    rgb = np.ascontiguousarray(rgb.transpose(1, 2, 0))
    cx = (pose.x - d.bounds.left) / p - col0 - 0.5
    cy = (d.bounds.top - pose.y) / p - row0 - 0.5
    rot = cv2.getRotationMatrix2D((cx, cy), math.degrees(pose.yaw), 1.0)
    rotated = cv2.warpAffine(rgb, rot, (rgb.shape[1], rgb.shape[0]), flags=cv2.INTER_LINEAR)
    fw, fh = (v / p for v in CAMERA.footprint(pose.altitude))
    x0, y0 = round(cx + 0.5 - fw / 2), round(cy + 0.5 - fh / 2)
    crop = rotated[y0 : y0 + round(fh), x0 : x0 + round(fw)]
    return np.asarray(cv2.resize(crop, (CAMERA.width, CAMERA.height), interpolation=cv2.INTER_AREA))


def child_speed(args: argparse.Namespace) -> None:
    import rasterio

    cv2.setNumThreads(1)
    scene = load_scene(SceneSource(Path(args.source)), cache=SceneCache(args.cache))
    sampler = PoseSampler(CAMERA, scene.grid, scene.validity, ALTITUDES)
    t = time.perf_counter()
    poses = sampler.sample_many(0, args.crops)
    sample_rate = args.crops / (time.perf_counter() - t)
    renderer = Renderer(scene, CAMERA, "fast")
    exact_renderer = Renderer(scene, CAMERA, "exact")
    conv = scene.descriptor.conversion
    assert conv is not None
    naive_poses = poses[: args.naive_crops]
    fast, checked, exact, naive = [], [], [], []
    batch = np.empty((64, CAMERA.height, CAMERA.width, 3), np.uint8)  # one frame's buffer, reused

    def timed(max_invalid: float | None, r: Renderer = renderer, n: int = len(poses)) -> float:
        t = time.perf_counter()
        for i in range(0, n - 63, 64):
            r.render_batch(poses[i : i + 64], max_invalid=max_invalid, out=batch)
        return (n // 64 * 64) / (time.perf_counter() - t)

    with rasterio.open(args.source) as ds:
        renderer.render_batch(
            poses, max_invalid=None
        )  # map the pages once, as a running service has
        diffs = [
            float(
                np.abs(
                    renderer.render(p).astype(int)
                    - naive_render(ds, scene, p, conv.quantification, conv.offset)
                ).mean()
            )
            for p in naive_poses[:20]
        ]
        for _ in range(args.rounds):
            t = time.perf_counter()
            for p in naive_poses:
                naive_render(ds, scene, p, conv.quantification, conv.offset)
            naive.append(len(naive_poses) / (time.perf_counter() - t))
            fast.append(timed(None))
            checked.append(timed(0.0))
            # the exact filter is the slower one: a quarter of the crops keeps rounds short
            exact.append(timed(None, exact_renderer, max(64, len(poses) // 4)))
    print(
        json.dumps(
            {
                "fast": fast,
                "checked": checked,
                "exact": exact,
                "naive": naive,
                "sample_rate": sample_rate,
                "mean_abs_diff_vs_naive": statistics.mean(diffs),
                "affinity": sorted(os.sched_getaffinity(0)),
            }
        )
    )


def child_pss(args: argparse.Namespace) -> None:
    cv2.setNumThreads(1)
    scene = load_scene(SceneSource(Path(args.source)), cache=SceneCache(args.cache))
    renderer = Renderer(scene, CAMERA, "exact")
    # render at every altitude band so every pyramid level is touched, all over the scene
    for lo, hi in ((300.0, 600.0), (600.0, 1200.0), ALTITUDES, (3000.0, 6000.0)):
        poses = PoseSampler(CAMERA, scene.grid, scene.validity, (lo, hi)).sample_many(
            os.getpid(), 1500
        )
        renderer.render_batch(poses, max_invalid=0.0)
    print("READY", flush=True)
    sys.stdin.readline()


def aliasing() -> None:
    """The grey standard deviation of patterns above the output's Nyquist frequency at 3 km,
    where a correct render is nearly uniform grey: each filter against the tests' 4x
    supersampled reference, with nearest-neighbour for scale."""
    sys.path.insert(0, str(ROOT))
    from tests.test_antialias import centre_pose, patterns_above_nyquist, reference

    scenes = patterns_above_nyquist()
    print("\ngrey sd at 3 km, yaw 0 / 37 degrees (a correct render is nearly uniform):")
    print(f"{'pattern':<12}{'exact':>14}{'fast':>14}{'reference':>14}{'nearest':>14}")
    for name, scene in scenes.items():
        cols: dict[str, list[float]] = {"exact": [], "fast": [], "reference": [], "nearest": []}
        for yaw in (0.0, 37.0):
            pose = centre_pose(3000.0, yaw)
            for f in ("exact", "fast"):
                cols[f].append(float(Renderer(scene, CAMERA, f).render(pose).std()))  # type: ignore[arg-type]
            cols["reference"].append(float(reference(scene, pose, CAMERA).std()))
            m = warp_matrix(pose, CAMERA, scene.grid, 0)
            near = cv2.warpAffine(
                np.asarray(scene.levels[0]),
                m,
                (CAMERA.width, CAMERA.height),
                flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
            )
            cols["nearest"].append(float(near.std()))
        cells = "".join(f"{f'{v[0]:.1f} / {v[1]:.1f}':>14}" for v in cols.values())
        print(f"{name:<12}{cells}")


def smaps(pid: int) -> dict[str, int]:
    out = {}
    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()[1:]:
        key, value = line.split(":", 1)
        out[key] = int(value.split()[0])  # kB
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--workdir",
        type=Path,
        default=Path(os.environ.get("HINTED_BENCH_DIR", "/tmp/hinted-bench")),
    )
    ap.add_argument("--size", type=int, default=10980)
    ap.add_argument("--crops", type=int, default=2000)
    ap.add_argument("--naive-crops", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--core", type=int, default=0)
    ap.add_argument("--child", choices=["speed", "pss"], help=argparse.SUPPRESS)
    ap.add_argument("--source", help=argparse.SUPPRESS)
    ap.add_argument("--cache", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child == "speed":
        return child_speed(args)
    if args.child == "pss":
        return child_pss(args)

    args.workdir.mkdir(parents=True, exist_ok=True)
    source = args.workdir / f"scene_{args.size}.tif"
    cache = args.workdir / "cache"
    if not source.exists():
        t = time.perf_counter()
        make_source(source, args.size)
        print(
            f"wrote {source} ({source.stat().st_size / 2**20:.0f} MiB) in {time.perf_counter() - t:.0f} s"
        )
    t = time.perf_counter()
    scene = load_scene(SceneSource(source), cache=SceneCache(cache))
    prep = time.perf_counter() - t
    entry_mib = sum(f.stat().st_size for f in scene.path.iterdir()) / 2**20  # type: ignore[union-attr]
    print(
        f"scene {scene.descriptor.width} x {scene.descriptor.height}: cache entry {entry_mib:.0f} MiB, ready in {prep:.1f} s"
    )

    base = [sys.executable, __file__, "--source", str(source), "--cache", str(cache)]
    cmd = ["taskset", "-c", str(args.core), *base, "--child", "speed", "--crops", str(args.crops)]
    cmd += ["--naive-crops", str(args.naive_crops), "--rounds", str(args.rounds)]
    r = json.loads(
        subprocess.run(cmd, check=True, capture_output=True, text=True)
        .stdout.strip()
        .splitlines()[-1]
    )
    fast_best, naive_best, exact_best = max(r["fast"]), max(r["naive"]), max(r["exact"])
    ratios = [f / n for f, n in zip(r["fast"], r["naive"], strict=True)]
    exact_ratios = [f / n for f, n in zip(r["exact"], r["naive"], strict=True)]
    print(
        f"\none core (cpu {r['affinity']}), cv2 threads 1, 224 x 224 crops at 2-3 km from a {args.size}^2 scene"
    )
    print(f"{'pipeline':<34}{'best crops/s':>14}{'median':>10}")
    print(
        f"{'exact filter (pre-checked)':<34}{exact_best:>14.0f}{statistics.median(r['exact']):>10.0f}"
    )
    print(
        f"{'fast filter (pre-checked)':<34}{fast_best:>14.0f}{statistics.median(r['fast']):>10.0f}"
    )
    print(
        f"{'fast filter (checks no-data)':<34}{max(r['checked']):>14.0f}{statistics.median(r['checked']):>10.0f}"
    )
    print(
        f"{'naive (read, convert, rotate)':<34}{naive_best:>14.1f}{statistics.median(r['naive']):>10.1f}"
    )
    for name, best, rs in (("exact", exact_best, exact_ratios), ("fast", fast_best, ratios)):
        print(
            f"speed-up ({name} / naive): best against best {best / naive_best:.0f}x; per round, side "
            f"by side: median {statistics.median(rs):.0f}x (min {min(rs):.0f}x, max {max(rs):.0f}x)"
        )
    print(f"pose sampling (valid footprints): {r['sample_rate']:.0f} poses/s")
    print(
        f"mean |fast - naive| over 20 crops: {r['mean_abs_diff_vs_naive']:.1f} grey levels (same poses, same pixels)"
    )
    aliasing()

    procs = [
        subprocess.Popen(
            [*base, "--child", "pss"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        for _ in range(2)
    ]
    try:
        for p in procs:
            assert p.stdout is not None
            line = p.stdout.readline()
            if line.strip() != "READY":
                raise RuntimeError(f"PSS child {p.pid} failed")
        print(f"\ntwo processes rendering from the one cached scene ({entry_mib:.0f} MiB on disk):")
        for p in procs:
            m = smaps(p.pid)
            print(
                f"  pid {p.pid}: PSS {m['Pss'] / 1024:.0f} MiB, RSS {m['Rss'] / 1024:.0f} MiB "
                f"(shared {(m['Shared_Clean'] + m['Shared_Dirty']) / 1024:.0f} MiB, "
                f"private {(m['Private_Clean'] + m['Private_Dirty']) / 1024:.0f} MiB)"
            )
    finally:
        for p in procs:
            if p.stdin:
                p.stdin.close()
            p.wait(timeout=60)


if __name__ == "__main__":
    main()
