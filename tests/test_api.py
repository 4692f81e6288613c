"""The REST preview through FastAPI's TestClient, on the fake 100 x 100 tile."""

from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from generator.render.context import RenderContext
from generator.render.renderer import Renderer
from generator.scenes.cache import SceneCache
from generator.scenes.regions import build_region
from generator.scenes.sources import SceneSource
from generator.serve.preview import create_app
from protocols import Camera, Pose

CAM = Camera(width=32, height=32)
ALT = (120.0, 200.0)


@pytest.fixture
def setup(fake_tile: Path, tmp_path: Path):  # type: ignore[no-untyped-def]
    region = build_region(
        "fake", [SceneSource(fake_tile, scene_id="fake")], cache=SceneCache(tmp_path / "c")
    )
    app = create_app(
        region, RenderContext(CAM, ALT), max_size=256, health=lambda: {"crops_per_s": 0.0}
    )
    return region, TestClient(app)


def png(resp) -> np.ndarray:  # type: ignore[no-untyped-def]
    assert resp.status_code == 200, resp.text
    assert resp.headers["content-type"] == "image/png"
    img = cv2.imdecode(np.frombuffer(resp.content, np.uint8), cv2.IMREAD_COLOR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def test_health_and_scenes(setup) -> None:  # type: ignore[no-untyped-def]
    _, client = setup
    h = client.get("/health").json()
    assert h["status"] == "ok" and h["scenes"] == 1 and "crops_per_s" in h
    scenes = client.get("/scenes").json()
    assert [s["id"] for s in scenes] == ["fake"]
    one = client.get("/scenes/fake").json()
    assert one["crs"] == "EPSG:32632" and one["width"] == 100 and one["pixel_size"] == 10.0
    vp = one["valid_poses"]
    assert vp["altitude"] == [120.0, 200.0] and 250 < vp["max_altitude"] < 450
    assert (
        vp["x_any_yaw"][0] > one["bounds"]["left"] and vp["x_any_yaw"][1] < one["bounds"]["right"]
    )
    assert client.get("/docs").status_code == 200


def test_preview_pixels_equal_the_renderer_and_pose_is_in_headers(setup) -> None:  # type: ignore[no-untyped-def]
    region, client = setup
    pose = Pose(x=600500.0, y=4999500.0, altitude=150.0, yaw=0.5)
    r = client.get(
        "/preview",
        params={
            "scene": "fake",
            "x": pose.x,
            "y": pose.y,
            "altitude": 150,
            "yaw": 0.5,
            "width": 48,
            "height": 40,
        },
    )
    img = png(r)
    assert img.shape == (40, 48, 3)
    expected = Renderer(region.scene("fake"), RenderContext(Camera(width=48, height=40))).render(
        pose
    )
    assert np.array_equal(img, expected)
    assert float(r.headers["X-Pose-X"]) == pose.x and float(
        r.headers["X-Pose-Yaw"]
    ) == pytest.approx(0.5)
    assert r.headers["X-Scene"] == "fake"


def test_preview_from_a_seed_is_reproducible(setup) -> None:  # type: ignore[no-untyped-def]
    _, client = setup
    a, b = (client.get("/preview", params={"seed": 4}) for _ in range(2))
    assert np.array_equal(png(a), png(b)) and a.headers["X-Pose-X"] == b.headers["X-Pose-X"]
    assert ALT[0] <= float(a.headers["X-Pose-Altitude"]) <= ALT[1]
    c = client.get("/preview", params={"seed": 5})
    assert c.headers["X-Pose-X"] != a.headers["X-Pose-X"]


@pytest.mark.parametrize(
    ("params", "status", "text"),
    [
        ({"scene": "nope", "x": 600500, "y": 4999500, "altitude": 150}, 404, "no scene 'nope'"),
        (
            {"scene": "fake", "x": 600010, "y": 4999500, "altitude": 150},
            422,
            "footprint leaves scene",
        ),
        ({"scene": "fake", "x": 600500, "y": 4999500, "altitude": 5000}, 422, "larger than scene"),
        ({"scene": "fake", "x": 600150, "y": 4999850, "altitude": 120}, 422, "covers no-data"),
        (
            {"scene": "fake", "x": 600500, "y": 4999500, "altitude": -3},
            422,
            "greater than or equal",
        ),
        ({"scene": "fake", "x": "east", "y": 4999500, "altitude": 150}, 422, "valid number"),
        (
            {"scene": "fake", "x": 600500, "y": 4999500, "altitude": 150, "width": 5000},
            422,
            "less than or equal to 256",
        ),
        ({"scene": "fake", "x": 600500}, 422, "Field required"),
        ({"x": 600500, "y": 4999500, "altitude": 150, "seed": 3}, 422, "either x, y and altitude"),
    ],
)
def test_preview_errors_are_readable(setup, params, status, text) -> None:  # type: ignore[no-untyped-def]
    _, client = setup
    r = client.get("/preview", params=params)
    assert r.status_code == status and text in r.text


def test_overview_draws_the_footprint(setup) -> None:  # type: ignore[no-untyped-def]
    _, client = setup
    plain = png(client.get("/scenes/fake/overview", params={"size": 200}))
    assert plain.shape == (200, 200, 3)
    drawn = png(
        client.get(
            "/scenes/fake/overview",
            params={"size": 200, "x": 600500, "y": 4999500, "altitude": 150},
        )
    )
    changed = np.abs(drawn.astype(int) - plain).sum(axis=2) > 30
    rows, cols = np.nonzero(changed)
    # a 357 m footprint around the centre of a 1 km scene: about 71 px wide at 200 px per km
    assert 60 < cols.max() - cols.min() < 80 and 60 < rows.max() - rows.min() < 80
    assert abs((cols.max() + cols.min()) / 2 - 100) < 3
    assert client.get("/scenes/nope/overview").status_code == 404
