"""The matcher's and the hybrid's time per query against the map's area, on one core.

    python benchmarks/match_scale.py                       # 60 km2 (a real area) to a whole tile
    python benchmarks/match_scale.py --sides 1024 2048     # map sides in pixels (10 m)

The map is a real OSCD area's training date (Las Vegas, 664 x 928 px at 10 m), repeated to
each size (exact copies: the cost does not depend on the content, and a real area repeated is
what issue 52 allows for the scale of a Sentinel-2 tile, 10980 px a side). For each size:

- the matcher (``generator.match.ncc``): one template slid over the whole map, timed on
  ``--templates`` (altitude, heading) templates and multiplied by the 180 (5 altitudes x 36
  headings) a query slides; the map's turned canvases, made once a heading and kept, are
  timed apart (they are set-up, not a query's cost);
- the hybrid's check (``orchestration.mapcheck``): ``--hypotheses`` hypotheses around a
  query verified and the winner refined, the whole of it timed per query; its cost is renders
  of the camera's footprint, whatever the map's size.

torch and OpenCV at one thread. The network's own answer (milliseconds, independent of the
map) is not included.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from benchmarks.record import table, write  # noqa: E402
from generator.match.ncc import NCCMatcher, turned  # noqa: E402
from generator.render.context import RenderContext  # noqa: E402
from generator.render.renderer import Renderer  # noqa: E402
from generator.scenes.cache import PreparedScene  # noqa: E402
from generator.scenes.pyramid import image_pyramid, validity_pyramid  # noqa: E402
from protocols import Bounds, Camera, Pose, SceneDescriptor  # noqa: E402

TEMPLATES_PER_QUERY = 5 * 36


def tiled_scene(base: np.ndarray, side: int) -> PreparedScene:
    """``base`` (H, W, 3) repeated to a ``side`` x ``side`` scene at 10 m."""
    ny, nx = math.ceil(side / base.shape[0]), math.ceil(side / base.shape[1])
    rgb = np.ascontiguousarray(np.tile(base, (ny, nx, 1))[:side, :side])
    valid = np.ones((side, side), bool)
    left, top = 500_000.0, 4_000_000.0
    d = SceneDescriptor(
        id=f"tiled-{side}", crs="EPSG:32611", pixel_size=10.0, width=side, height=side,
        bounds=Bounds(left=left, bottom=top - 10.0 * side, right=left + 10.0 * side, top=top),
    )  # fmt: skip
    return PreparedScene(d, image_pyramid(rgb), valid, validity_pyramid(valid))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tiles", type=Path, default=HERE.parent.parent / "shared/data/sentinel2-oscd")
    p.add_argument("--region", default="lasvegas")
    p.add_argument("--sides", type=int, nargs="+", default=[928, 1600, 3200, 6400, 10980])
    p.add_argument("--templates", type=int, default=3, help="templates timed a size")
    p.add_argument("--queries", type=int, default=5, help="hybrid queries timed a size")
    p.add_argument("--hypotheses", type=int, default=5)
    args = p.parse_args(argv)
    import torch

    from generator.loader import open_region
    from generator.settings import load_settings
    from orchestration.mapcheck import MapCheck
    from protocols import Split

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    settings = load_settings(tiles=args.tiles, region=args.region, width=64, height=64,
                             altitude=[300, 600])  # fmt: skip
    region = open_region(settings)
    base = np.asarray(region.split(Split.train)[0].levels[0])
    test = region.split(Split.test)[0]
    cam: Camera = settings.camera
    rng = np.random.default_rng(0)
    rows = []
    figures = {}
    for side in args.sides:
        scene = tiled_scene(base, side)
        km2 = (side * 10 / 1000) ** 2
        # the matcher: set-up (the turned canvases of a few headings), then templates
        m = NCCMatcher(scene, cam, (300.0, 600.0), altitudes=5, headings=36)
        t0 = time.perf_counter()
        canvases = [turned(m.map, float(y)) for y in m.yaws[: args.templates]]
        canvas_s = (time.perf_counter() - t0) / len(canvases)
        q = cv2.cvtColor(Renderer(test, settings.render).render(
            Pose(x=float(np.mean(test.grid.bounds[::2])), y=float(np.mean(test.grid.bounds[1::2])),
                 altitude=450.0, yaw=0.3), max_invalid=None), cv2.COLOR_RGB2GRAY).astype(np.float32)  # fmt: skip
        t0 = time.perf_counter()
        for (canvas, _), alt in zip(canvases, m.altitudes, strict=False):
            s = cam.gsd(float(alt)) / 10.0
            tpl = cv2.resize(q, None, fx=s, fy=s, interpolation=cv2.INTER_LINEAR)
            cv2.minMaxLoc(cv2.matchTemplate(canvas, tpl, cv2.TM_CCOEFF_NORMED))
        template_s = (time.perf_counter() - t0) / len(canvases)
        del canvases
        matcher_s = template_s * TEMPLATES_PER_QUERY
        # the hybrid: hypotheses around a query in the middle of the map, verified, refined
        check = MapCheck(scene, RenderContext(cam, (300.0, 600.0)))
        render = Renderer(scene, RenderContext(cam, (300.0, 600.0)))
        left, bottom, right, top = scene.grid.bounds
        times = []
        for _ in range(args.queries):
            truth = Pose(x=float(rng.uniform(left + 2000, right - 2000)),
                         y=float(rng.uniform(bottom + 2000, top - 2000)), altitude=450.0,
                         yaw=float(rng.uniform(-math.pi, math.pi)))  # fmt: skip
            img = render.render(truth, max_invalid=None)
            cands = [Pose(x=truth.x + float(rng.normal(0, 400)), y=truth.y + float(rng.normal(0, 400)),
                          altitude=450.0, yaw=truth.yaw + float(rng.normal(0, 0.3)))
                     for _ in range(args.hypotheses)]  # fmt: skip
            t0 = time.perf_counter()
            check.verified(img, cands, math.log(300.0), math.log(0.5))
            times.append(time.perf_counter() - t0)
        hybrid_s = float(np.median(times))
        rows.append([side, round(km2), round(1000 * template_s, 1), round(matcher_s, 1),
                     round(canvas_s, 2), round(1000 * hybrid_s, 1), round(matcher_s / hybrid_s)])  # fmt: skip
        figures[f"matcher_s_{side}"] = round(matcher_s, 2)
        figures[f"hybrid_ms_{side}"] = round(1000 * hybrid_s, 1)
        print(f"{side:>6} px {km2:>8.0f} km2: a template {1000 * template_s:8.1f} ms, the matcher "
              f"{matcher_s:8.1f} s a query (canvas {canvas_s:.2f} s a heading, once); the hybrid "
              f"{1000 * hybrid_s:7.1f} ms a query ({args.hypotheses} hypotheses)", flush=True)  # fmt: skip
        del m, check, scene
    first, last = rows[0], rows[-1]
    figures["matcher_growth"] = round(last[3] / first[3], 1)
    figures["hybrid_growth"] = round(last[5] / first[5], 2)
    figures["area_growth"] = round(last[1] / first[1], 1)
    print(f"from {first[1]} to {last[1]} km2 ({figures['area_growth']}x the area): the matcher "
          f"{figures['matcher_growth']}x, the hybrid {figures['hybrid_growth']}x")  # fmt: skip
    write(
        "match_scale",
        figures,
        [
            table(
                "Time per query against the map's area (one core)",
                [
                    "side (px)",
                    "area (km2)",
                    "a template (ms)",
                    "matcher (s a query)",
                    "turned canvas (s a heading, once)",
                    "hybrid (ms a query)",
                    "matcher / hybrid",
                ],
                rows,
            )
        ],
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
