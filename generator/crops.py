"""``hinted-crops``: render sample crops of a region into a folder.

The same random poses (drawn from ``--seed``) are rendered on every scene of the region,
so the images show one place on each date; with ``--augment`` or ``--clouds`` each crop
is given the look a training sample of its seed would have (``generator/render/looks.py``),
what training sees. The region and camera settings are the
generator's (the same names, ``HINTED_*`` variables and ``--config`` file), so the same
settings render the same region as ``hinted-generator``; by default the built-in
synthetic one. ``--size W H``, ``--hfov`` and ``--cache`` are the older spellings of
``--width W --height H``, ``--hfov-deg`` and ``--cache-dir``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from generator.errors import GeneratorError
from generator.loader import open_region
from generator.render.camera import PoseSampler
from generator.render.looks import LookPainter, draw_looks
from generator.render.renderer import Renderer
from generator.scenes.cache import SceneCache
from generator.scenes.regions import Region, build_region
from generator.scenes.sources import SceneSource
from generator.settings import (
    CAMERA_FIELDS,
    LOOK_FIELDS,
    SOURCE_FIELDS,
    GeneratorSettings,
    load_settings,
)
from protocols.settings import SettingsError, add_setting_flags, flags_of

log = logging.getLogger("hinted.crops")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hinted-crops",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--out", type=Path, default=Path("crops"), help="output folder (default: ./crops)"
    )
    p.add_argument("--count", type=int, default=8, help="poses to render (default: 8)")
    p.add_argument(
        "--source",
        type=Path,
        action="append",
        help="a scene source (GeoTIFF, band folder, SAFE folder or zip, 8-bit RGB); repeat for "
        "several dates of one area. Default: the region of the settings below (--tiles and "
        "--region, else the built-in synthetic region)",
    )
    p.add_argument("--config", type=Path, default=None, help="YAML or JSON generator settings")
    # the generator's settings, with the generator's names: the same settings, the same region
    add_setting_flags(
        p,
        GeneratorSettings,
        only=(*SOURCE_FIELDS, *CAMERA_FIELDS, *LOOK_FIELDS, "seed"),
        aliases={"hfov_deg": ["--hfov"], "cache_dir": ["--cache"]},
    )
    p.add_argument(
        "--size",
        type=int,
        nargs=2,
        metavar=("W", "H"),
        default=None,
        help="deprecated: --width W --height H",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    args = _parser().parse_args(argv)
    if args.count < 1:
        print("hinted-crops: --count must be at least 1", file=sys.stderr)
        return 2
    flags = flags_of(args, GeneratorSettings)
    if args.size is not None:
        flags.setdefault("width", args.size[0])
        flags.setdefault("height", args.size[1])
    try:
        settings = load_settings(args.config, **flags)
    except SettingsError as e:
        print(f"hinted-crops: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        camera = settings.camera
        region: Region
        if args.source:
            region = build_region(
                "custom",
                [SceneSource(s) for s in args.source],
                conversion=settings.conversion,
                cache=SceneCache(settings.cache_dir),
            )
        else:
            if settings.tiles is None:
                log.info("loading the built-in synthetic region (the first run generates it)")
            region = open_region(settings)
        sampler = PoseSampler(
            camera,
            region.grid,
            region.validity,
            settings.altitude,
            settings.max_invalid,
            name=region.name,
        )
        poses = sampler.sample_many(settings.seed, args.count)
        args.out.mkdir(parents=True, exist_ok=True)
        rows = []
        aug = settings.augmentation
        painter = LookPainter({s.id: s for s in region.scenes}, camera)
        looks_of: dict[str, list[object]] = {}
        for scene in region.scenes:
            batch = Renderer(scene, settings.render).render_batch(poses, max_invalid=None)
            if aug is not None:  # each pose's seed: the run's seed and the pose's index
                others = [  # as in training: a date of the same split lends its colours
                    s.id for s in region.scenes
                    if s.id != scene.id and s.descriptor.split == scene.descriptor.split
                ]  # fmt: skip
                seeds = [
                    int(np.random.SeedSequence([settings.seed, i]).generate_state(1)[0])
                    for i in range(len(batch))
                ]
                looks = draw_looks(aug, seeds, [others] * len(seeds))
                painter.apply_many(batch, looks, poses, [scene.id] * len(seeds), seeds)
                looks_of[scene.id] = [
                    look.model_dump(mode="json", exclude_defaults=True) if look else None
                    for look in looks
                ]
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
            "augmentation": aug.model_dump(mode="json") if aug is not None else None,
            "looks": looks_of or None,  # by scene, by pose: what each crop was given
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
