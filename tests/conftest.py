"""Fixtures: rasters generated in the tests, never downloaded."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import rasterio
import zmq
from rasterio.transform import from_origin

from generator.scenes.cache import SceneCache
from generator.scenes.regions import Region
from generator.scenes.synthetic import DEFAULT_DATES, SyntheticConfig, synthetic_region

# every CPU runs the tests alike: precision auto is float32 here (and in the processes the tests
# start), as on a CPU without bfloat16 units; tests/test_trainer.py simulates both kinds
os.environ["HINTED_BFLOAT16_NATIVE"] = "0"

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
FAKE_ORIGIN = (600000.0, 5000000.0)  # top-left corner, EPSG:32632


def write_tif(
    path: Path,
    bands: np.ndarray,
    *,
    crs: str | None = "EPSG:32632",
    transform: object = None,
    nodata: float | None = None,
    descriptions: tuple[str, ...] | None = None,
    **profile: object,
) -> Path:
    """Write (B, H, W) to a GeoTIFF; the default transform is 10 m pixels at FAKE_ORIGIN."""
    if bands.ndim == 2:
        bands = bands[None]
    count, height, width = bands.shape
    with rasterio.open(
        path,
        "w",
        driver=str(profile.pop("driver", "GTiff")),
        width=width,
        height=height,
        count=count,
        dtype=bands.dtype,
        crs=crs,
        transform=transform or from_origin(*FAKE_ORIGIN, 10.0, 10.0),
        nodata=nodata,
        **profile,
    ) as ds:
        ds.write(bands)
        if descriptions:
            for i, d in enumerate(descriptions, start=1):
                ds.set_band_description(i, d)
    return path


def make_fake_dn() -> np.ndarray:
    """(3, 100, 100) uint16 DN: smooth gradients plus noise, no zeros."""
    rng = np.random.default_rng(7)
    rows, cols = np.mgrid[0:100, 0:100]
    base = np.stack([500 + 20 * cols, 800 + 15 * rows, 1200 + 10 * (rows + cols)])
    return (base + rng.integers(0, 50, size=base.shape)).astype(np.uint16)


def write_fake_tile(path: Path) -> Path:
    """The fake tile without its no-data corner, for module-scoped fixtures."""
    return write_tif(path, make_fake_dn(), descriptions=("B04", "B03", "B02"))


@pytest.fixture
def fake_dn() -> np.ndarray:
    return make_fake_dn()


@pytest.fixture
def fake_tile(tmp_path: Path, fake_dn: np.ndarray) -> Path:
    """The fake 100 x 100 16-bit GeoTIFF: EPSG:32632, 10 m pixels, nodata 65535 in one corner."""
    dn = fake_dn.copy()
    dn[:, :5, :5] = 65535
    return write_tif(tmp_path / "fake.tif", dn, nodata=65535, descriptions=("B04", "B03", "B02"))


@pytest.fixture
def corrupt_tile(tmp_path: Path, fake_tile: Path) -> Path:
    """A GeoTIFF cut short, as an interrupted download leaves it."""
    data = fake_tile.read_bytes()
    path = tmp_path / "corrupt.tif"
    path.write_bytes(data[:200])
    return path


@pytest.fixture
def cache(tmp_path: Path) -> SceneCache:
    return SceneCache(tmp_path / "cache")


def small_region(tmp_path_factory: pytest.TempPathFactory, n_dates: int) -> Region:
    """A 512 px synthetic region with one town and ``n_dates`` dates from the third default."""
    cfg = SyntheticConfig(
        size=512, lookalike_px=100, n_towns=1, dates=DEFAULT_DATES[2 : 2 + n_dates]
    )
    return synthetic_region(cfg, cache=SceneCache(tmp_path_factory.mktemp("cache")))


@pytest.fixture
def ctx() -> Iterator[zmq.Context[zmq.Socket[bytes]]]:
    """A ZeroMQ context of the test's own, destroyed with linger 0."""
    c: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
    yield c
    c.destroy(linger=0)


@pytest.fixture
def make_bands(tmp_path: Path) -> Callable[..., Path]:
    """A folder of single-band Sentinel-2-named files, optionally with a dates.txt."""

    def make(
        dn: np.ndarray, name: str = "imgs_1", suffix: str = ".tif", date: str | None = "20150704"
    ) -> Path:
        folder = tmp_path / "area" / name
        folder.mkdir(parents=True)
        for band, arr in zip(("B04", "B03", "B02"), dn, strict=True):
            write_tif(folder / f"T32TPP_20180211T102141_{band}{suffix}", arr)
        if date:
            (tmp_path / "area" / "dates.txt").write_text(f"date_1: {date}\ndate_2: 20180211\n")
        return folder

    return make


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A PoseNet2 of a few steps on the fake tile, 32 x 32 px at 120-200 m: for tests of
    what serves a model, where what it answers does not matter, only that it answers."""
    from generator.render.context import RenderContext
    from generator.scenes.regions import build_region
    from generator.scenes.sources import SceneSource
    from generator.serve.batches import BatchMaker, batch_seeds
    from protocols import Batch, Camera, decode_batch, encode_batch
    from trainer.data.stream import LocalSource
    from trainer.nets.models import ModelConfig
    from trainer.train import TrainConfig, Trainer

    tmp = tmp_path_factory.mktemp("tiny-model")
    cam = Camera(width=32, height=32)
    region = build_region(
        "fake",
        [SceneSource(write_fake_tile(tmp / "fake.tif"), scene_id="fake")],
        cache=SceneCache(tmp / "c"),
    )
    maker = BatchMaker(region, RenderContext(cam, (120.0, 200.0)), split=None)

    def make(i: int) -> Batch:
        buf = np.empty((8, cam.height, cam.width, 3), np.uint8)
        header, poses = maker.batch(batch_seeds(0, "local", i, 8), buf, replica="local", sequence=i)
        return decode_batch([bytes(p) for p in encode_batch(header, buf, poses)])

    cfg = TrainConfig(
        model=ModelConfig(kind="posenet2", backbone="small", hidden=(16,)),
        steps=3,
        whitening_poses=500,
        eval_every=0,
        log_every=10,
        checkpoint_every=10_000,
    )
    Trainer(cfg, LocalSource(make), tmp / "run").train()
    return tmp / "run" / "checkpoint.pt"
