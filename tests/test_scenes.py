import datetime as dt
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from rasterio.transform import from_origin
from rasterio.warp import transform as warp_transform

from generator.errors import CorruptRasterError, EmptySceneError, MissingBandError, MissingCRSError
from generator.scenes.cache import SceneCache
from generator.scenes.convert import Conversion, to_uint8
from generator.scenes.regions import build_region, load_scene
from generator.scenes.sources import SceneSource, resolve
from tests.conftest import write_tif
from tests.safe import make_safe


def expected_rgb(dn: np.ndarray, offset: float = 0.0) -> np.ndarray:
    out, _ = to_uint8(dn, np.all(dn != 0, axis=0), Conversion(), offset=offset)
    return out


def test_multiband_geotiff_reads_band_order_from_descriptions(
    fake_tile: Path, cache: SceneCache, fake_dn: np.ndarray
) -> None:
    scene = load_scene(SceneSource(fake_tile), cache=cache)
    d = scene.descriptor
    assert (d.crs, d.pixel_size, d.width, d.height) == ("EPSG:32632", 10.0, 100, 100)
    assert d.bounds.left == 600000.0 and d.bounds.top == 5000000.0
    rgb = np.asarray(scene.levels[0])
    # nodata (65535) in the corner is invalid and black; the rest is the known conversion
    assert not scene.valid[:5, :5].any() and scene.valid[5:, 5:].all()
    assert (rgb[:5, :5] == 0).all()
    assert np.array_equal(rgb[5:, 5:], expected_rgb(fake_dn)[5:, 5:])


def test_multiband_geotiff_band_order_is_configurable(
    tmp_path: Path, fake_dn: np.ndarray, cache: SceneCache
) -> None:
    # stored blue, green, red (B02, B03, B04) without descriptions
    path = write_tif(tmp_path / "bgr.tif", fake_dn[::-1].copy())
    scene = load_scene(SceneSource(path, band_order=(3, 2, 1)), cache=cache)
    assert np.array_equal(np.asarray(scene.levels[0]), expected_rgb(fake_dn))


def test_band_folder_takes_its_date_from_dates_txt(
    make_bands: Callable[..., Path], fake_dn: np.ndarray, cache: SceneCache
) -> None:
    folder = make_bands(fake_dn, suffix="_10m.jp2")
    r = resolve(SceneSource(folder))
    assert r.kind == "bands" and r.date == dt.date(
        2015, 7, 4
    )  # not the 2018 date in the file names
    scene = load_scene(r, cache=cache)
    assert scene.descriptor.date == dt.date(2015, 7, 4)
    assert np.array_equal(np.asarray(scene.levels[0]), expected_rgb(fake_dn))


def test_band_folder_without_dates_txt_has_no_date(
    make_bands: Callable[..., Path], fake_dn: np.ndarray
) -> None:
    folder = make_bands(fake_dn, date=None)
    assert resolve(SceneSource(folder)).date is None
    assert resolve(SceneSource(folder, date=dt.date(2020, 1, 2))).date == dt.date(2020, 1, 2)


@pytest.mark.parametrize("zipped", [False, True], ids=["folder", "zip"])
@pytest.mark.parametrize("level", ["L1C", "L2A"])
def test_safe_product_applies_its_offset(
    tmp_path: Path, fake_dn: np.ndarray, cache: SceneCache, zipped: bool, level: str
) -> None:
    dn = (fake_dn + 1000).astype(np.uint16)
    safe = make_safe(tmp_path, dn, level=level, zipped=zipped)
    r = resolve(SceneSource(safe))
    assert (r.kind, r.offset, r.quantification) == ("safe", -1000.0, 10000.0)
    assert r.date == dt.date(2023, 6, 15) and r.metadata["level"] == level
    scene = load_scene(r, cache=cache)
    assert np.array_equal(np.asarray(scene.levels[0]), expected_rgb(dn, offset=-1000.0))
    assert scene.descriptor.conversion is not None and scene.descriptor.conversion.offset == -1000.0


def test_safe_offset_follows_the_processing_baseline_when_metadata_lacks_it(
    tmp_path: Path, fake_dn: np.ndarray
) -> None:
    old = make_safe(tmp_path / "a", fake_dn, baseline="02.04", offset=None)
    new = make_safe(tmp_path / "b", fake_dn, baseline="04.00", offset=None)
    assert resolve(SceneSource(old)).offset == 0.0
    assert resolve(SceneSource(new)).offset == -1000.0


def test_eight_bit_rgb_is_passed_through(tmp_path: Path, cache: SceneCache) -> None:
    rgb = np.random.default_rng(1).integers(1, 256, size=(3, 100, 100)).astype(np.uint8)
    rgb[:, 0, 0] = 0  # TCI no-data
    path = write_tif(tmp_path / "TCI.tif", rgb)
    scene = load_scene(SceneSource(path), cache=cache)
    assert (
        scene.descriptor.conversion is not None
        and scene.descriptor.conversion.method == "passthrough"
    )
    assert np.array_equal(np.asarray(scene.levels[0]), rgb.transpose(1, 2, 0))
    assert not scene.valid[0, 0] and scene.valid.sum() == 100 * 100 - 1


def test_geographic_raster_is_reprojected_to_utm_at_10_m(tmp_path: Path, cache: SceneCache) -> None:
    dn = np.full((3, 100, 100), 1000, np.uint16)
    dn[:, 30, 60] = 3000  # a marker
    lon0, lat0, step = 10.36, 43.76, 1e-4
    path = write_tif(
        tmp_path / "geo.tif", dn, crs="EPSG:4326", transform=from_origin(lon0, lat0, step, step)
    )
    scene = load_scene(SceneSource(path), cache=cache)
    d = scene.descriptor
    assert d.crs == "EPSG:32632" and d.pixel_size == 10.0
    # 100 x 1e-4 degrees is about 805 m east-west and 1112 m north-south at 43.7 N
    assert abs(d.width - 80) <= 2 and abs(d.height - 111) <= 2
    # the marker lands where the CRS transformation puts its centre, within a pixel
    (xe,), (yn,) = warp_transform("EPSG:4326", d.crs, [lon0 + 60.5 * step], [lat0 - 30.5 * step])
    g = np.asarray(scene.levels[0])[..., 0].astype(float) - 86  # remove the background (DN 1000)
    g[g < 0] = 0
    rows, cols = np.mgrid[0 : d.height, 0 : d.width]
    col = (g * cols).sum() / g.sum() + 0.5
    row = (g * rows).sum() / g.sum() + 0.5
    assert abs(d.bounds.left + col * 10 - xe) < 10 and abs(d.bounds.top - row * 10 - yn) < 10


def test_region_brings_scenes_onto_one_grid_and_intersects_validity(
    tmp_path: Path, fake_dn: np.ndarray, cache: SceneCache
) -> None:
    a = fake_dn.copy()
    a[:, 50:60, 50:60] = 0  # a hole in the first date only
    p1 = write_tif(tmp_path / "d1.tif", a, descriptions=("B04", "B03", "B02"))
    # the second date is offset by 3 pixels: the region keeps the common area
    p2 = write_tif(
        tmp_path / "d2.tif",
        fake_dn,
        transform=from_origin(600030.0, 4999970.0, 10, 10),
        descriptions=("B04", "B03", "B02"),
    )
    region = build_region(
        "two", [SceneSource(p1, scene_id="a"), SceneSource(p2, scene_id="b")], cache=cache
    )
    assert region.grid.width == 97 and region.grid.height == 97
    assert all(s.descriptor.width == 97 for s in region.scenes)
    # no resampling on an aligned grid: the second scene's pixels are its own
    assert np.array_equal(np.asarray(region.scene("b").levels[0]), expected_rgb(fake_dn)[:97, :97])
    # the hole at scene-a pixels 50..59 is at region pixels 47..56, invalid for every scene
    frac = region.validity.frac[0]
    assert frac[46, 46] == 0 and frac[47, 47] == 255 and frac[56, 56] == 255 and frac[57, 57] == 0


# -- bad inputs -------------------------------------------------------------------------


def test_corrupt_file_is_a_clear_error(corrupt_tile: Path, cache: SceneCache) -> None:
    with pytest.raises(
        CorruptRasterError, match=r"corrupt\.tif: is not a readable raster.*re-download"
    ):
        load_scene(SceneSource(corrupt_tile), cache=cache)


def test_raster_without_crs_is_a_clear_error(
    tmp_path: Path, fake_dn: np.ndarray, cache: SceneCache
) -> None:
    path = write_tif(tmp_path / "nocrs.tif", fake_dn, crs=None)
    with pytest.raises(MissingCRSError, match=r"nocrs\.tif: has no coordinate reference system"):
        load_scene(SceneSource(path), cache=cache)


def test_missing_band_is_a_clear_error(
    make_bands: Callable[..., Path], fake_dn: np.ndarray, tmp_path: Path
) -> None:
    folder = make_bands(fake_dn)
    next(folder.glob("*_B03.tif")).unlink()
    with pytest.raises(MissingBandError, match=r"imgs_1: has no B03 file"):
        resolve(SceneSource(folder))
    single = write_tif(tmp_path / "one.tif", fake_dn[:1].copy())
    with pytest.raises(MissingBandError, match=r"one\.tif: has 1 band\(s\)"):
        resolve(SceneSource(single))


def test_safe_without_metadata_is_a_clear_error(tmp_path: Path, fake_dn: np.ndarray) -> None:
    safe = make_safe(tmp_path, fake_dn)
    next(safe.glob("MTD_*.xml")).unlink()
    (safe / "manifest.safe").write_text("<xml/>")
    with pytest.raises(MissingBandError, match=r"has no MTD_MSIL1C\.xml"):
        resolve(SceneSource(safe, kind="safe"))


def test_all_nodata_scene_is_a_clear_error(tmp_path: Path, cache: SceneCache) -> None:
    path = write_tif(tmp_path / "empty.tif", np.zeros((3, 100, 100), np.uint16), nodata=0)
    with pytest.raises(EmptySceneError, match=r"empty\.tif: has no valid pixel"):
        load_scene(SceneSource(path), cache=cache)
    assert not any((cache.root / "scenes").glob("*")) if (cache.root / "scenes").exists() else True


def test_corrupt_zip_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "S2A_MSIL1C_x.zip"
    bad.write_bytes(b"PK\x03\x04 not really")
    with pytest.raises(CorruptRasterError, match=r"S2A_MSIL1C_x\.zip: is not a readable zip"):
        resolve(SceneSource(bad))


@pytest.mark.parametrize("zipped", [False, True], ids=["folder", "zip"])
@pytest.mark.parametrize("level", ["L1C", "L2A"])
def test_a_products_cloud_layer_makes_its_cloudy_pixels_no_data(
    tmp_path: Path, fake_dn: np.ndarray, cache: SceneCache, zipped: bool, level: str
) -> None:
    from generator.fetch.prepare import prepare
    from generator.fetch.safe import needed
    from generator.scenes.tiles import region_from_tiles

    dn = (fake_dn + 1000).astype(np.uint16)
    clouds = np.zeros(dn.shape[1:], bool)
    clouds[20:50, 30:70] = True  # a cloud on whole 20 m pixels
    safe = make_safe(tmp_path / "p", dn, level=level, zipped=zipped, clouds=clouds)
    r = resolve(SceneSource(safe))
    assert r.mask_kind == ("scl" if level == "L2A" else "classi") and r.cloud_mask is not None
    scene = load_scene(r, cache=cache)
    valid = np.asarray(scene.valid)
    assert not valid[clouds].any() and valid[~clouds].all()
    assert not np.asarray(scene.levels[0])[clouds].any()  # DN 0 there, as any no-data
    plain = load_scene(
        resolve(SceneSource(make_safe(tmp_path / "q", dn, level=level))), cache=cache
    )
    assert np.asarray(plain.valid).all()  # a product without the layer: every pixel valid
    # sentinel-fetch keeps the layer: the prepared region masks the same pixels
    assert needed(r.cloud_mask.url.split(".SAFE/")[-1])  # what fetch and prepare keep
    tiles = tmp_path / "tiles"
    clear = make_safe(tmp_path / "r", dn, level=level, date="2023-09-15")  # a region has two
    prepare([safe, clear], tiles, "clouded")
    region = region_from_tiles(tiles, "clouded", cache=SceneCache(tmp_path / "c2"))
    by_date = {str(s.descriptor.date): np.asarray(s.valid) for s in region.scenes}
    assert not by_date["2023-06-15"][clouds].any() and by_date["2023-06-15"][~clouds].all()
    assert by_date["2023-09-15"].all()
