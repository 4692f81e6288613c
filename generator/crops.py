"""``hinted-crops``: render sample crops of a region into a folder.

The same random poses are rendered on every scene of the region, so the images
show one place on each date. By default the region is the built-in synthetic one.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from generator.cache import SceneCache
from generator.camera import PoseSampler
from generator.convert import Conversion
from generator.errors import GeneratorError
from generator.regions import Region, build_region
from generator.render import Renderer
from generator.scenes import SceneSource
from generator.synthetic import SyntheticConfig, synthetic_region
from protocols import Camera

log = logging.getLogger("hinted.crops")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hinted-crops", description=__doc__.splitlines()[0])
    p.add_argument(
        "--out", type=Path, default=Path("crops"), help="output folder (default: ./crops)"
    )
    p.add_argument("--count", type=int, default=8, help="poses to render (default: 8)")
    p.add_argument("--seed", type=int, default=0, help="pose seed (default: 0)")
    p.add_argument(
        "--source",
        type=Path,
        action="append",
        help="a scene source (GeoTIFF, band folder, SAFE folder or zip, 8-bit RGB); repeat for "
        "several dates of one area. Default: the built-in synthetic region",
    )
    p.add_argument(
        "--altitude", type=float, nargs=2, metavar=("MIN", "MAX"), default=(2000.0, 3000.0)
    )
    p.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), default=(224, 224))
    p.add_argument("--hfov", type=float, default=100.0, help="horizontal field of view, degrees")
    p.add_argument("--cache", type=Path, default=None, help="scene cache folder")
    p.add_argument("--synthetic-size", type=int, default=None, help="synthetic region side, pixels")
    p.add_argument("--stretch", choices=["range", "percentile"], default="range")
    return p


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    args = _parser().parse_args(argv)
    if args.count < 1:
        print("hinted-crops: --count must be at least 1", file=sys.stderr)
        return 2
    cache = SceneCache(args.cache)
    conversion = Conversion(method=args.stretch)
    t0 = time.perf_counter()
    try:
        camera = Camera(width=args.size[0], height=args.size[1], hfov_deg=args.hfov)
        region: Region
        if args.source:
            region = build_region(
                "custom", [SceneSource(s) for s in args.source], conversion=conversion, cache=cache
            )
        else:
            cfg = SyntheticConfig()
            if args.synthetic_size:
                cfg = replace(
                    cfg, size=args.synthetic_size, lookalike_px=max(64, args.synthetic_size // 5)
                )
            log.info(
                "loading the built-in synthetic region (%d dates; first run generates it)",
                len(cfg.dates),
            )
            region = synthetic_region(cfg, conversion, cache)
        sampler = PoseSampler(
            camera, region.grid, region.validity, tuple(args.altitude), name=region.name
        )
        poses = sampler.sample_many(args.seed, args.count)
        args.out.mkdir(parents=True, exist_ok=True)
        rows = []
        for scene in region.scenes:
            batch = Renderer(scene, camera).render_batch(poses, max_invalid=None)
            for i, crop in enumerate(batch):
                cv2.imwrite(
                    str(args.out / f"{scene.id}_{i:03d}.png"), cv2.cvtColor(crop, cv2.COLOR_RGB2BGR)
                )
            rows.append(np.concatenate(list(batch), axis=1))
        sheet = np.concatenate(rows, axis=0)
        cv2.imwrite(str(args.out / "sheet.png"), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
        meta = {
            "region": region.name,
            "camera": camera.model_dump(),
            "scenes": [s.descriptor.model_dump(mode="json") for s in region.scenes],
            "poses": [
                {**p.model_dump(), "yaw_deg": math.degrees(p.yaw), "file_index": i}
                for i, p in enumerate(poses)
            ],
        }
        (args.out / "poses.json").write_text(json.dumps(meta, indent=1))
    except (GeneratorError, ValueError) as e:
        print(f"hinted-crops: {e}", file=sys.stderr)
        return 1
    n = len(poses) * len(region.scenes)
    print(
        f"wrote {n} crops ({len(poses)} poses x {len(region.scenes)} scenes) of region "
        f"{region.name!r} to {args.out.resolve()} in {time.perf_counter() - t0:.1f} s; "
        f"contact sheet: {(args.out / 'sheet.png').resolve()}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
