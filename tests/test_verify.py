"""Answers checked against the map: the scores, verification among hypotheses, the
render-and-compare search, the calibration of "not found", and the classic matcher, on
a generated map whose truth is known."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from generator.match.ncc import NCCMatcher, turned
from generator.render.context import RenderContext
from generator.render.renderer import Renderer
from generator.scenes.cache import PreparedScene, SceneCache
from generator.scenes.synthetic import SyntheticConfig, synthetic_region
from protocols import Camera, Pose
from trainer.infer.verify import (
    Calibration,
    Search,
    features,
    footprint_m,
    refine_pose,
    similarity,
    verify,
)

CAM = Camera(width=48, height=48, hfov_deg=60)
ALT = (300.0, 400.0)


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> PreparedScene:
    """The first date of a 512 px synthetic region (5 km at 10 m): fields, roads, a town."""
    cfg = SyntheticConfig(size=512, lookalike_px=100, n_towns=1)
    region = synthetic_region(cfg, cache=SceneCache(tmp_path_factory.mktemp("cache")))
    return region.scenes[0]


@pytest.fixture(scope="module")
def renderer(scene: PreparedScene) -> Renderer:
    return Renderer(scene, RenderContext(CAM, ALT))


def _centre(scene: PreparedScene, dx: float = 0.0, dy: float = 0.0, yaw: float = 0.4) -> Pose:
    left, bottom, right, top = scene.grid.bounds
    return Pose(x=(left + right) / 2 + dx, y=(bottom + top) / 2 + dy, altitude=350.0, yaw=yaw)


def test_each_score_is_one_on_the_same_view_and_robust_where_it_says(
    renderer: Renderer, scene: PreparedScene
) -> None:
    view = renderer.render(_centre(scene), max_invalid=None)
    elsewhere = renderer.render(_centre(scene, 1200, -900), max_invalid=None)
    brighter = np.clip(view.astype(np.float32) * 0.6 + 60, 0, 255).astype(np.uint8)
    inverted = 255 - view
    for score in ("ncc", "gradient", "orientation"):
        f = features(np.stack([view, elsewhere, brighter, inverted]), score)  # type: ignore[arg-type]
        s = similarity(f[0], f)
        assert s[0] == pytest.approx(1.0, abs=1e-5), score
        assert s[1] < 0.5, score  # another place matches poorly
        assert s[2] > 0.9, score  # a date's gain and offset change little
    f = features(np.stack([view, inverted]), "orientation")
    assert similarity(f[0], f)[1] > 0.95  # blind to a reversal of contrast
    f = features(np.stack([view, inverted]), "ncc")
    assert similarity(f[0], f)[1] < -0.95  # NCC sees it as the opposite
    flat = np.full((1, 48, 48, 3), 100, np.uint8)
    assert not features(flat, "gradient").any()  # a flat view matches nothing
    with pytest.raises(ValueError, match="unknown score 'sift'; choose one of ncc"):
        features(flat, "sift")  # type: ignore[arg-type]


def test_verify_keeps_the_hypothesis_whose_view_matches(
    renderer: Renderer, scene: PreparedScene
) -> None:
    truth = _centre(scene)
    query = renderer.render(truth, max_invalid=None)
    far = _centre(scene, -1500, 1100)
    off_map = _centre(scene, 10_000, 0)
    near = _centre(scene, 110, -80, yaw=0.5)  # a right hypothesis, a few hundred metres off
    search = Search(radius_m=200, heading_deg=15)
    got = verify(query, [far, off_map, near], renderer.draw, CAM, search, "gradient")
    assert got.index == 2 and got.start == near
    assert got.scores[1] == -math.inf  # off the map: no view, never chosen
    assert got.scores[2] > got.scores[0] + 0.1
    assert math.hypot(got.pose.x - truth.x, got.pose.y - truth.y) < 15  # its search ended there
    assert got.score > 0.5 and got.renders > 0
    with pytest.raises(ValueError, match="at least one hypothesis"):
        verify(query, [], renderer.draw, CAM, search)


def test_the_search_brings_a_nearby_start_to_the_truth(
    renderer: Renderer, scene: PreparedScene
) -> None:
    truth = _centre(scene)
    query = renderer.render(truth, max_invalid=None)
    start = Pose(x=truth.x + 90, y=truth.y - 70, altitude=330.0, yaw=truth.yaw + math.radians(8))
    search = Search(radius_m=200, heading_deg=15, altitude_frac=0.15)
    r = refine_pose(query, start, renderer.draw, CAM, search)
    assert math.hypot(r.pose.x - truth.x, r.pose.y - truth.y) < 15
    assert abs(math.degrees(r.pose.yaw - truth.yaw)) < 3
    assert abs(r.pose.altitude - truth.altitude) < 25
    assert r.score > 0.6 and r.renders > 0
    f = features(query)[0]
    start_score = float(similarity(f, features(renderer.render(start, max_invalid=None)))[0])
    assert r.score > start_score + 0.3


def test_the_window_follows_the_networks_uncertainty() -> None:
    fp = footprint_m(CAM, 350.0)
    assert fp == pytest.approx(2 * 350 * math.tan(math.radians(30)))
    small = Search.of_model(math.log(10.0), math.log(0.01), fp)
    assert small.radius_m == pytest.approx(fp / 4) and small.heading_deg == 10.0
    mid = Search.of_model(math.log(300.0), math.log(0.5), fp)
    assert mid.radius_m == pytest.approx(300.0)
    assert mid.heading_deg == pytest.approx(math.degrees(2 * math.asin(0.25)))
    big = Search.of_model(math.log(1e5), math.log(5.0), fp)
    assert big.radius_m == pytest.approx(2 * fp) and big.heading_deg == 90.0
    with pytest.raises(ValueError, match="radius_m of nan"):
        Search(radius_m=float("nan"))
    with pytest.raises(ValueError, match="at least one level"):
        Search(levels=0)
    with pytest.raises(ValueError, match="at least one level"):
        Search(screen=0)


def test_the_calibration_flags_the_far_answers_and_keeps_the_near_ones() -> None:
    rng = np.random.default_rng(0)
    near_scores = rng.normal(0.7, 0.08, 200)
    far_scores = rng.normal(0.3, 0.08, 200)
    scores = np.concatenate([near_scores, far_scores, [-math.inf]])
    errors = np.concatenate([rng.uniform(0, 90, 200), rng.uniform(1500, 5000, 200), [9e3]])
    c = Calibration.fit(scores, errors)
    found = c.found(scores)
    assert np.mean(found[:200]) >= 0.9  # at most a tenth of the near answers flagged
    assert np.mean(~found[200:]) > 0.95  # nearly every far one flagged
    conf = c.confidence(np.array([0.2, 0.5, 0.8]))
    assert conf[0] < 0.1 < conf[1] < 0.9 < conf[2]
    assert c.confidence(-math.inf) < 1e-3  # a view not drawn is no confidence
    with pytest.raises(ValueError, match="needs tuning answers"):
        Calibration.fit(np.array([]), np.array([]))


def test_draw_leaves_poses_off_the_map_black_and_says_so(
    renderer: Renderer, scene: PreparedScene
) -> None:
    images, drawn = renderer.draw([_centre(scene), _centre(scene, 1e5, 0)])
    assert drawn.tolist() == [True, False]
    assert images[0].any() and not images[1].any()


def test_the_turned_map_maps_back_to_the_map() -> None:
    rng = np.random.default_rng(1)
    area = rng.random((60, 90)).astype(np.float32)
    for yaw in (0.0, 0.7, math.pi / 2, 2.5):
        canvas, back = turned(area, yaw)
        # every canvas pixel well inside shows the area's pixel its matrix names
        for q in (
            (canvas.shape[1] // 2, canvas.shape[0] // 2),
            (canvas.shape[1] // 2 + 5, canvas.shape[0] // 2 - 3),
        ):
            c, r = back @ np.array([q[0], q[1], 1.0])
            assert (
                canvas[q[1], q[0]] == pytest.approx(area[round(r), round(c)], abs=0.35)
                or abs(c - round(c)) > 0.2
                or abs(r - round(r)) > 0.2
            )


def test_the_matcher_finds_a_crop_of_the_map_it_was_cut_from(
    renderer: Renderer, scene: PreparedScene
) -> None:
    m = NCCMatcher(scene, CAM, ALT, altitudes=3, headings=24)
    for dx, dy, yaw in ((0, 0, 0.4), (-800, 600, 2.2), (900, -1000, -1.3)):
        truth = _centre(scene, dx, dy, yaw)
        got = m.match(renderer.render(truth, max_invalid=None))
        assert math.hypot(got.pose.x - truth.x, got.pose.y - truth.y) < 40, (dx, dy)
        turn = abs((math.degrees(got.pose.yaw - truth.yaw) + 180) % 360 - 180)
        assert turn <= 10, (dx, dy)
        assert got.score > 0.5 and got.templates == 3 * 24
    # a fix's window: only the map near it is searched, and a crop elsewhere is not found
    truth = _centre(scene, -800, 600, 2.2)
    query = renderer.render(truth, max_invalid=None)
    near = m.match(query, (truth.x + 100, truth.y, 300.0))
    assert math.hypot(near.pose.x - truth.x, near.pose.y - truth.y) < 40
    away = m.match(query, (truth.x + 2000, truth.y - 1500, 200.0))
    assert math.hypot(away.pose.x - truth.x - 2000, away.pose.y - truth.y + 1500) < 1000
    with pytest.raises(ValueError, match="the matcher takes this camera's 48 x 48"):
        m.match(np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(ValueError, match="altitude range"):
        NCCMatcher(scene, CAM, (0.0, 10.0))


def test_map_check_answers_each_way_from_a_checkpoint(
    tiny_checkpoint: Path, tmp_path: Path
) -> None:
    """The tiny checkpoint's answer refined against its own map, and the matcher beside it:
    each answer lies in the map, and the verified one scores at least its start."""
    from generator.scenes.regions import build_region
    from generator.scenes.sources import SceneSource
    from orchestration.mapcheck import MapCheck
    from tests.conftest import write_fake_tile
    from trainer.infer.locate import Locator

    cam = Camera(width=32, height=32)
    region = build_region(
        "fake",
        [SceneSource(write_fake_tile(tmp_path / "fake.tif"), scene_id="fake")],
        cache=SceneCache(tmp_path / "c"),
    )
    ctx = RenderContext(cam, (120.0, 200.0))
    check = MapCheck(region.scenes[0], ctx, score="ncc")
    r = Renderer(region.scenes[0], ctx)
    left, bottom, right, top = region.grid.bounds
    truth = Pose(x=(left + right) / 2, y=(bottom + top) / 2, altitude=150.0, yaw=0.3)
    image = r.render(truth, max_invalid=None)
    loc = Locator(tiny_checkpoint)
    location = loc.locate(image)
    checked = check.located(image, location, loc.s_x, loc.s_q)
    assert left <= checked.pose.x <= right and bottom <= checked.pose.y <= top
    start = float(
        similarity(features(image, "ncc")[0], features(r.draw([location.pose])[0], "ncc"))[0]
    )
    assert checked.score is not None and checked.score >= start - 1e-6
    assert checked.start == location.hypotheses[0].pose  # PoseNet2: one hypothesis
    assert checked.confidence is None and checked.renders > 1
    matched = check.matched(image)  # the fake tile is nearly a ramp: where, not how well
    assert left <= matched.pose.x <= right and bottom <= matched.pose.y <= top
    assert matched.score is not None and matched.score > 0.5 and matched.renders == 5 * 36
    calibrated = check.with_score("ncc", Calibration(a=10.0, b=-5.0, threshold=0.5))
    c2 = calibrated.located(image, location, loc.s_x, loc.s_q)
    assert c2.confidence is not None and c2.found == (c2.score >= 0.5)


def test_hinted_locate_checks_its_answer_against_the_map(
    tiny_checkpoint: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """hinted-locate with --tiles/--region: the answer is verified and refined (its score,
    no confidence without a calibration), a calibration.json beside the checkpoint adds the
    confidence and 'not found', --method match runs the matcher, and a bad map or
    calibration is one line."""
    import json
    import shutil

    import cv2

    from orchestration.locate_cli import main
    from orchestration.mapcheck import CALIBRATION, write_calibration
    from tests.conftest import write_fake_tile

    monkeypatch.setenv("HINTED_CACHE_DIR", str(tmp_path / "cache"))
    ckpt = tmp_path / "run" / "checkpoint.pt"
    ckpt.parent.mkdir()
    shutil.copy(tiny_checkpoint, ckpt)
    area = tmp_path / "tiles" / "fake"
    area.mkdir(parents=True)
    write_fake_tile(area / "fake.tif")
    write_fake_tile(area / "other.tif")
    (area / "region.yaml").write_text(
        "scenes:\n  - {path: fake.tif, id: fake, split: train}\n"
        "  - {path: other.tif, id: other, split: test}\n"
    )
    from generator.scenes.tiles import region_from_tiles

    region = region_from_tiles(tmp_path / "tiles", "fake", cache=SceneCache(tmp_path / "cache"))
    cam = Camera(width=32, height=32)
    left, bottom, right, top = region.grid.bounds
    truth = Pose(x=(left + right) / 2, y=(bottom + top) / 2, altitude=150.0, yaw=0.3)
    crop = Renderer(region.scenes[0], RenderContext(cam, (120.0, 200.0))).render(truth)
    frame = tmp_path / "frame.png"
    cv2.imwrite(str(frame), cv2.cvtColor(crop, cv2.COLOR_RGB2BGR))
    base = [str(frame), "--checkpoint", str(ckpt), "--tiles", str(tmp_path / "tiles"),
            "--region", "fake", "--json"]  # fmt: skip
    assert main(base) == 0
    a = json.loads(capsys.readouterr().out)
    assert a["check"]["method"] == "verify" and a["check"]["found"] is None
    assert a["check"]["renders"] > 1 and -1 <= a["check"]["score"] <= 1
    assert left <= a["pose"]["x"] <= right and bottom <= a["pose"]["y"] <= top
    assert a["hypotheses"][0]["score"] is not None
    write_calibration(ckpt.parent, "gradient", Calibration(a=10.0, b=-5.0, threshold=2.0), "a test")
    assert main(base) == 0
    c = json.loads(capsys.readouterr().out)["check"]
    assert c["found"] is False and c["threshold"] == 2.0 and 0 <= c["confidence"] <= 1
    assert main(base[:-1]) == 0
    assert "NOT FOUND (below 2.000; do not trust it)" in capsys.readouterr().out
    assert main([*base, "--method", "match"]) == 0
    m = json.loads(capsys.readouterr().out)["check"]
    assert m["method"] == "match" and m["renders"] == 5 * 36
    assert main([*base, "--method", "network"]) == 0
    assert "check" not in json.loads(capsys.readouterr().out)
    (ckpt.parent / CALIBRATION).write_text("{not json")
    assert main(base) == 1
    assert "calibration.json: not a readable calibration" in capsys.readouterr().err
    (ckpt.parent / CALIBRATION).unlink()
    assert main([*base[:5], "--region", "nowhere", "--json"]) == 1
    assert "the map:" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(frame), "--checkpoint", str(ckpt), "--method", "verify"])
    assert "checks against the map: give --tiles and --region" in capsys.readouterr().err


def test_post_localize_checks_against_the_map_when_served_with_one(
    tiny_checkpoint: Path, tmp_path: Path
) -> None:
    import cv2
    from fastapi.testclient import TestClient

    from generator.scenes.regions import build_region
    from generator.scenes.sources import SceneSource
    from orchestration.locate_api import create_app
    from orchestration.mapcheck import MapCheck
    from tests.conftest import write_fake_tile
    from trainer.infer.locate import Locator

    cam = Camera(width=32, height=32)
    region = build_region(
        "fake",
        [SceneSource(write_fake_tile(tmp_path / "fake.tif"), scene_id="fake")],
        cache=SceneCache(tmp_path / "c"),
    )
    ctx = RenderContext(cam, (120.0, 200.0))
    left, bottom, right, top = region.grid.bounds
    truth = Pose(x=(left + right) / 2, y=(bottom + top) / 2, altitude=150.0, yaw=0.3)
    ok, png = cv2.imencode(".png", Renderer(region.scenes[0], ctx).render(truth)[..., ::-1])
    assert ok
    loc = Locator(tiny_checkpoint)
    client = TestClient(create_app(loc, loc.crs, check=MapCheck(region.scenes[0], ctx)))
    r = client.post("/localize", content=png.tobytes())
    assert r.status_code == 200 and r.json()["check"]["method"] == "verify"
    r = client.post("/localize?method=network", content=png.tobytes())
    assert r.status_code == 200 and "check" not in r.json()
    r = client.post("/localize?method=match", content=png.tobytes())
    assert r.status_code == 200 and r.json()["check"]["renders"] == 5 * 36
    assert client.post("/localize?method=sift", content=png.tobytes()).status_code == 422
    plain = TestClient(create_app(loc, loc.crs))
    r = plain.post("/localize?method=verify", content=png.tobytes())
    assert r.status_code == 422 and "serve with --tiles and --region" in r.json()["detail"]
    assert "check" not in plain.post("/localize", content=png.tobytes()).json()


def test_the_wide_stage_finds_a_start_far_off_in_one_view_a_heading(
    renderer: Renderer, scene: PreparedScene
) -> None:
    """A start 600 m and 70 degrees off, beyond a grid's reach: the wide stage slides the
    query over one widened view a heading and lands within a pooled pixel or two; the grid
    levels after it bring it to the truth."""
    from trainer.infer.verify import ncc_map, wide_search

    truth = _centre(scene)
    query = renderer.render(truth, max_invalid=None)
    start = Pose(x=truth.x - 450, y=truth.y + 400, altitude=350.0, yaw=truth.yaw + math.radians(70))
    search = Search(radius_m=900, heading_deg=180)
    pose, score, views, gsd = wide_search(query, start, renderer.draw_wide, CAM, search)
    assert 0.5 < score <= 1.0
    assert views == 37  # -180..180 every 10 degrees
    assert math.hypot(pose.x - truth.x, pose.y - truth.y) < 2.5 * gsd
    assert abs((math.degrees(pose.yaw - truth.yaw) + 180) % 360 - 180) <= 5
    r = refine_pose(query, start, renderer.draw, CAM, search, wide=renderer.draw_wide)
    assert math.hypot(r.pose.x - truth.x, r.pose.y - truth.y) < 15 and r.score > 0.5
    # verify over hypotheses with the wide stage: the one near the truth wins
    wrong = _centre(scene, -1700, -1500, yaw=2.0)
    got = verify(query, [wrong, start], renderer.draw, CAM, search, wide=renderer.draw_wide)
    assert got.index == 1 and math.hypot(got.pose.x - truth.x, got.pose.y - truth.y) < 15
    # a window off the map scores nothing; a flat query matches nothing
    img, inside = renderer.draw_wide(_centre(scene, 2300, 0), 3, 40)
    assert not inside.all() and inside.any() and img[~inside].mean() < 5  # black but the edge
    t = np.ones((1, 4, 4), np.float32)
    assert np.isneginf(
        ncc_map(
            np.random.default_rng(0).random((1, 10, 10)).astype(np.float32),
            np.ones((10, 10), bool),
            t,
        )
    ).all()
