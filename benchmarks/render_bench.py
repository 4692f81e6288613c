"""Renderer benchmark: crops per second on one core, against the naive pipeline, and shared memory.

Run on demand (``make bench``), never in the tests. It

1. writes a 10980 x 10980 uint16 GeoTIFF (tiled 512, uncompressed, like a
   Sentinel-2 tile's three 10 m bands; content mirrored from the synthetic
   region) into the work folder, once;
2. prepares it through the scene cache (8-bit conversion and pyramids), once;
3. builds the ladder filter's rungs for the default camera and altitudes, once, and
   reports their build time and size beside the cache entry's;
4. in one process pinned to one core with ``taskset`` and
   ``cv2.setNumThreads(1)``, renders the same poses with each filter (fast, exact,
   ladder) and with the naive pipeline (rasterio windowed read of the footprint's
   bounding box, conversion to 8 bits, cv2 rotation, INTER_AREA resize), in
   alternating rounds so all see the same machine load, and prints the rates and
   their ratios: 224 x 224 crops at 2-3 km (the default camera), then 64 x 64 at
   300-600 m (the experiments' setting); and the ladder again with each crop given a
   training look (the default photometric augmentation; clouds over every crop), whose
   cost over the render alone is taken per round, side by side;
5. starts two processes that render from the one cached scene and reads each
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
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import record  # noqa: E402
from benchmarks.record import table  # noqa: E402
from generator.render.camera import PoseSampler, half_extent  # noqa: E402
from generator.render.context import RenderContext  # noqa: E402
from generator.render.ladder import LADDER_STEPS, LADDER_VERSION, rungs_for  # noqa: E402
from generator.render.looks import LookPainter, draw_looks, only_clouds  # noqa: E402
from generator.render.renderer import Renderer, warp_matrix  # noqa: E402
from generator.render.rungs import prepare_rungs  # noqa: E402
from generator.scenes.cache import PreparedScene, SceneCache  # noqa: E402
from generator.scenes.regions import load_scene  # noqa: E402
from generator.scenes.sources import SceneSource  # noqa: E402
from protocols import Augmentation, Camera, Pose  # noqa: E402

CAMERA = Camera()  # 224 x 224, 100 degrees
ALTITUDES = (2000.0, 3000.0)
# the experiments' crops: 64 x 64 at 300-600 m (experiments/synthetic.yaml and the others)
SETTINGS = {"224": (CAMERA, ALTITUDES), "64": (Camera(width=64, height=64), (300.0, 600.0))}


def make_source(path: Path, size: int) -> None:
    """A Sentinel-2-sized uint16 GeoTIFF, tiled 512 and uncompressed."""
    import rasterio
    from rasterio.transform import from_origin

    from generator.scenes.synthetic import SyntheticConfig, render_date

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


def naive_render(  # type: ignore[no-untyped-def]
    ds, scene: PreparedScene, pose: Pose, quant: float, offset: float, camera: Camera = CAMERA
) -> np.ndarray:
    """The straightforward pipeline: read the bounding box, convert, rotate, crop, resize."""
    from rasterio.windows import Window

    d = scene.descriptor
    p = d.pixel_size
    ex, ey = half_extent(camera, pose.altitude, pose.yaw)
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
    fw, fh = (v / p for v in camera.footprint(pose.altitude))
    x0, y0 = round(cx + 0.5 - fw / 2), round(cy + 0.5 - fh / 2)
    crop = rotated[y0 : y0 + round(fh), x0 : x0 + round(fw)]
    return np.asarray(cv2.resize(crop, (camera.width, camera.height), interpolation=cv2.INTER_AREA))


def child_speed(args: argparse.Namespace) -> None:
    import rasterio

    cv2.setNumThreads(1)
    camera, altitudes = SETTINGS[args.setting]
    scene = load_scene(SceneSource(Path(args.source)), cache=SceneCache(args.cache))
    sampler = PoseSampler(camera, scene.grid, scene.validity, altitudes)
    t = time.perf_counter()
    poses = sampler.sample_many(0, args.crops)
    sample_rate = args.crops / (time.perf_counter() - t)
    renderers = {
        f: Renderer(scene, RenderContext(camera, filter=f)) for f in ("fast", "exact", "ladder")
    }
    prepare_rungs(scene, RenderContext(camera, altitudes, filter="ladder"))
    conv = scene.descriptor.conversion
    assert conv is not None
    naive_poses = poses[: args.naive_crops]
    rates: dict[str, list[float]] = {
        k: [] for k in ("fast", "checked", "exact", "ladder", "naive", "looks", "clouds")
    }
    # the training looks (generator/render/looks.py): the default photometric augmentation, its
    # colour transfer from a second "date" (the same scene under another id: the cost is the
    # same), and clouds over every crop at the default cover (0-30 %), each drawn per pose
    painter = LookPainter({scene.id: scene, "other-date": scene}, camera)
    photometric, cloudy = Augmentation(), only_clouds((0.0, 0.3))
    batch = np.empty((64, camera.height, camera.width, 3), np.uint8)  # one frame's buffer, reused

    def timed(r: Renderer, max_invalid: float | None = None, n: int = len(poses)) -> float:
        t = time.perf_counter()
        for i in range(0, n - 63, 64):
            r.render_batch(poses[i : i + 64], max_invalid=max_invalid, out=batch)
        return (n // 64 * 64) / (time.perf_counter() - t)

    def looked(r: Renderer, aug: Augmentation, n: int = len(poses)) -> float:
        """Crops/s of the render with each crop's look drawn and applied as a batch maker
        does (a frame's looks drawn together with its samples, then applied to its crops)."""
        t = time.perf_counter()
        for i in range(0, n - 63, 64):
            seeds = list(range(i, i + 64))
            looks = draw_looks(aug, seeds, [["other-date"]] * 64)
            r.render_batch(poses[i : i + 64], max_invalid=None, out=batch)
            painter.apply_many(batch, looks, poses[i : i + 64], [scene.id] * 64, seeds)
        return (n // 64 * 64) / (time.perf_counter() - t)

    def naive(p: Pose) -> np.ndarray:
        return naive_render(ds, scene, p, conv.quantification, conv.offset, camera)

    with rasterio.open(args.source) as ds:
        for r in renderers.values():  # map the pages once, as a running service has
            r.render_batch(poses, max_invalid=None)
        diffs = [
            float(np.abs(renderers["fast"].render(p).astype(int) - naive(p)).mean())
            for p in naive_poses[:20]
        ]
        for _ in range(args.rounds):
            t = time.perf_counter()
            for p in naive_poses:
                naive(p)
            rates["naive"].append(len(naive_poses) / (time.perf_counter() - t))
            rates["fast"].append(timed(renderers["fast"]))
            rates["checked"].append(timed(renderers["fast"], 0.0))
            rates["ladder"].append(timed(renderers["ladder"]))
            rates["looks"].append(looked(renderers["ladder"], photometric))
            rates["clouds"].append(looked(renderers["ladder"], cloudy))
            # the exact filter is the slower one: a quarter of the crops keeps rounds short
            rates["exact"].append(timed(renderers["exact"], None, max(64, len(poses) // 4)))
    print(
        json.dumps(
            {
                **rates,
                "sample_rate": sample_rate,
                "mean_abs_diff_vs_naive": statistics.mean(diffs),
                "affinity": sorted(os.sched_getaffinity(0)),
            }
        )
    )


def report_speed(
    r: dict[str, list[float]], setting: str, size: int
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Print one setting's rates and ratios; its figures and its table for the record."""
    camera, (lo, hi) = SETTINGS[setting]
    rows = []
    print(
        f"\none core (cpu {r['affinity']}), cv2 threads 1, {camera.width} x {camera.height} crops "
        f"at {lo:.0f}-{hi:.0f} m from a {size}^2 scene"
    )
    print(f"{'pipeline':<34}{'best crops/s':>14}{'median':>10}")
    names = {
        "exact": "exact filter (pre-checked)",
        "ladder": "ladder filter (pre-checked)",
        "fast": "fast filter (pre-checked)",
        "checked": "fast filter (checks no-data)",
        "naive": "naive (read, convert, rotate)",
        "looks": "ladder + photometric look",
        "clouds": "ladder + clouds on every crop",
    }
    for key, name in names.items():
        print(f"{name:<34}{max(r[key]):>14.1f}{statistics.median(r[key]):>10.1f}")
        rows.append([name, round(max(r[key]), 1), round(statistics.median(r[key]), 1)])
    figures: dict[str, Any] = {"rounds": len(r["fast"])}
    for name in ("exact", "ladder", "fast"):
        rs = [f / n for f, n in zip(r[name], r["naive"], strict=True)]
        figures[f"{name}_over_naive_best"] = round(max(r[name]) / max(r["naive"]), 1)
        figures[f"{name}_over_naive_per_round"] = _spread(rs, 1)
        print(
            f"speed-up ({name} / naive): best against best {max(r[name]) / max(r['naive']):.0f}x; "
            f"per round, side by side: median {statistics.median(rs):.0f}x "
            f"(min {min(rs):.0f}x, max {max(rs):.0f}x)"
        )
    for name in ("ladder", "exact"):
        rs = [f / n for f, n in zip(r[name], r["fast"], strict=True)]
        figures[f"{name}_over_fast_per_round"] = _spread(rs, 2)
        print(
            f"{name} / fast, per round, side by side: median {statistics.median(rs):.2f} "
            f"(min {min(rs):.2f}, max {max(rs):.2f})"
        )
    for name in ("looks", "clouds"):  # what a look adds to a crop's render, side by side
        rs = [lad / f - 1.0 for f, lad in zip(r[name], r["ladder"], strict=True)]
        figures[f"{name}_cost_over_ladder_per_round"] = _spread(rs, 3)
        print(
            f"{name}: cost over the ladder render alone, per round, side by side: median "
            f"{100 * statistics.median(rs):.1f} % (min {100 * min(rs):.1f} %, max "
            f"{100 * max(rs):.1f} %)"
        )
    print(f"pose sampling (valid footprints): {r['sample_rate']:.0f} poses/s")
    print(
        f"mean |fast - naive| over 20 crops: {r['mean_abs_diff_vs_naive']:.1f} grey levels (same poses, same pixels)"
    )
    figures["pose_sampling_per_s"] = round(r["sample_rate"])
    figures["mean_abs_fast_minus_naive"] = round(r["mean_abs_diff_vs_naive"], 2)
    title = f"{camera.width} x {camera.height} crops at {lo:.0f}-{hi:.0f} m, one core: crops/s"
    return figures, table(title, ["pipeline", "best", "median"], rows)


def _spread(values: list[float], digits: int) -> dict[str, float]:
    return {
        "median": round(statistics.median(values), digits),
        "min": round(min(values), digits),
        "max": round(max(values), digits),
    }


def child_pss(args: argparse.Namespace) -> None:
    cv2.setNumThreads(1)
    scene = load_scene(SceneSource(Path(args.source)), cache=SceneCache(args.cache))
    renderer = Renderer(scene, RenderContext(CAMERA, filter="exact"))
    # render at every altitude band so every pyramid level is touched, all over the scene
    for lo, hi in ((300.0, 600.0), (600.0, 1200.0), ALTITUDES, (3000.0, 6000.0)):
        poses = PoseSampler(CAMERA, scene.grid, scene.validity, (lo, hi)).sample_many(
            os.getpid(), 1500
        )
        renderer.render_batch(poses, max_invalid=0.0)
    print("READY", flush=True)
    sys.stdin.readline()


def aliasing() -> dict[str, Any]:
    """The grey standard deviation of patterns above the output's Nyquist frequency at 3 km,
    where a correct render is nearly uniform grey: each filter against the tests' 4x
    supersampled reference, with nearest-neighbour for scale."""
    sys.path.insert(0, str(ROOT))
    from tests.test_antialias import centre_pose, patterns_above_nyquist, reference

    scenes = patterns_above_nyquist()
    print("\ngrey sd at 3 km, yaw 0 / 37 degrees (a correct render is nearly uniform):")
    filters = ("exact", "ladder", "fast")
    print(f"{'pattern':<12}" + "".join(f"{f:>14}" for f in (*filters, "reference", "nearest")))
    rows = []
    for name, scene in scenes.items():
        cols: dict[str, list[float]] = {f: [] for f in (*filters, "reference", "nearest")}
        for yaw in (0.0, 37.0):
            pose = centre_pose(3000.0, yaw)
            for f in filters:
                crop = Renderer(scene, RenderContext(CAMERA, filter=f)).render(pose)  # type: ignore[arg-type]
                cols[f].append(float(crop.std()))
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
        rows.append([name, *(f"{v[0]:.1f} / {v[1]:.1f}" for v in cols.values())])
    return table(
        "aliasing: grey sd at 3 km, yaw 0 / 37 degrees (a correct render is nearly uniform)",
        ["pattern", *filters, "reference (4x)", "nearest"],
        rows,
    )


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
    ap.add_argument("--setting", choices=sorted(SETTINGS), default="224", help=argparse.SUPPRESS)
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
    # what was built before this run: a cached scene or rung opens in no time, which is
    # not its preparation time (the record says which)
    scene_cached = any((cache / "scenes").glob("*/scene.json"))
    rungs_cached = any((cache / "rungs").glob("*/rung.json"))
    t = time.perf_counter()
    scene = load_scene(SceneSource(source), cache=SceneCache(cache))
    prep = time.perf_counter() - t
    assert scene.path is not None
    entry_mib = sum(f.stat().st_size for f in scene.path.iterdir()) / 2**20
    print(
        f"scene {scene.descriptor.width} x {scene.descriptor.height}: cache entry {entry_mib:.0f} MiB, ready in {prep:.1f} s"
    )

    # the ladder's rungs for the default camera and altitudes (the stream builds them ahead)
    js = rungs_for(CAMERA, ALTITUDES, scene.grid.pixel_size, LADDER_STEPS)
    t = time.perf_counter()
    prepare_rungs(scene, RenderContext(CAMERA, ALTITUDES, filter="ladder"))
    rung_s = time.perf_counter() - t
    names = {f"{scene.path.name}-{LADDER_STEPS}-{j}-v{LADDER_VERSION}" for j in js}
    rung_bytes = sum(f.stat().st_size for n in names for f in (cache / "rungs" / n).iterdir())
    rungs_mib = rung_bytes / 2**20
    print(
        f"ladder rungs {js[0]}-{js[-1]} of {LADDER_STEPS} an octave for 224 px at "
        f"{ALTITUDES[0]:.0f}-{ALTITUDES[1]:.0f} m: {rungs_mib:.0f} MiB, ready in {rung_s:.1f} s "
        f"(0 s once cached); entry with rungs {(entry_mib + rungs_mib) / entry_mib:.2f}x the entry"
    )

    figures: dict[str, Any] = {
        "scene_px": args.size,
        "cache_entry_mib": round(entry_mib),
        "scene_ready_s": round(prep, 1),
        "scene_cached_before": scene_cached,
        "ladder_rungs": f"{js[0]}-{js[-1]} of {LADDER_STEPS} an octave",
        "ladder_rungs_mib": round(rungs_mib),
        "ladder_rungs_ready_s": round(rung_s, 1),
        "ladder_rungs_cached_before": rungs_cached,
        "entry_with_rungs_over_entry": round((entry_mib + rungs_mib) / entry_mib, 2),
    }
    tables = []
    base = [sys.executable, __file__, "--source", str(source), "--cache", str(cache)]
    for setting in SETTINGS:
        cmd = ["taskset", "-c", str(args.core), *base, "--child", "speed", "--setting", setting]
        cmd += ["--crops", str(args.crops), "--naive-crops", str(args.naive_crops)]
        cmd += ["--rounds", str(args.rounds)]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        speed, rates = report_speed(json.loads(out.strip().splitlines()[-1]), setting, args.size)
        figures[f"{setting}px"] = speed
        tables.append(rates)
    tables.append(aliasing())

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
        rows = []
        for p in procs:
            m = smaps(p.pid)
            shared = (m["Shared_Clean"] + m["Shared_Dirty"]) / 1024
            private = (m["Private_Clean"] + m["Private_Dirty"]) / 1024
            rows.append(
                [
                    p.pid,
                    round(m["Pss"] / 1024),
                    round(m["Rss"] / 1024),
                    round(shared),
                    round(private),
                ]
            )
            print(
                f"  pid {p.pid}: PSS {m['Pss'] / 1024:.0f} MiB, RSS {m['Rss'] / 1024:.0f} MiB "
                f"(shared {(m['Shared_Clean'] + m['Shared_Dirty']) / 1024:.0f} MiB, "
                f"private {(m['Private_Clean'] + m['Private_Dirty']) / 1024:.0f} MiB)"
            )
        tables.append(
            table(
                "two processes rendering from the one cached scene (exact filter): MiB",
                ["pid", "PSS", "RSS", "shared", "private"],
                rows,
            )
        )
    finally:
        for p in procs:
            if p.stdin:
                p.stdin.close()
            p.wait(timeout=60)
    record.write("render_bench", figures, tables)


if __name__ == "__main__":
    main()
