"""The built-in synthetic region, at a reduced size so the tests stay quick."""

import math
from dataclasses import replace

import numpy as np
import pytest

from generator.render.camera import PoseSampler
from generator.render.context import RenderContext
from generator.render.renderer import Renderer
from generator.scenes.cache import SceneCache
from generator.scenes.synthetic import (
    DEFAULT_DATES,
    SyntheticConfig,
    lookalike_centres,
    render_date,
    synthetic_region,
)
from protocols import Camera, Pose, Split

SMALL = SyntheticConfig(size=1024, lookalike_px=320, n_towns=2, dates=DEFAULT_DATES[1:3])
CAM = Camera(width=96, height=96)


def test_default_region_is_large_enough_for_default_altitudes() -> None:
    cfg = SyntheticConfig()
    assert cfg.size * cfg.pixel_size >= 40_000
    assert len(cfg.dates) >= 4 and {d.split for d in cfg.dates} == {Split.train, Split.test}
    # every season is in both splits, as the paper splits its scenes
    from generator.scenes.tiles import season_of

    for split in (Split.train, Split.test):
        assert {season_of(d.date) for d in cfg.dates if d.split == split} == {
            "winter",
            "spring",
            "summer",
            "autumn",
        }
    # the rotated footprint at 3 km (diagonal about 3.4 x altitude) has room to move
    assert cfg.size * cfg.pixel_size / 3 > 3.4 * 3000


def test_digital_numbers_are_16_bit_and_deterministic() -> None:
    a = render_date(SMALL, SMALL.dates[0])
    assert a.dtype == np.uint16 and a.shape == (3, 1024, 1024) and a.min() >= 1
    assert np.array_equal(a, render_date(SMALL, SMALL.dates[0]))
    other = render_date(replace(SMALL, seed=1), SMALL.dates[0])
    assert np.abs(a.astype(int) - other).mean() > 100


@pytest.fixture(scope="module")
def region(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    return synthetic_region(SMALL, cache=SceneCache(tmp_path_factory.mktemp("cache")))


def test_region_is_georeferenced_with_one_scene_per_date(region) -> None:  # type: ignore[no-untyped-def]
    assert [s.descriptor.date for s in region.scenes] == [d.date for d in SMALL.dates]
    d = region.scenes[0].descriptor
    assert d.crs == "EPSG:32618" and d.pixel_size == 10.0 and d.width == 1024
    assert d.bounds.left == SMALL.origin[0] and d.bounds.top == SMALL.origin[1]


def test_lookalike_places_are_nearly_identical_and_ordinary_places_differ(region) -> None:  # type: ignore[no-untyped-def]
    centres = lookalike_centres(SMALL)
    assert len(centres) == 3
    r = Renderer(region.scenes[0], RenderContext(CAM))
    # 600 m altitude: the 1.4 km footprint fits well inside a 3.2 km patch
    twins = [r.render(Pose(x=x, y=y, altitude=600.0, yaw=0.7)).astype(int) for x, y in centres]
    sampler = PoseSampler(CAM, region.grid, region.validity, (600.0, 600.0))
    others = [r.render(p).astype(int) for p in sampler.sample_many(5, 6)]
    twin_diff = max(np.abs(twins[0] - t).mean() for t in twins[1:])
    other_diff = min(np.abs(a - b).mean() for i, a in enumerate(others) for b in others[i + 1 :])
    assert twin_diff < 1.0
    assert other_diff > 8 * max(twin_diff, 1.0)


def test_dates_differ_as_seasons_do_and_from_place_to_place(region) -> None:  # type: ignore[no-untyped-def]
    spring, summer = (np.asarray(s.levels[0]).astype(int) for s in region.scenes)
    diff = np.abs(spring - summer).mean(axis=2)
    assert diff.mean() > 8
    # the change is not one global shift: some 1 km blocks change a lot, others little
    blocks = diff[:1000, :1000].reshape(10, 100, 10, 100).mean(axis=(1, 3))
    assert blocks.max() > 2 * blocks.min()
    # but the same place stays recognisable: the two dates are positively correlated
    a, b = spring[..., 1].ravel(), summer[..., 1].ravel()
    assert np.corrcoef(a, b)[0, 1] > 0.2


def test_snow_depends_on_terrain_height() -> None:
    winter = replace(SMALL, dates=(DEFAULT_DATES[0],))
    dn = render_date(winter, winter.dates[0])
    from generator.scenes.synthetic import _layers_cached

    height = _layers_cached(winter).height
    bright = dn.mean(axis=0) > 6000  # snow reflects most of the light
    high = height > DEFAULT_DATES[0].snowline_m + 150
    low = height < DEFAULT_DATES[0].snowline_m - 150
    # forest canopy and shaded slopes hide some of it, but high ground is mostly white
    assert bright[high].mean() > 0.3 and bright[low].mean() < bright[high].mean() / 5
    assert math.isinf(DEFAULT_DATES[2].snowline_m)  # midsummer: no snow


def test_voronoi_fields_are_irregular_cells_of_the_lattices_size_and_keep_old_keys() -> None:
    from generator.scenes.synthetic import FIELD, HEDGE, _Layers, _layers

    lattice = SyntheticConfig(size=512, n_lookalikes=0)
    voronoi = replace(lattice, fields="voronoi")
    assert "fields" not in lattice.key() and voronoi.key()["fields"] == "voronoi"
    a, b = _layers(lattice), _layers(voronoi)

    def hedges(layers: _Layers) -> float:  # hedge pixels per farmland pixel
        return float((layers.cls == HEDGE).sum() / np.isin(layers.cls, (FIELD, HEDGE)).sum())

    def straight(layers: _Layers) -> float:  # the share of hedge pixels on a long straight row
        hedge = layers.cls == HEDGE
        return float(hedge[hedge.mean(axis=1) > 0.5].sum() / max(1, hedge.sum()))

    assert 0.5 < hedges(b) / hedges(a) < 2.0  # fields of about the same size
    assert straight(a) > 0.2 and straight(b) < 0.02
    assert np.array_equal(_layers(voronoi).crop, b.crop)  # deterministic from the seed
