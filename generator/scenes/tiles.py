"""The tiles folder: region manifests, discovered regions, and train/test splits by scene.

A tiles folder holds one sub-folder per region. A region folder either has a
manifest (``region.yaml`` or ``region.json``) listing its scenes, or is
discovered: every sub-folder holding Sentinel-2 band files, every SAFE product
and every GeoTIFF in it is a scene (so ``../shared/data/sentinel2-oscd`` works as
a tiles folder with no manifest). Region names are looked up among the folders
that exist; a name never becomes a path by itself.

Scenes without an explicit split are split at random from a seed so that every
season with two or more scenes appears in both training and test, as the paper
does. The paper's setups are selections on top: ``train_seasons`` and
``test_seasons`` keep only scenes of those seasons in each split, and
``max_cloud_cover`` drops cloudier scenes.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import re
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, replace
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from generator.errors import ConfigError
from generator.scenes.cache import SceneCache
from generator.scenes.convert import Conversion
from generator.scenes.regions import Region, build_region, repeated
from generator.scenes.sources import SceneSource, SourceKind, resolve
from generator.scenes.synthetic import SyntheticConfig
from protocols import Split, first_error

log = logging.getLogger("hinted.tiles")
MANIFEST_NAMES = ("region.yaml", "region.yml", "region.json")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")
_BAND = re.compile(r"_B0[234](_10m)?\.(tif|tiff|jp2)$", re.IGNORECASE)


class Season(StrEnum):
    winter = "winter"
    spring = "spring"
    summer = "summer"
    autumn = "autumn"


def season_of(date: dt.date, southern: bool = False) -> Season:
    """Meteorological season: December to February is northern winter (southern summer)."""
    order = (Season.winter, Season.spring, Season.summer, Season.autumn)
    k = (date.month % 12) // 3
    return order[(k + 2) % 4] if southern else order[k]


class SceneEntry(BaseModel):
    model_config = ConfigDict(extra="forbid")

    path: str = Field(description="relative to the manifest's folder")
    id: str | None = None
    kind: SourceKind | None = None
    date: dt.date | None = None
    split: Split | None = None
    band_order: tuple[int, int, int] | None = None
    quantification: float | None = Field(None, gt=0)
    offset: float | None = None
    cloud_cover: float | None = Field(None, ge=0, le=100, description="percent")
    # recorded by sentinel-fetch prepare, for the record: the generator reads the product itself
    tile: str | None = Field(None, description="MGRS tile, e.g. 18TXR")
    level: Literal["L1C", "L2A"] | None = None
    processing_baseline: str | None = None


class RegionManifest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str
    description: str = ""
    hemisphere: Literal["north", "south"] = "north"
    altitude: tuple[float, float] | None = Field(
        None, description="suggested altitude range, metres"
    )
    split_seed: int = 0
    test_fraction: float = Field(0.5, gt=0, lt=1)
    scenes: list[SceneEntry] = Field(min_length=1)
    # a many-valued truth known by construction: the area repeated [rows, cols] times on a
    # larger grid (generator.scenes.regions.repeated), exact copies or, with repeat_dates, each copy
    # one date of the same split
    repeat: tuple[Annotated[int, Field(ge=1, le=8)], Annotated[int, Field(ge=1, le=8)]] | None = (
        None
    )
    repeat_dates: bool = False

    @model_validator(mode="after")
    def _copies(self) -> RegionManifest:
        if self.repeat is not None and self.repeat[0] * self.repeat[1] < 2:
            raise ValueError("repeat [1, 1] makes no copy: give at least two copies in all")
        return self


def _check_name(name: str) -> None:
    if not _NAME.match(name):
        raise ConfigError(
            f"region name {name!r} is not a plain folder name (letters, digits, '.', '_', '-'); "
            "name a sub-folder of the tiles folder"
        )


def list_regions(tiles: Path) -> list[str]:
    if not tiles.is_dir():
        raise ConfigError(
            f"tiles folder {tiles} does not exist; create it or point HINTED_TILES elsewhere"
        )
    return sorted(
        p.name for p in tiles.iterdir() if p.is_dir() and _NAME.match(p.name) and _has_scenes(p)
    )


def _has_scenes(folder: Path) -> bool:
    return any((folder / m).is_file() for m in MANIFEST_NAMES) or bool(_discover(folder))


def _discover(folder: Path) -> list[SceneEntry]:
    entries = []
    for p in sorted(folder.iterdir()):
        if (
            (
                p.is_dir()
                and (p.suffix.upper() == ".SAFE" or any(_BAND.search(f.name) for f in p.iterdir()))
            )
            or (
                p.is_file()
                and (p.suffix.lower() in (".tif", ".tiff") or p.name.upper().endswith(".SAFE.ZIP"))
            )
            or (p.is_file() and p.suffix.lower() == ".zip" and p.name.startswith("S2"))
        ):
            entries.append(SceneEntry(path=p.name))
    return entries


def load_manifest(tiles: Path, name: str) -> tuple[RegionManifest, Path]:
    """The region's manifest (or the one discovered from its files) and its folder."""
    _check_name(name)
    known = list_regions(tiles)
    if name not in known:
        raise ConfigError(
            f"no region {name!r} in tiles folder {tiles}; regions there: {', '.join(known) or 'none'}"
        )
    folder = tiles / name
    for m in MANIFEST_NAMES:
        path = folder / m
        if path.is_file():
            try:
                doc = (
                    yaml.safe_load(path.read_text())
                    if path.suffix != ".json"
                    else json.loads(path.read_text())
                )
                if doc is not None and not isinstance(doc, dict):
                    raise ConfigError(f"{path}: not a valid region manifest (not a mapping)")
                manifest = RegionManifest.model_validate({"name": name, **(doc or {})})
            except ValidationError as e:
                raise ConfigError(
                    f"{path}: not a valid region manifest: {first_error(e, 'the file')}"
                ) from None
            except (yaml.YAMLError, ValueError, TypeError, RecursionError) as e:
                # ValueError: a JSON error, or an integer of more digits than Python converts
                first = str(e).splitlines()[0][:300]
                raise ConfigError(f"{path}: not a valid region manifest ({first})") from None
            return manifest, folder
    return RegionManifest(name=name, scenes=_discover(folder)), folder


def assign_splits(
    dates: Sequence[dt.date | None],
    explicit: Sequence[Split | None],
    *,
    seed: int = 0,
    test_fraction: float = 0.5,
    southern: bool = False,
) -> list[Split]:
    """A split for every scene: explicit ones kept, the others drawn season by season."""
    out: list[Split | None] = list(explicit)
    free = [i for i, s in enumerate(out) if s is None]
    if not free:
        return [s for s in out if s is not None]
    rng = np.random.default_rng(seed)
    by_season: dict[object, list[int]] = defaultdict(list)
    for i in free:
        d = dates[i]
        by_season[season_of(d, southern) if d else None].append(i)
    singles: list[int] = []
    for members in by_season.values():
        if len(members) < 2:
            singles.extend(members)
            continue
        order = [members[j] for j in rng.permutation(len(members))]
        n_test = min(len(order) - 1, max(1, round(test_fraction * len(order))))
        for j, i in enumerate(order):
            out[i] = Split.test if j < n_test else Split.train
    if singles:
        # seasons seen once cannot be in both splits; still, both splits get scenes
        order = [singles[j] for j in rng.permutation(len(singles))]
        have = {s for s in out if s is not None}
        for i in order:
            if Split.train not in have:
                out[i] = Split.train
            elif Split.test not in have:
                out[i] = Split.test
            else:
                out[i] = Split.test if rng.random() < test_fraction else Split.train
            have.add(out[i])
        log.info(
            "%d scene(s) are the only one of their season: split without a seasonal match",
            len(singles),
        )
    return [s if s is not None else Split.train for s in out]


def select(
    dates: Sequence[dt.date | None],
    splits: Sequence[Split],
    clouds: Sequence[float | None],
    *,
    train_seasons: Sequence[Season] | None = None,
    test_seasons: Sequence[Season] | None = None,
    max_cloud_cover: float | None = None,
    southern: bool = False,
) -> list[bool]:
    """Which scenes a setup keeps: by season per split, and by cloud cover."""
    keep = []
    for d, sp, c in zip(dates, splits, clouds, strict=True):
        seasons = train_seasons if sp == Split.train else test_seasons
        ok = True
        if seasons is not None:
            ok = d is not None and season_of(d, southern) in seasons
        if max_cloud_cover is not None and c is not None and c > max_cloud_cover:
            ok = False
        keep.append(ok)
    return keep


def sources_of(manifest: RegionManifest, folder: Path) -> list[SceneSource]:
    out = []
    for e in manifest.scenes:
        path = (folder / e.path).resolve()
        if not path.is_relative_to(folder.resolve()):
            raise ConfigError(f"{folder}: scene path {e.path!r} leaves the region folder")
        out.append(
            SceneSource(
                path,
                kind=e.kind,
                band_order=e.band_order,
                date=e.date,
                quantification=e.quantification,
                offset=e.offset,
                scene_id=e.id,
            )
        )
    return out


@dataclass(frozen=True)
class Setup:
    """A paper setup: which scenes of a region train and test (see the module docstring)."""

    train_seasons: tuple[Season, ...] | None = None
    test_seasons: tuple[Season, ...] | None = None
    max_cloud_cover: float | None = None
    split_seed: int | None = None  # None: the manifest's


def region_from_tiles(
    tiles: Path,
    name: str,
    setup: Setup = Setup(),
    *,
    conversion: Conversion | None = None,
    cache: SceneCache | None = None,
    repeat: tuple[int, int] | None = None,
    repeat_dates: bool | None = None,
) -> Region:
    """The region ``name`` of the tiles folder, its scenes chosen by ``setup``; ``repeat``
    and ``repeat_dates``, where given, stand for the manifest's (the same area repeated on a
    larger grid without a manifest of its own)."""
    manifest, folder = load_manifest(tiles, name)
    sources = sources_of(manifest, folder)
    resolved = [resolve(s) for s in sources]
    dates = [r.date for r in resolved]
    southern = manifest.hemisphere == "south"
    seed = setup.split_seed if setup.split_seed is not None else manifest.split_seed
    splits = assign_splits(
        dates,
        [e.split for e in manifest.scenes],
        seed=seed,
        test_fraction=manifest.test_fraction,
        southern=southern,
    )
    clouds = [
        e.cloud_cover if e.cloud_cover is not None else _cloud(r.metadata)
        for e, r in zip(manifest.scenes, resolved, strict=True)
    ]
    keep = select(
        dates,
        splits,
        clouds,
        train_seasons=setup.train_seasons,
        test_seasons=setup.test_seasons,
        max_cloud_cover=setup.max_cloud_cover,
        southern=southern,
    )
    chosen = [(r, sp) for r, sp, k in zip(resolved, splits, keep, strict=True) if k]
    if not any(sp == Split.train for _, sp in chosen) or not any(
        sp == Split.test for _, sp in chosen
    ):
        raise ConfigError(
            f"region {name!r}: the setup {setup} leaves no training or no test scene "
            f"(scenes: {[(r.scene_id, str(d), sp.value) for r, d, sp in zip(resolved, dates, splits, strict=True)]})"
        )
    region = build_region(
        name,
        [r for r, _ in chosen],
        splits=[sp for _, sp in chosen],
        conversion=conversion,
        cache=cache,
    )
    repeat = repeat if repeat is not None else manifest.repeat
    by_date = repeat_dates if repeat_dates is not None else manifest.repeat_dates
    if repeat is not None:
        region = repeated(region, repeat, by_date, cache)
    elif repeat_dates:
        raise ConfigError(
            f"region {name!r}: repeat_dates without repeat: give repeat (rows,cols) as well"
        )
    return region


def _cloud(meta: dict[str, str]) -> float | None:
    try:
        return float(meta["cloud_cover"])
    except (KeyError, ValueError):
        return None


def synthetic_setup(cfg: SyntheticConfig, setup: Setup) -> SyntheticConfig:
    """The synthetic region's dates that a setup keeps (their splits are fixed in the config)."""
    dates = [d.date for d in cfg.dates]
    splits = [d.split or Split.train for d in cfg.dates]
    keep = select(
        dates,
        splits,
        [None] * len(dates),
        train_seasons=setup.train_seasons,
        test_seasons=setup.test_seasons,
    )
    kept = tuple(d for d, k in zip(cfg.dates, keep, strict=True) if k)
    if not any(d.split == Split.train for d in kept) or not any(
        d.split == Split.test for d in kept
    ):
        raise ConfigError(
            f"the setup {setup} leaves the synthetic region without training or test dates"
        )
    return replace(cfg, dates=kept)
