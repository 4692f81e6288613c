"""The ladder filter (issue 25): rungs between the octaves, one bilinear tap per output
pixel, held to the same 4 x 4 supersampled reference as the exact filter
(tests/test_antialias.py), with the tolerances it measures at."""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from generator.render.camera import PoseSampler
from generator.render.context import RenderContext
from generator.render.ladder import (
    LADDER_STEPS,
    LADDER_VERSION,
    PITCH,
    build_rung,
    rung_index,
    rung_scale,
    rungs_for,
)
from generator.render.renderer import Renderer
from generator.render.rungs import prepare_rungs, rungs, sweep_rungs
from generator.scenes.cache import PreparedScene, SceneCache
from generator.scenes.regions import build_region, load_scene
from generator.scenes.sources import SceneSource
from protocols import Camera, Pose
from tests import test_antialias as antialias
from tests.test_antialias import (
    CAM,
    OSCD,
    YAWS,
    centre_pose,
    patterns_above_nyquist,
    reference,
    worst_real_correlation,
)


@pytest.fixture(scope="module")
def patterns() -> dict[str, PreparedScene]:
    return patterns_above_nyquist()


def test_a_rung_keeps_the_geometry_exact_at_every_pitch() -> None:
    """A box and a symmetric sharpening keep a linear ramp linear, so each rung pixel holds
    the level-0 coordinate of its own centre: ``Rung.matrix`` maps there exactly."""
    cols = np.arange(250, dtype=np.float64)
    ramp = np.repeat(np.repeat(cols[None, :, None], 240, axis=0), 3, axis=2).astype(np.uint8)
    for j in range(0, 2 * LADDER_STEPS + 1):
        rung = build_rung(ramp, None, j)
        h, w = rung.pixels.shape[:2]
        assert rung.sx == pytest.approx(rung_scale(j), rel=0.02)
        # pixel i is centred on edge coordinate (i + 1) sx: level-0 centre (i + 1) sx - 0.5
        centres = (np.arange(w) + 1) * rung.sx - 0.5
        inner = slice(3, w - 3)  # the replicated edge bends the ramp there
        assert np.abs(rung.pixels[h // 2, inner, 0] - centres[inner]).max() <= 0.51
        m = rung.matrix(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
        x = (m[0, 0] * 100.0 + m[0, 2] + 1.0) * rung.sx - 0.5  # rung coordinate back to level 0
        assert x == pytest.approx(100.0)


def test_the_rungs_asked_for_cover_the_range_and_no_more() -> None:
    js = rungs_for(CAM, (2000.0, 3000.0), 10.0)
    assert js == list(range(js[0], js[-1] + 1)) and len(js) <= LADDER_STEPS
    for altitude in np.linspace(2000.0, 3000.0, 50):
        ratio = CAM.gsd(float(altitude)) / 10.0
        j = rung_index(ratio)
        assert j in js
        # the largest rung whose pitch is at most PITCH of an output pixel
        assert rung_scale(j) <= PITCH * ratio * (1 + 1e-9) < rung_scale(j + 1)
    assert rungs_for(CAM, (100.0, 200.0), 10.0) == []  # finer than level 0: no rung


@pytest.mark.parametrize("pattern", ["checker1", "checker2", "sine40m"])
def test_patterns_stay_as_grey_as_the_reference_between_and_at_the_rungs(
    patterns: dict[str, PreparedScene], pattern: str
) -> None:
    """tests/test_antialias.py holds the ladder to the exact filter's 1.3x at its altitudes
    (measured worst 1.13x: the 2 px checker at 2.5 km, 37 degrees). Across the default
    range (its ends, middle, halfway between two rungs and either side of a rung's switch)
    the reference's rotated box nearly cancels the checkers at some altitudes (grey sd
    1.3 to 3 at 2.6 to 2.75 km, 37 degrees) where the rungs' axis-aligned one leaves a few
    grey levels: there the bound is 6 grey levels above the reference (measured worst 5.5:
    the 2 px checker at 2,633 m, 7.5 against 2.0, on a 240-level contrast); the fast
    filter leaves 34 above it at 3 km."""
    scene = patterns[pattern]
    renderer = Renderer(scene, RenderContext(CAM, filter="ladder"))
    fast = Renderer(scene, RenderContext(CAM, filter="fast"))
    for altitude in _between_and_at_the_ends(2000.0, 3000.0):
        for yaw in YAWS:
            pose = centre_pose(altitude, yaw)
            ref = reference(scene, pose, CAM).std()
            got = renderer.render(pose).astype(float).std()
            assert got <= 1.3 * ref + 0.5 or got <= ref + 6.0, (
                f"{pattern} at {altitude:.0f} m, yaw {yaw}: grey sd {got:.1f}, reference {ref:.1f}"
            )
    # and the test can fail: the fast filter, the same cost a crop, does
    pose = centre_pose(3000.0, 0.0)
    if pattern == "checker2":
        assert fast.render(pose).astype(float).std() > reference(scene, pose, CAM).std() + 30.0


def _between_and_at_the_ends(lo: float, hi: float) -> list[float]:
    """Altitudes at both ends of a range, in the middle, and halfway between two rungs
    and just either side of a rung's switch."""
    ratio = lambda a: CAM.gsd(a) / 10.0  # noqa: E731
    altitude = lambda r: lo * r / ratio(lo)  # noqa: E731  ground sampling is linear in altitude
    j = rung_index(ratio((lo + hi) / 2))
    assert j is not None
    switch = altitude(rung_scale(j + 1) / PITCH)  # where rung j + 1 takes over
    mid_rung = altitude(rung_scale(j + 0.5) / PITCH)
    return [lo, (lo + hi) / 2, mid_rung, switch * 0.999, switch * 1.001, hi]


@pytest.mark.parametrize("yaw_deg", [0.0, 37.0, -121.0])
def test_markers_land_where_the_geometry_says_between_and_at_the_rungs(yaw_deg: float) -> None:
    """Within 0.3 px, as the exact filter (tests/test_antialias.py holds the ladder to it at
    its altitudes): across the default range at its ends, in its middle, halfway between
    two rungs and either side of a rung's switch."""
    for altitude in _between_and_at_the_ends(2000.0, 3000.0):
        antialias.test_markers_land_where_the_geometry_says("ladder", 0.3, altitude, yaw_deg)


# No no-data blended: tests/test_antialias.py's no-data test runs for the ladder too.


@pytest.mark.skipif(not OSCD.is_dir(), reason=f"{OSCD} is absent (a clone outside the workspace)")
def test_real_areas_at_2_to_3_km_match_the_reference(tmp_path: Path) -> None:
    """The exact filter's test, for the ladder: correlation at least 0.995 in every crop
    (measured worst 0.997; the fast filter 0.973), at random altitudes of the default range
    and at its ends, its middle, halfway between two rungs and either side of a switch
    (where a rung's prefilter is at its weakest and its strongest)."""
    ends = tuple(_between_and_at_the_ends(2000.0, 3000.0))
    assert worst_real_correlation(tmp_path, "ladder", ends) >= 0.995


def test_rungs_are_cached_beside_the_scene_built_once_and_rebuilt_when_damaged(
    fake_tile: Path, cache: SceneCache, caplog: pytest.LogCaptureFixture
) -> None:
    cam = Camera(width=16, height=16, hfov_deg=60.0)
    render = RenderContext(cam, (400.0, 700.0), filter="ladder")
    scene = load_scene(SceneSource(fake_tile), cache=cache)
    with caplog.at_level("INFO", logger="hinted.ladder"):
        n = prepare_rungs(scene, render)
    js = rungs_for(cam, render.altitude_range, scene.grid.pixel_size)
    assert n == len(js) > 1 and caplog.text.count("prepared rung") == n
    folders = sorted((cache.root / "rungs").iterdir())
    assert len(folders) == n and all(f.name.startswith(scene.path.name) for f in folders)  # type: ignore[union-attr]
    # another process (a new scene object on the same cache) opens them, builds nothing
    caplog.clear()
    again = load_scene(SceneSource(fake_tile), cache=SceneCache(cache.root))
    with caplog.at_level("INFO", logger="hinted.ladder"):
        prepare_rungs(again, render)
    assert "prepared rung" not in caplog.text
    held = rungs(again).held()
    assert all(isinstance(r.pixels, np.memmap) for r in held)
    pose = PoseSampler(cam, scene.grid, scene.validity, (550.0, 550.0)).sample_many(1, 1)[0]
    crop = Renderer(again, RenderContext(cam, filter="ladder")).render(pose)
    assert np.array_equal(crop, Renderer(scene, RenderContext(cam, filter="ladder")).render(pose))
    # a truncated rung file is rebuilt, not read
    (folders[0] / "pixels.npy").write_bytes(b"\x93NUMPY")
    third = load_scene(SceneSource(fake_tile), cache=SceneCache(cache.root))
    with caplog.at_level("INFO", logger="hinted.ladder"):
        prepare_rungs(third, render)
    assert caplog.text.count("prepared rung") == 1
    # the other filters build none
    assert prepare_rungs(third, RenderContext(cam, (400.0, 700.0), filter="exact")) == 0


def test_the_stream_the_preview_and_hinted_crops_render_through_the_ladder(
    fake_tile: Path, tmp_path: Path
) -> None:
    """``filter: ladder`` reaches every part that renders: the stream's batches (rungs
    built ahead for its altitudes), the REST preview and hinted-crops; each crop is the
    ladder renderer's, not another filter's. Outside the stream's altitudes the preview
    draws with the exact filter and builds no rung (a client asking many altitudes costs
    the server no disk)."""
    from fastapi.testclient import TestClient

    from generator.crops import main as crops_main
    from generator.serve.batches import BatchMaker
    from generator.serve.preview import create_app

    cam = Camera(width=32, height=32)
    region = build_region(
        "fake", [SceneSource(fake_tile, scene_id="fake")], cache=SceneCache(tmp_path / "c")
    )
    render = RenderContext(cam, (150.0, 200.0), filter="ladder")
    scene = region.scene("fake")
    maker = BatchMaker(region, render, split=None)
    assert len(rungs(scene).held()) == len(rungs_for(cam, (150.0, 200.0), 10.0)) > 0
    sample = maker.sample(3)
    frame = maker.renderers[sample.scene_id].render(sample.pose)
    assert np.array_equal(
        frame, Renderer(scene, RenderContext(cam, filter="ladder")).render(sample.pose)
    )
    assert not np.array_equal(
        frame, Renderer(scene, RenderContext(cam, filter="exact")).render(sample.pose)
    )

    client = TestClient(create_app(region, render, max_size=256))
    folders = sorted((tmp_path / "c" / "rungs").iterdir())

    def preview(pose: Pose, side: int = 32) -> np.ndarray:
        r = client.get(
            "/preview",
            params={"scene": "fake", "x": pose.x, "y": pose.y, "altitude": pose.altitude}
            | {"yaw": pose.yaw, "width": side, "height": side},
        )
        assert r.status_code == 200, r.text
        return cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]

    inside = Pose(x=600500.0, y=4999500.0, altitude=180.0, yaw=0.5)
    ladder = Renderer(scene, RenderContext(cam, filter="ladder")).render(inside)
    assert np.array_equal(preview(inside), ladder)
    assert not np.array_equal(
        ladder, Renderer(scene, RenderContext(cam, filter="exact")).render(inside)
    )
    # another lens (coarser pixels at the same altitude) asks for a rung the stream's
    # does not: the exact filter's crop, and no rung built
    lens = Camera(width=20, height=20)
    assert rung_index(lens.gsd(180.0) / 10.0) not in rungs_for(cam, (150.0, 200.0), 10.0)
    assert np.array_equal(
        preview(inside, 20), Renderer(scene, RenderContext(lens, filter="exact")).render(inside)
    )
    assert not np.array_equal(
        Renderer(scene, RenderContext(lens, filter="exact")).render(inside),
        Renderer(scene, RenderContext(lens, filter="fast")).render(inside),
    )
    assert sorted((tmp_path / "c" / "rungs").iterdir()) == folders
    assert len(rungs(scene).held()) == len(folders)
    # a scene sent to another process keeps the limit (and opens its rungs again there)
    sent = pickle.loads(pickle.dumps(rungs(scene)))
    assert sent.held() == [] and sent.allowed(0, LADDER_STEPS) and not sent.allowed(1, LADDER_STEPS)

    out = tmp_path / "crops"
    args = ["--out", str(out), "--count", "1", "--source", str(fake_tile)]
    args += ["--cache", str(tmp_path / "c2"), "--width", "32", "--height", "32"]
    assert crops_main([*args, "--altitude", "150", "200", "--filter", "ladder"]) == 0
    assert any((tmp_path / "c2" / "rungs").iterdir())  # its own cache: it built them


def test_rungs_of_an_earlier_version_are_swept(fake_tile: Path, tmp_path: Path) -> None:
    """A cache opened after a rung's content changed (LADDER_VERSION) drops the rungs no
    key asks for any more, and keeps the current ones and builds in progress."""
    cache = SceneCache(tmp_path / "c")
    scene = load_scene(SceneSource(fake_tile), cache=cache)
    prepare_rungs(
        scene, RenderContext(Camera(width=16, height=16), (400.0, 700.0), filter="ladder")
    )
    current = sorted((cache.root / "rungs").iterdir())
    assert current and all(f.name.endswith(f"-v{LADDER_VERSION}") for f in current)
    stale = [cache.root / "rungs" / f"{scene.path.name}-8-{j}-v{v}" for j, v in ((3, 1), (4, 0))]  # type: ignore[union-attr]
    for f in stale:
        f.mkdir()
        (f / "pixels.npy").write_bytes(b"old")
    building = cache.root / "rungs" / f".{scene.path.name}-8-5-v1.tmp-live"  # type: ignore[union-attr]
    building.mkdir()
    removed = sweep_rungs(cache.root)  # as a process's first rung from the cache does
    assert sorted(removed) == sorted(stale)
    assert sorted(p for p in (cache.root / "rungs").iterdir() if p != building) == current


def test_a_rung_built_in_strips_equals_one_built_whole(monkeypatch: pytest.MonkeyPatch) -> None:
    """Strips and bands of a few rows (so that a small image spans many of each) give the
    rung that OpenCV's area resample of the whole image and the same sharpened 2 x 2
    mean over it give, with and without a mask: nothing lost or doubled at a strip's or
    a band's edge."""
    from generator.render import ladder

    monkeypatch.setattr(ladder, "_STRIP", 16)
    monkeypatch.setattr(ladder, "_BAND", 5)
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (203, 187, 3), dtype=np.uint8)
    valid = rng.random(img.shape[:2]) > 0.05
    valid[:40, :50] = False
    a = ladder.SHARPEN
    k = np.array([-a, 1 + a, 1 + a, -a], np.float32) / 2

    def second(x: np.ndarray) -> np.ndarray:
        padded = cv2.copyMakeBorder(x, 1, 1, 1, 1, cv2.BORDER_REPLICATE)
        h, w = x.shape[:2]
        return cv2.sepFilter2D(padded, cv2.CV_32F, k, k, anchor=(0, 0))[: h - 1, : w - 1]

    for j in (1, 5, 11, 20):
        hj, wj = ladder._sizes(*img.shape[:2], j, LADDER_STEPS)

        def area(x: np.ndarray, size: tuple[int, int] = (wj, hj)) -> np.ndarray:
            return cv2.resize(x.astype(np.float32), size, interpolation=cv2.INTER_AREA)

        whole = second(area(img))
        n, d = second(area(img * valid[..., None])), second(area(valid))[..., None]
        masked = np.where(d > 1e-3, n / np.maximum(d, 1e-3), 0.0)
        for v, want in ((None, whole), (valid, masked)):
            got = build_rung(img, v, j).pixels.astype(int)
            diff = np.abs(got - np.clip(np.rint(want), 0, 255))
            assert got.shape == want.shape and diff.max() <= 1 and (diff > 0).mean() < 1e-3


def _replica(tile: str, root: str, start: Any, out: Any) -> None:
    """One replica of a farm starting on a shared cache: opens the scene (built by whoever
    comes first) and prepares its rungs, as BatchMaker does; reports the rungs it built."""
    import time

    import generator.render.rungs as cache_module

    built: list[int] = []
    real = cache_module.build_rung

    def counted(*args: Any, **kw: Any) -> Any:
        built.append(args[2])
        time.sleep(0.3)  # a build long enough for the others to reach the lock meanwhile
        return real(*args, **kw)

    cache_module.build_rung = counted  # type: ignore[assignment]
    render = RenderContext(Camera(width=16, height=16, hfov_deg=60.0), (400.0, 700.0))
    start.wait(60)
    scene = load_scene(SceneSource(Path(tile)), cache=SceneCache(Path(root)))
    prepare_rungs(scene, render)
    sampler = PoseSampler(render.camera, scene.grid, scene.validity, (550.0, 550.0))
    crop = Renderer(scene, RenderContext(render.camera)).render(
        sampler.sample_many(1, 1)[0]
    )  # the default
    out.put((built, crop.tobytes()))


def test_replicas_starting_together_build_each_rung_once(fake_tile: Path, tmp_path: Path) -> None:
    """Four processes on one host's cache, released at once with nothing built: the scene's
    rungs are built once in all (the first replica to take each rung's lock; the others wait,
    then open them), and all four render the same crop through them."""
    import multiprocessing

    n = 4
    ctx = multiprocessing.get_context("spawn")
    start, out = ctx.Barrier(n), ctx.Queue()
    procs = [
        ctx.Process(target=_replica, args=(str(fake_tile), str(tmp_path / "c"), start, out))
        for _ in range(n)
    ]
    for p in procs:
        p.start()
    got = [out.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(30)
        assert p.exitcode == 0
    cam = Camera(width=16, height=16, hfov_deg=60.0)
    js = rungs_for(cam, (400.0, 700.0), 10.0)
    builds = sorted(j for built, _ in got for j in built)
    assert len(js) > 1 and builds == sorted(js), (builds, js)
    assert len({crop for _, crop in got}) == 1
