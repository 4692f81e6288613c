"""Anti-aliasing within every pyramid octave: the exact filter against a supersampled reference.

The reference is written here, independently of ``generator.render.renderer``: 4 x 4 bilinear taps per
output pixel, straight from level 0, averaged with a box. Patterns whose correct render is
nearly uniform grey (a 1 or 2 pixel checker, a 40 m sinusoid) must come out as grey as the
reference's; markers must stay where the geometry says; real imagery must match it closely.
"""

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from generator.render.camera import PoseSampler
from generator.render.context import Filter, RenderContext
from generator.render.renderer import Renderer, exact_plan, warp_matrix
from generator.scenes.cache import PreparedScene, SceneCache, prepare_in_memory
from generator.scenes.regions import build_region, descriptor_for
from generator.scenes.sources import Grid, SceneSource
from protocols import Camera, Pose
from tests.conftest import FAKE_ORIGIN, SHARED_DATA

LEFT, TOP = FAKE_ORIGIN
CAM = Camera()  # 224 x 224, 100 degrees: the default camera
N = 1400  # 14 km of 10 m pixels: the widest rotated footprint (3.7 km, 37 degrees) is 12.4 km
ALTITUDES = (1000.0, 1500.0, 2000.0, 2500.0, 3000.0, 3700.0)
YAWS = (0.0, 37.0)


def reference(scene: PreparedScene, pose: Pose, cam: Camera, k: int = 4) -> np.ndarray:
    """(H, W, 3) float: k x k bilinear taps per output pixel from level 0, box-averaged."""
    fine = Camera(width=cam.width * k, height=cam.height * k, hfov_deg=cam.hfov_deg)
    src = np.asarray(scene.levels[0]).astype(np.float32)
    m = warp_matrix(pose, fine, scene.grid, 0)
    taps = cv2.warpAffine(
        src, m, (fine.width, fine.height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    )
    return taps.reshape(cam.height, k, cam.width, k, 3).mean(axis=(1, 3))


def scene_of(grey: np.ndarray) -> PreparedScene:
    from affine import Affine

    g = Grid("EPSG:32632", Affine(10.0, 0.0, LEFT, 0.0, -10.0, TOP), grey.shape[1], grey.shape[0])
    rgb = np.repeat(grey.astype(np.uint8)[..., None], 3, axis=2)
    return prepare_in_memory(descriptor_for("pattern", g), rgb, np.ones(grey.shape, bool))


def patterns_above_nyquist() -> dict[str, PreparedScene]:
    r, c = np.mgrid[0:N, 0:N]
    lo, hi = 10.0, 250.0
    phase = 0.7  # arbitrary: neither a crest nor a zero on the pixel grid
    sine = (lo + hi) / 2 + (hi - lo) / 2 * np.sin(2 * np.pi * (c * 10.0) / 40.0 + phase)
    return {
        "checker1": scene_of(np.where((r + c) % 2 == 0, lo, hi)),
        "checker2": scene_of(np.where((r // 2 + c // 2) % 2 == 0, lo, hi)),
        "sine40m": scene_of(np.rint(sine)),
    }


@pytest.fixture(scope="module")
def patterns() -> dict[str, PreparedScene]:
    return patterns_above_nyquist()


def centre_pose(altitude: float, yaw_deg: float) -> Pose:
    return Pose(x=LEFT + N * 5.0, y=TOP - N * 5.0, altitude=altitude, yaw=math.radians(yaw_deg))


@pytest.mark.parametrize("filter", ["exact", "ladder"])
@pytest.mark.parametrize("pattern", ["checker1", "checker2", "sine40m"])
def test_patterns_above_nyquist_render_as_grey_as_the_reference(
    patterns: dict[str, PreparedScene], pattern: str, filter: Filter
) -> None:
    scene = patterns[pattern]
    renderer = Renderer(scene, RenderContext(CAM, filter=filter))
    worst = []
    for altitude in ALTITUDES:
        for yaw in YAWS:
            pose = centre_pose(altitude, yaw)
            ref = reference(scene, pose, CAM).std()
            got = renderer.render(pose).astype(float).std()
            # half a grey level: the crop is rounded to uint8, the reference is not
            worst.append((got - 0.5) / ref)
            assert got <= 1.3 * ref + 0.5, (
                f"{pattern} at {altitude:.0f} m, yaw {yaw}: grey sd {got:.1f}, reference {ref:.1f}"
            )
    assert max(worst) <= 1.3


def test_the_fast_filter_aliases_where_the_exact_one_does_not(
    patterns: dict[str, PreparedScene],
) -> None:
    """The test above can fail: the one-warp filter keeps the 2 px checker's moire at 3 km."""
    scene = patterns["checker2"]
    pose = centre_pose(3000.0, 0.0)
    ref = reference(scene, pose, CAM).std()
    fast = Renderer(scene, RenderContext(CAM, filter="fast")).render(pose).astype(float).std()
    exact = Renderer(scene, RenderContext(CAM, filter="exact")).render(pose).astype(float).std()
    assert fast > 3 * ref and exact <= 1.3 * ref + 0.5


@pytest.mark.parametrize(("filter", "tolerance"), [("exact", 0.3), ("fast", 0.5), ("ladder", 0.3)])
@pytest.mark.parametrize("altitude", ALTITUDES)
@pytest.mark.parametrize("yaw_deg", [0.0, 37.0, -121.0])
def test_markers_land_where_the_geometry_says(
    filter: str, tolerance: float, altitude: float, yaw_deg: float
) -> None:
    """A bright 3 x 3 block on grey: its centroid in the crop lands where the geometry says,
    within 0.3 px for the exact filter and the ladder (the fast one's single bilinear tap,
    0.5 px)."""
    grey = np.full((N, N), 100, np.uint8)
    rows, cols = (610, 700, 820), (640, 760, 700)
    for r, c in zip(rows, cols, strict=True):
        grey[r - 1 : r + 2, c - 1 : c + 2] = 250
    scene = scene_of(grey)
    pose = centre_pose(altitude, yaw_deg)
    crop = (
        Renderer(scene, RenderContext(CAM, filter=filter)).render(pose)[..., 0].astype(float)
        - 100.0
    )  # type: ignore[arg-type]
    m = np.vstack([warp_matrix(pose, CAM, scene.grid, 0), [0.0, 0.0, 1.0]])
    to_output = np.linalg.inv(m)
    for r, c in zip(rows, cols, strict=True):
        u, v, _ = to_output @ np.array([c, r, 1.0])  # OpenCV pixel centres on both sides
        iu, iv = round(u), round(v)
        half = 6
        if not (half <= iu < CAM.width - half and half <= iv < CAM.height - half):
            continue
        win = crop[iv - half : iv + half + 1, iu - half : iu + half + 1].clip(0, None)
        vv, uu = np.mgrid[iv - half : iv + half + 1, iu - half : iu + half + 1]
        got = ((win * uu).sum() / win.sum(), (win * vv).sum() / win.sum())
        assert got == pytest.approx((u, v), abs=tolerance), (filter, altitude, yaw_deg, (r, c))


@pytest.mark.parametrize("filter", ["exact", "ladder"])
def test_the_exact_filter_reads_only_the_footprint_the_no_data_check_clears(filter: str) -> None:
    """Poses that pass the no-data check never blend a no-data pixel in, at any altitude
    (the ladder filter too: its rungs average valid pixels only, generator/render/ladder.py)."""
    grey = np.full((N, N), 200, np.uint8)
    valid = np.ones((N, N), bool)
    valid[:, :300] = False  # no-data is black in the levels, as a real tile's fill
    grey[~valid] = 0
    from affine import Affine

    g = Grid("EPSG:32632", Affine(10.0, 0.0, LEFT, 0.0, -10.0, TOP), N, N)
    scene = prepare_in_memory(descriptor_for("hole", g), np.repeat(grey[..., None], 3, 2), valid)
    sampler = PoseSampler(CAM, scene.grid, scene.validity, (1000.0, 3700.0))
    renderer = Renderer(scene, RenderContext(CAM, filter=filter))  # type: ignore[arg-type]
    hugging = 0
    for pose in sampler.sample_many(11, 60):
        # push the footprint west until it meets the hole, then check that crop
        west = Pose(x=pose.x - 2000.0, y=pose.y, altitude=pose.altitude, yaw=pose.yaw)
        for p in (pose, west):
            try:
                crop = renderer.render(p, max_invalid=0.0)
            except Exception:
                continue
            hugging += p is west
            assert crop.min() == 200, f"{p}: a no-data pixel was blended into the crop"
    assert hugging > 0  # some footprints came close to the hole and were checked


OSCD = SHARED_DATA / "sentinel2-oscd"


def worst_real_correlation(tmp_path: Path, filter: str, altitudes: tuple[float, ...] = ()) -> float:
    """The lowest correlation with the reference over crops of the shared areas at random
    altitudes of 2 to 3 km (and one crop at each of ``altitudes``), a 96 px camera with the
    default camera's ground sampling (the areas are 5 to 9 km wide: 224 px would not fit)."""
    hfov = 2 * math.degrees(math.atan(math.tan(math.radians(CAM.hfov_deg / 2)) * 96 / CAM.width))
    cam = Camera(width=96, height=96, hfov_deg=hfov)
    assert cam.gsd(2500.0) == pytest.approx(CAM.gsd(2500.0))
    worst = 1.0
    for area in ("pisa", "lasvegas", "mumbai", "dubai"):
        region = build_region(
            area,
            [SceneSource(OSCD / area / "imgs_1"), SceneSource(OSCD / area / "imgs_2")],
            cache=SceneCache(tmp_path),
        )
        poses = PoseSampler(cam, region.grid, region.validity, (2000.0, 3000.0)).sample_many(5, 8)
        for i, altitude in enumerate(altitudes):
            sampler = PoseSampler(cam, region.grid, region.validity, (altitude, altitude))
            poses += sampler.sample_many(10 + i, 1)
        for scene in region.scenes:
            renderer = Renderer(scene, RenderContext(cam, filter=filter))  # type: ignore[arg-type]
            for pose in poses:
                got = renderer.render(pose).astype(float).ravel()
                ref = reference(scene, pose, cam).ravel()
                worst = min(worst, float(np.corrcoef(got, ref)[0, 1]))
    return worst


@pytest.mark.skipif(not OSCD.is_dir(), reason=f"{OSCD} is absent (a clone outside the workspace)")
def test_real_areas_at_2_to_3_km_match_the_reference_in_every_crop(tmp_path: Path) -> None:
    assert worst_real_correlation(tmp_path, "exact") >= 0.995


def test_exact_plan_keeps_the_taps_bounded() -> None:
    for altitude in np.geomspace(50.0, 200_000.0, 200):
        level, k = exact_plan(CAM, float(altitude), 10.0, 6)
        ratio = CAM.gsd(float(altitude)) / 10.0 / (1 << level)
        assert k in (1, 3, 4) and 0 <= level <= 5
        if level < 5:  # below the pyramid's top: k taps cover each output pixel's footprint
            assert ratio < 4 and (k == 4 or ratio <= 1.5) and (k > 1 or ratio <= 1)
