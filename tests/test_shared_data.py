"""Integration: real Sentinel-2 scenes from ../shared/data, skipped where it is absent."""

import datetime as dt

import numpy as np
import pytest

from generator.render.camera import PoseSampler
from generator.render.context import RenderContext
from generator.render.renderer import Renderer
from generator.scenes.cache import SceneCache
from generator.scenes.regions import build_region
from generator.scenes.sources import SceneSource
from protocols import Camera
from tests.conftest import SHARED_DATA

PISA = SHARED_DATA / "sentinel2-oscd" / "pisa"
pytestmark = pytest.mark.skipif(
    not PISA.is_dir(), reason=f"{PISA} is absent (a clone outside the workspace)"
)


def test_pisa_loads_onto_utm_and_renders_both_dates(tmp_path) -> None:  # type: ignore[no-untyped-def]
    region = build_region(
        "pisa",
        [SceneSource(PISA / "imgs_1"), SceneSource(PISA / "imgs_2")],
        cache=SceneCache(tmp_path),
    )
    a, b = region.scenes
    assert a.descriptor.crs == "EPSG:32632" and a.descriptor.pixel_size == 10.0
    assert (a.descriptor.date, b.descriptor.date) == (dt.date(2015, 7, 4), dt.date(2018, 2, 11))
    assert 5000 < a.descriptor.bounds.width < 9000  # about 7 km across
    cam = Camera(width=128, height=128)
    poses = PoseSampler(cam, region.grid, region.validity, (300.0, 500.0)).sample_many(0, 6)
    crops = [Renderer(s, RenderContext(cam)).render_batch(poses) for s in region.scenes]
    for batch in crops:
        assert (batch > 0).all() and batch.std() > 5
    # the same pose shows the same place on both dates: better correlated than other places
    g = [c[..., 1].reshape(len(poses), -1).astype(float) for c in crops]
    same = np.mean([np.corrcoef(g[0][i], g[1][i])[0, 1] for i in range(len(poses))])
    other = np.mean(
        [np.corrcoef(g[0][i], g[1][(i + 1) % len(poses)])[0, 1] for i in range(len(poses))]
    )
    assert same > other + 0.2
