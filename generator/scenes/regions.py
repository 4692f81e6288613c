"""Regions: several scenes of one area on one CRS and pixel grid.

The poses that may be sampled in a region are those whose footprint is valid in
every scene, so the same pose shows the same ground in every season. A single
scene is a region of one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from generator.errors import EmptySceneError, RegionError, UnknownSceneError
from generator.scenes.cache import PreparedScene, SceneCache, cache_key, file_fingerprint
from generator.scenes.convert import Conversion, to_uint8
from generator.scenes.pyramid import Validity, validity_pyramid
from generator.scenes.sources import (
    Grid,
    ResolvedSource,
    SceneSource,
    grid_for_bounds,
    native_grid,
    read_on_grid,
    resolve,
    source_bounds,
)
from protocols import Bounds, ConversionRecord, Lookalikes, SceneDescriptor, Split


@dataclass(frozen=True)
class Region:
    name: str
    grid: Grid
    scenes: tuple[PreparedScene, ...]
    validity: Validity  # of the footprints valid in every scene

    def scene(self, scene_id: str) -> PreparedScene:
        for s in self.scenes:
            if s.id == scene_id:
                return s
        known = ", ".join(s.id for s in self.scenes)
        raise UnknownSceneError(
            f"region {self.name!r} has no scene {scene_id!r}; its scenes are: {known}"
        )

    def split(self, split: Split) -> tuple[PreparedScene, ...]:
        return tuple(s for s in self.scenes if s.descriptor.split == split)


def descriptor_for(
    scene_id: str,
    grid: Grid,
    *,
    date: object = None,
    split: Split | None = None,
    conversion: object = None,
    sources: Sequence[str] = (),
) -> SceneDescriptor:
    left, bottom, right, top = grid.bounds
    return SceneDescriptor.model_validate(
        {
            "id": scene_id,
            "crs": grid.crs,
            "bounds": Bounds(left=left, bottom=bottom, right=right, top=top),
            "pixel_size": grid.pixel_size,
            "width": grid.width,
            "height": grid.height,
            "date": date,
            "split": split,
            "conversion": conversion,
            "sources": tuple(sources),
        }
    )


def load_scene(
    source: SceneSource | ResolvedSource,
    *,
    conversion: Conversion | None = None,
    cache: SceneCache | None = None,
    grid: Grid | None = None,
    split: Split | None = None,
) -> PreparedScene:
    """Load one scene onto ``grid`` (default: its own metric grid), through the cache."""
    resolved = source if isinstance(source, ResolvedSource) else resolve(source)
    conversion = conversion or Conversion()
    cache = cache or SceneCache()
    grid = grid or native_grid(resolved)
    key = cache_key(
        {
            "kind": resolved.kind,
            "files": [file_fingerprint(f) for f in resolved.files],
            "bands": [[b.url, b.index] for b in resolved.bands],
            "quantification": resolved.quantification,
            "offset": resolved.offset,
            "conversion": None if resolved.eight_bit else conversion.__dict__,
            "grid": grid.key(),
            "id": resolved.scene_id,
            "date": resolved.date,
            "split": split,
            # a product's cloud layer (its cloudy pixels are no-data); absent from the key
            # where there is none, so entries of maskless sources keep their keys
            **(
                {"cloud_mask": [resolved.cloud_mask.url, resolved.mask_kind]}
                if resolved.cloud_mask is not None
                else {}
            ),
        }
    )

    def build() -> tuple[SceneDescriptor, np.ndarray, np.ndarray]:
        dn, valid = read_on_grid(resolved, grid)
        if resolved.eight_bit:
            rgb = np.ascontiguousarray(dn.transpose(1, 2, 0)).astype(np.uint8)
            rgb[~valid] = 0
            record = ConversionRecord(method="passthrough")
        else:
            rgb, record = to_uint8(dn, valid, conversion, resolved.quantification, resolved.offset)  # type: ignore[arg-type]
        desc = descriptor_for(
            resolved.scene_id,
            grid,
            date=resolved.date,
            split=split,
            conversion=record,
            sources=[str(f) for f in resolved.files],
        )
        return desc, rgb, valid

    return cache.get_or_build(key, build)


def common_grid(resolved: Sequence[ResolvedSource]) -> Grid:
    """One grid for all sources: the first one's CRS and resolution, over their common area.

    Pixels stay aligned with the first source's when it is projected, so a
    region of scenes already on one grid is read without resampling.
    """
    first = native_grid(resolved[0])
    res = first.pixel_size
    boxes = [source_bounds(r, first.crs) for r in resolved]
    left = max(b[0] for b in boxes)
    bottom = max(b[1] for b in boxes)
    right = min(b[2] for b in boxes)
    top = min(b[3] for b in boxes)
    if not (left < right and bottom < top):
        names = ", ".join(str(r.path) for r in resolved)
        raise RegionError(
            f"the scenes {names} do not overlap; a region's scenes must show one area"
        )
    ox, oy = first.transform.c, first.transform.f
    left = ox + math.ceil((left - ox) / res - 1e-6) * res
    top = oy - math.ceil((oy - top) / res - 1e-6) * res
    return grid_for_bounds(first.crs, (left, bottom, right, top), res)


def build_region(
    name: str,
    sources: Sequence[SceneSource | ResolvedSource],
    *,
    splits: Sequence[Split | None] | None = None,
    conversion: Conversion | None = None,
    cache: SceneCache | None = None,
) -> Region:
    """Load every source onto one common grid and intersect their validity."""
    if not sources:
        raise RegionError(f"region {name!r} has no scenes")
    resolved = [s if isinstance(s, ResolvedSource) else resolve(s) for s in sources]
    ids = [r.scene_id for r in resolved]
    if len(set(ids)) != len(ids):
        raise RegionError(
            f"region {name!r} has repeated scene ids {ids}; give each scene a scene_id"
        )
    grid = common_grid(resolved)
    splits = list(splits) if splits is not None else [None] * len(resolved)
    cache = cache or SceneCache()
    scenes = tuple(
        load_scene(r, conversion=conversion, cache=cache, grid=grid, split=sp)
        for r, sp in zip(resolved, splits, strict=True)
    )
    return region_of(name, grid, scenes, cache)


def region_of(
    name: str, grid: Grid, scenes: Sequence[PreparedScene], cache: SceneCache | None = None
) -> Region:
    """A region of prepared scenes on ``grid``; its validity is cached when the scenes are."""
    if len(scenes) == 1:
        return Region(name, grid, tuple(scenes), scenes[0].validity)

    def common() -> np.ndarray:
        valid = np.logical_and.reduce([np.asarray(s.valid) for s in scenes])
        if not valid.any():
            raise EmptySceneError(
                name,
                "has no pixel that is valid in every scene",
                "check that the scenes cover the same area",
            )
        return valid

    paths = [s.path for s in scenes]
    if cache is None or any(p is None for p in paths):
        return Region(name, grid, tuple(scenes), validity_pyramid(common()))
    key = cache_key({"region": sorted(p.name for p in paths if p is not None)})
    return Region(name, grid, tuple(scenes), cache.validity(key, common))


MAX_REPEAT = 8  # copies a side: a 10 km area 8 x 8 is 80 km, 64 times the pixels


def repeated(
    region: Region,
    repeat: tuple[int, int],
    by_date: bool = False,
    cache: SceneCache | None = None,
) -> Region:
    """``region`` repeated ``repeat`` = (rows, cols) times on a grid that many times larger
    (its top-left corner the region's): a many-valued truth known by construction, each
    scene's descriptor recording the copies (``Lookalikes``). Exact copies by default; with
    ``by_date`` copy (i, j) shows, in every scene of a split, that split's date number
    ``(i * cols + j) % n`` (the same place on another date; the test dates never enter a
    training scene). Fixed a copy, not turned a scene: were each scene's copies its dates in
    turn, a date's crop of a place would lie at every copy somewhere in the split, and the
    copies would be exact again for a network trained on all of it; fixed, each copy is told
    from the others only by what differs between the dates."""
    rows, cols = repeat
    if not (1 <= rows <= MAX_REPEAT and 1 <= cols <= MAX_REPEAT) or rows * cols < 2:
        raise RegionError(
            f"region {region.name!r}: repeat {list(repeat)}: give rows and columns from 1 to "
            f"{MAX_REPEAT}, at least two copies in all"
        )
    if by_date:
        for split in {s.descriptor.split for s in region.scenes}:
            ids = [s.descriptor.id for s in region.scenes if s.descriptor.split == split]
            if len(ids) < 2:
                raise RegionError(
                    f"region {region.name!r}: repeat_dates, but its {split} split has one "
                    f"date ({ids[0]}), so its copies would be exact: give the split more dates, "
                    "or repeat_dates false for exact copies"
                )
    g = region.grid
    grid = Grid(g.crs, g.transform, g.width * cols, g.height * rows)
    w, h = g.width * g.pixel_size, g.height * g.pixel_size
    left, _, _, top = g.bounds
    centres = tuple(
        (left + (j + 0.5) * w, top - (i + 0.5) * h) for i in range(rows) for j in range(cols)
    )
    how = f"the area repeated {rows} x {cols}, " + (
        "each copy one date of the same split, fixed a copy" if by_date else "exact copies"
    )
    group = Lookalikes(width=w, height=h, centres=centres, how=how)
    cache = cache or SceneCache()
    scenes = []
    for scene in region.scenes:
        same = [s for s in region.scenes if s.descriptor.split == scene.descriptor.split]
        sources = [same[c % len(same)] if by_date else scene for c in range(rows * cols)]
        key = cache_key(
            {
                "repeat": [rows, cols],
                "by_date": by_date,
                "scene": scene.id,
                "of": [s.path.name if s.path is not None else s.id for s in sources],
            }
        )

        def build(
            scene: PreparedScene = scene, sources: list[PreparedScene] = sources
        ) -> tuple[SceneDescriptor, np.ndarray, np.ndarray]:
            rgb = np.zeros((grid.height, grid.width, 3), np.uint8)
            valid = np.zeros((grid.height, grid.width), bool)
            for c, src in enumerate(sources):
                i, j = divmod(c, cols)
                win = np.s_[i * g.height : (i + 1) * g.height, j * g.width : (j + 1) * g.width]
                rgb[win] = np.asarray(src.levels[0])
                valid[win] = np.asarray(src.valid)
            d = scene.descriptor
            desc = descriptor_for(
                d.id, grid, date=d.date, split=d.split, conversion=d.conversion,
                sources=list(d.sources),
            ).model_copy(update={"lookalikes": (group,)})  # fmt: skip
            return desc, rgb, valid

        scenes.append(cache.get_or_build(key, build))
    return region_of(region.name, grid, scenes, cache)
