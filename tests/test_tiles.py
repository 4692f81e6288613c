"""Region manifests, discovered regions, seasonal splits and the paper's setups."""

import datetime as dt
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from generator.errors import ConfigError
from generator.scenes.cache import SceneCache
from generator.scenes.synthetic import SyntheticConfig
from generator.scenes.tiles import (
    Season,
    Setup,
    assign_splits,
    list_regions,
    load_manifest,
    region_from_tiles,
    season_of,
    select,
    synthetic_setup,
)
from protocols import Split
from tests.conftest import SHARED_DATA, write_tif

D = dt.date


def test_seasons_flip_in_the_southern_hemisphere() -> None:
    assert season_of(D(2021, 1, 5)) == Season.winter and season_of(D(2021, 12, 1)) == Season.winter
    assert season_of(D(2021, 7, 5)) == Season.summer and season_of(D(2021, 10, 5)) == Season.autumn
    assert season_of(D(2021, 1, 5), southern=True) == Season.summer


def test_drawn_split_puts_every_season_in_both_splits() -> None:
    dates = [D(2020, m, 1) for m in (1, 2, 4, 5, 7, 8, 10, 11)] + [D(2021, 7, 9), D(2021, 1, 9)]
    for seed in range(10):
        splits = assign_splits(dates, [None] * len(dates), seed=seed)
        for season in Season:
            got = {sp for d, sp in zip(dates, splits, strict=True) if season_of(d) == season}
            assert got == {Split.train, Split.test}
    assert assign_splits(dates, [None] * 10, seed=3) == assign_splits(dates, [None] * 10, seed=3)
    assert len({tuple(assign_splits(dates, [None] * 10, seed=s)) for s in range(10)}) > 1


def test_explicit_splits_are_kept_and_lone_seasons_still_fill_both_splits() -> None:
    dates = [D(2015, 7, 4), D(2018, 2, 11)]
    assert sorted(assign_splits(dates, [None, None], seed=0)) == [Split.test, Split.train]
    assert assign_splits(dates, [Split.test, None], seed=0) == [Split.test, Split.train]


def test_setups_select_by_season_and_cloud_cover() -> None:
    dates = [D(2020, 1, 1), D(2020, 7, 1), D(2021, 1, 1), D(2021, 7, 1)]
    splits = [Split.train, Split.train, Split.test, Split.test]
    clouds = [5.0, 60.0, None, 10.0]
    # train and test on summer only
    assert select(
        dates, splits, clouds, train_seasons=[Season.summer], test_seasons=[Season.summer]
    ) == [
        False,
        True,
        False,
        True,
    ]
    # train on all, test on winter
    assert select(dates, splits, clouds, test_seasons=[Season.winter]) == [True, True, True, False]
    # clear scenes only (unknown cover is kept)
    assert select(dates, splits, clouds, max_cloud_cover=20) == [True, False, True, True]


def test_synthetic_setup_keeps_its_fixed_splits() -> None:
    cfg = synthetic_setup(
        SyntheticConfig(), Setup(train_seasons=(Season.summer,), test_seasons=(Season.summer,))
    )
    assert [d.date.month for d in cfg.dates] == [7, 8]
    with pytest.raises(ConfigError, match="without training or test dates"):
        synthetic_setup(SyntheticConfig(), Setup(train_seasons=(Season.summer,), test_seasons=()))


@pytest.fixture
def tiles(tmp_path: Path, fake_dn: np.ndarray) -> Path:
    root = tmp_path / "tiles"
    area = root / "area"
    area.mkdir(parents=True)
    for i in range(4):
        write_tif(area / f"scene{i}.tif", fake_dn, descriptions=("B04", "B03", "B02"))
    (area / "region.yaml").write_text(
        "description: four dates\nsplit_seed: 1\nscenes:\n"
        + "".join(
            f"  - {{path: scene{i}.tif, id: s{i}, date: '{d}', cloud_cover: {c}}}\n"
            for i, (d, c) in enumerate(
                zip(
                    ("2020-01-10", "2020-07-10", "2021-01-10", "2021-07-10"),
                    (0, 50, 5, 5),
                    strict=True,
                )
            )
        )
    )
    (root / "empty").mkdir()
    return root


def test_manifest_region_loads_with_drawn_splits(tiles: Path, tmp_path: Path) -> None:
    assert list_regions(tiles) == ["area"]
    manifest, _ = load_manifest(tiles, "area")
    assert manifest.description == "four dates" and len(manifest.scenes) == 4
    region = region_from_tiles(tiles, "area", cache=SceneCache(tmp_path / "c"))
    assert [s.id for s in region.scenes] == ["s0", "s1", "s2", "s3"]
    by_season: dict[int, set[Split]] = {}
    for s in region.scenes:
        assert s.descriptor.split is not None and s.descriptor.date is not None
        by_season.setdefault(s.descriptor.date.month, set()).add(s.descriptor.split)
    assert by_season == {1: {Split.train, Split.test}, 7: {Split.train, Split.test}}
    clear = region_from_tiles(
        tiles, "area", Setup(max_cloud_cover=10), cache=SceneCache(tmp_path / "c")
    )
    assert "s1" not in {s.id for s in clear.scenes}


def test_bad_region_names_and_manifests_are_clear_errors(tiles: Path) -> None:
    with pytest.raises(ConfigError, match="not a plain folder name"):
        load_manifest(tiles, "../etc")
    with pytest.raises(
        ConfigError, match=r"no region 'nope' in tiles folder .*regions there: area"
    ):
        load_manifest(tiles, "nope")
    (tiles / "area" / "region.yaml").write_text("scenes: [{path: x.tif, colour: red}]\n")
    with pytest.raises(ConfigError, match=r"region\.yaml: not a valid region manifest"):
        load_manifest(tiles, "area")
    (tiles / "area" / "region.yaml").write_text("scenes: [{path: ../../outside.tif}]\n")
    with pytest.raises(ConfigError, match="leaves the region folder"):
        region_from_tiles(tiles, "area")


def test_band_folders_are_discovered_without_a_manifest(
    make_bands: Callable[..., Path], fake_dn: np.ndarray, tmp_path: Path
) -> None:
    make_bands(fake_dn, name="imgs_1")
    make_bands(fake_dn, name="imgs_2", date=None)  # dates.txt is shared
    region = region_from_tiles(tmp_path, "area", cache=SceneCache(tmp_path / "c"))
    dates = {s.id: s.descriptor.date for s in region.scenes}
    assert dates == {"area-imgs_1": D(2015, 7, 4), "area-imgs_2": D(2018, 2, 11)}
    assert {s.descriptor.split for s in region.scenes} == {Split.train, Split.test}


OSCD = SHARED_DATA / "sentinel2-oscd"


@pytest.mark.skipif(not OSCD.is_dir(), reason=f"{OSCD} is absent")
def test_shared_samples_work_as_a_tiles_folder() -> None:
    assert list_regions(OSCD) == ["dubai", "lasvegas", "mumbai", "pisa"]
    manifest, _ = load_manifest(OSCD, "mumbai")
    assert [e.path for e in manifest.scenes] == ["imgs_1", "imgs_2"]


def test_the_manifest_example_in_tiles_readme_is_valid() -> None:
    import re

    import yaml

    from generator.scenes.tiles import RegionManifest

    text = (Path(__file__).resolve().parents[1] / "tiles" / "README.md").read_text()
    block = re.search(r"```yaml\n(.*?)```", text, re.S)
    assert block is not None
    m = RegionManifest.model_validate({"name": "montreal", **yaml.safe_load(block.group(1))})
    assert m.scenes[1].band_order == (3, 2, 1) and m.scenes[1].date == D(2022, 2, 9)
