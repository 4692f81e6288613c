"""Camera geometry, anti-aliasing, pose sampling and footprint errors on generated scenes."""

import math

import cv2
import numpy as np
import pytest

from generator.errors import FootprintOutsideSceneError, FootprintTooLargeError
from generator.render.camera import PoseSampler
from generator.render.context import RenderContext
from generator.render.renderer import Renderer, warp_matrix
from generator.scenes.cache import PreparedScene, prepare_in_memory
from generator.scenes.regions import descriptor_for
from generator.scenes.sources import Grid
from protocols import Camera, Pose, footprint_corners
from tests.conftest import FAKE_ORIGIN

LEFT, TOP = FAKE_ORIGIN
CAM = Camera(width=64, height=64, hfov_deg=100.0)
ALT_1TO1 = 320.0 / math.tan(math.radians(50.0))  # output ground pixel = 10 m = scene pixel


def grid(n: int) -> Grid:
    from affine import Affine

    return Grid("EPSG:32632", Affine(10.0, 0.0, LEFT, 0.0, -10.0, TOP), n, n)


def scene_of(rgb: np.ndarray, valid: np.ndarray | None = None) -> PreparedScene:
    g = grid(rgb.shape[0])
    valid = np.ones(rgb.shape[:2], bool) if valid is None else valid
    return prepare_in_memory(descriptor_for("test", g), rgb, valid)


@pytest.fixture
def marker_scene() -> PreparedScene:
    """Grey 200 x 200 scene, a red pixel at (row 90, col 120) and a green one at (row 110, col 80)."""
    rgb = np.full((200, 200, 3), 100, np.uint8)
    rgb[90, 120] = (250, 100, 100)
    rgb[110, 80] = (100, 250, 100)
    return scene_of(rgb)


def centroid(crop: np.ndarray, channel: int) -> tuple[float, float]:
    """(col, row) of a marker in OpenCV pixel-centre coordinates."""
    w = crop[..., channel].astype(float) - 100.0
    w[w < 0] = 0
    rows, cols = np.mgrid[0 : crop.shape[0], 0 : crop.shape[1]]
    return float((w * cols).sum() / w.sum()), float((w * rows).sum() / w.sum())


def expected(dx: float, dy: float, yaw: float, gsd: float) -> tuple[float, float]:
    fwd = dx * math.sin(yaw) + dy * math.cos(yaw)
    right = dx * math.cos(yaw) - dy * math.sin(yaw)
    return 32 + right / gsd - 0.5, 32 - fwd / gsd - 0.5


# nadir at the scene centre; the red marker's centre is 205 m east and 95 m north of it
X0, Y0 = LEFT + 1000.0, TOP - 1000.0
RED = (1205.0 - 1000.0, 1000.0 - 905.0)
GREEN = (805.0 - 1000.0, 1000.0 - 1105.0)


def test_marker_lands_where_the_geometry_says_north_up(marker_scene: PreparedScene) -> None:
    crop = Renderer(marker_scene, RenderContext(CAM)).render(
        Pose(x=X0, y=Y0, altitude=ALT_1TO1, yaw=0.0)
    )
    # 205 m east = 20.5 px right of the image centre (32), 95 m north = 9.5 px up
    assert centroid(crop, 0) == pytest.approx((52.0, 22.0), abs=0.5)
    assert centroid(crop, 1) == pytest.approx((32 - 19.5 - 0.5, 32 + 10.5 - 0.5), abs=0.5)


def test_yaw_90_puts_east_at_the_top(marker_scene: PreparedScene) -> None:
    crop = Renderer(marker_scene, RenderContext(CAM)).render(
        Pose(x=X0, y=Y0, altitude=ALT_1TO1, yaw=math.pi / 2)
    )
    # heading east: the marker 205 m east is 20.5 px up, 95 m north is 9.5 px to the left
    assert centroid(crop, 0) == pytest.approx((22.0, 11.0), abs=0.5)


@pytest.mark.parametrize("yaw_deg", [30.0, -135.0, 179.0])
@pytest.mark.parametrize("zoom", [1.0, 2.0, 0.5])
def test_markers_follow_any_yaw_and_altitude(
    marker_scene: PreparedScene, yaw_deg: float, zoom: float
) -> None:
    yaw = math.radians(yaw_deg)
    alt = ALT_1TO1 * zoom
    crop = Renderer(marker_scene, RenderContext(CAM)).render(
        Pose(x=X0, y=Y0, altitude=alt, yaw=yaw), max_invalid=None
    )
    gsd = CAM.gsd(alt)
    for channel, (dx, dy) in ((0, RED), (1, GREEN)):
        col, row = expected(dx, dy, yaw, gsd)
        if 3 < col < 60 and 3 < row < 60:
            assert centroid(crop, channel) == pytest.approx((col, row), abs=0.5)


def test_fine_checkerboard_from_far_away_renders_grey() -> None:
    n = 1024
    board = ((np.add.outer(np.arange(n), np.arange(n)) % 2) * 215 + 20).astype(np.uint8)
    scene = scene_of(np.repeat(board[..., None], 3, axis=2))
    pose = Pose(x=LEFT + 5120.0, y=TOP - 5120.0, altitude=ALT_1TO1 * 8.3, yaw=0.4)
    crop = Renderer(scene, RenderContext(CAM)).render(pose)
    assert abs(crop.mean() - 127.5) < 2 and crop.std() < 3
    # the same warp straight from full resolution aliases into stripes: the test can tell
    naive = cv2.warpAffine(
        np.asarray(scene.levels[0]),
        warp_matrix(pose, CAM, scene.grid, 0),
        (64, 64),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
    )
    assert naive.std() > 20


def test_narrow_footprint_is_upsampled_smoothly() -> None:
    rgb = np.full((100, 100, 3), 50, np.uint8)
    rgb[:, 50:] = 200
    crop = Renderer(scene_of(rgb), RenderContext(CAM)).render(
        Pose(x=LEFT + 500, y=TOP - 500, altitude=ALT_1TO1 / 4)
    )
    row = crop[32, :, 0].astype(int)
    assert np.all(np.diff(row) >= 0)  # a monotone ramp, no ringing
    assert ((row > 60) & (row < 190)).sum() >= 3  # 10 m edge over 2.5 m pixels: a smooth ramp


def test_pose_outside_the_scene_is_an_error_not_a_black_crop(marker_scene: PreparedScene) -> None:
    r = Renderer(marker_scene, RenderContext(CAM))
    with pytest.raises(
        FootprintOutsideSceneError, match=r"footprint leaves scene 'test'.*x must lie in"
    ):
        r.render(Pose(x=LEFT + 100, y=Y0, altitude=ALT_1TO1))
    with pytest.raises(FootprintTooLargeError, match=r"larger than scene 'test'.*fly lower than"):
        r.render(Pose(x=X0, y=Y0, altitude=3000.0))


def test_footprint_over_nodata_is_an_error() -> None:
    rgb = np.full((100, 100, 3), 100, np.uint8)
    valid = np.ones((100, 100), bool)
    valid[48:52, 48:52] = False
    with pytest.raises(FootprintOutsideSceneError, match="covers no-data pixels"):
        Renderer(scene_of(rgb, valid), RenderContext(CAM)).render(
            Pose(x=LEFT + 500, y=TOP - 500, altitude=ALT_1TO1)
        )


def _hole_scene() -> PreparedScene:
    rgb = np.full((100, 100, 3), 100, np.uint8)
    valid = np.ones((100, 100), bool)
    valid[:, :20] = False  # the western fifth is no-data
    return scene_of(rgb, valid)


def test_sampled_footprints_stay_inside_and_on_valid_pixels() -> None:
    scene = _hole_scene()
    sampler = PoseSampler(CAM, scene.grid, scene.validity, altitude_range=(120.0, 200.0))
    poses = sampler.sample_many(3, 200)
    for p in poses:
        corners = footprint_corners(p, CAM)
        assert (corners[:, 0] >= LEFT + 200 - 1e-6).all() and (corners[:, 0] <= LEFT + 1000).all()
        assert (corners[:, 1] >= TOP - 1000).all() and (corners[:, 1] <= TOP).all()
        assert 120.0 <= p.altitude <= 200.0 and -math.pi <= p.yaw < math.pi
    yaws = np.array([p.yaw for p in poses])
    assert yaws.min() < -2.5 and yaws.max() > 2.5  # uniform over the circle, not one heading
    xs = np.array([p.x for p in poses])
    assert xs.max() - xs.min() > 150  # spread over the valid area


def test_sampling_is_deterministic_given_a_seed() -> None:
    scene = _hole_scene()
    sampler = PoseSampler(CAM, scene.grid, scene.validity, altitude_range=(120.0, 200.0))
    assert sampler.sample_many(11, 20) == sampler.sample_many(11, 20)
    assert sampler.sample_many(11, 20) != sampler.sample_many(12, 20)


def test_sampling_altitudes_too_high_for_the_scene_is_a_clear_error() -> None:
    scene = _hole_scene()
    with pytest.raises(
        FootprintTooLargeError, match=r"does not fit in 'region'.*use altitudes below 4\d\d m"
    ):
        PoseSampler(CAM, scene.grid, scene.validity, altitude_range=(1000.0, 1200.0))


def test_altitudes_that_fit_only_some_headings_are_redrawn_not_fatal(
    caplog: pytest.LogCaptureFixture,
) -> None:
    g = grid(100)
    rgb_valid = scene_of(np.full((100, 100, 3), 100, np.uint8))
    # at 380-400 m the 64 px footprint (~900 m) fits a 1 km scene upright, not at 45 degrees
    sampler = PoseSampler(CAM, g, rgb_valid.validity, altitude_range=(380.0, 400.0), name="tight")
    poses = sampler.sample_many(0, 40)
    for p in poses:
        c = footprint_corners(p, CAM)
        assert (c[:, 0] >= LEFT - 1e-6).all() and (c[:, 0] <= LEFT + 1000 + 1e-6).all()
    folded = [
        abs(((math.degrees(p.yaw) + 45) % 90) - 45) for p in poses
    ]  # distance to the nearest axis
    assert max(folded) < 20  # diagonal headings never fit
    assert "too small for some headings" in caplog.text
