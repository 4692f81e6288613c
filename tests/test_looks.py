"""Photometric augmentation and synthetic clouds: what each step does to the pixels, that a
sample's seed reproduces its look and leaves its pose alone, that evaluation sets take no
training look, and that the header, the preview and the checkpoint say what was drawn."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from generator.render.clouds import paint_clouds, quantile
from generator.render.context import RenderContext
from generator.render.looks import LookPainter, draw_look, draw_looks, look_rng, only_clouds
from generator.scenes.regions import Region
from generator.serve.batches import BatchMaker
from generator.serve.preview import create_app
from generator.serve.stream import RenderServer, SocketOptions
from generator.settings import load_settings
from protocols import (
    Augmentation,
    Camera,
    CloudLayer,
    Look,
    Pose,
    RenderRequest,
    Split,
    decode_reply,
    encode_request,
)
from protocols.looks import PLAIN
from protocols.settings import SettingsError
from tests.conftest import small_region

CAM = Camera(width=64, height=64)
ALT = (1500.0, 2000.0)
POSE = Pose(x=0.0, y=0.0, altitude=1800.0)


@pytest.fixture(scope="module")
def region(tmp_path_factory: pytest.TempPathFactory) -> Region:
    return small_region(tmp_path_factory, n_dates=4)  # two training dates, two test dates


def _grey(value: int = 120) -> np.ndarray:
    rng = np.random.default_rng(0)  # a textured grey: contrast and blur have something to do
    return np.clip(value + rng.normal(0, 20, (64, 64, 3)), 0, 255).astype(np.uint8)


def _apply(look: Look, crop: np.ndarray, region: Region, seed: int = 1) -> np.ndarray:
    scene = region.scenes[0]
    out = crop.copy()
    LookPainter({s.id: s for s in region.scenes}, CAM).apply(out, look, POSE, scene.id, seed)
    return out


def test_each_step_does_what_its_name_says(region: Region) -> None:
    crop = _grey()
    assert np.array_equal(_apply(Look(), crop, region), crop)  # the plain look is no change
    brighter = _apply(Look(gain=(1.2, 1.2, 1.2)), crop, region)
    assert brighter.mean() == pytest.approx(1.2 * crop.mean(), rel=0.02)
    red = _apply(Look(gain=(1.3, 1.0, 1.0)), crop, region)  # per channel: a colour cast
    assert red[..., 0].mean() > 1.25 * crop[..., 0].mean()
    assert red[..., 1].mean() == pytest.approx(crop[..., 1].mean(), abs=0.6)
    flat = _apply(Look(contrast=(0.5, 0.5, 0.5)), crop, region)
    assert flat.std() == pytest.approx(0.5 * crop.std(), rel=0.05)
    assert flat.mean() == pytest.approx(crop.mean(), abs=1.0)  # about the crop's mean
    darker = _apply(Look(gamma=(2.0, 2.0, 2.0)), crop, region)
    assert darker.mean() < 0.6 * crop.mean()
    colour = np.stack([_grey(60)[..., 0], _grey(120)[..., 1], _grey(200)[..., 2]], axis=-1)
    grey = _apply(Look(saturation=0.0), colour, region).astype(int)
    assert np.abs(grey[..., 0] - grey[..., 2]).max() <= 1  # no colour left
    veiled = _apply(Look(haze=1.0, veil=210.0), crop, region)
    assert np.all(veiled == 210)
    blurred = _apply(Look(blur=1.5), crop, region)
    assert (
        np.abs(np.diff(blurred.astype(float), axis=1)).mean()
        < 0.5 * np.abs(np.diff(crop.astype(float), axis=1)).mean()
    )
    flat_grey = np.full((64, 64, 3), 128, np.uint8)
    noisy = _apply(Look(noise=5.0), flat_grey, region).astype(float)
    assert noisy.std() == pytest.approx(5.0, rel=0.1) and noisy.mean() == pytest.approx(
        128, abs=0.3
    )


def test_the_colour_transfer_takes_another_dates_colours_at_the_same_place(region: Region) -> None:
    from generator.render.renderer import Renderer

    a, b = region.scenes[0], region.scenes[1]
    ctx = RenderContext(CAM, ALT)
    pose = Pose(x=a.grid.bounds[0] + 1800, y=a.grid.bounds[3] - 1800, altitude=1200.0)
    crop_a, crop_b = Renderer(a, ctx).render(pose), Renderer(b, ctx).render(pose)
    painter = LookPainter({s.id: s for s in region.scenes}, CAM)
    moved = crop_a.copy()
    painter.apply(moved, Look(transfer=b.id), pose, a.id, 0)
    before = np.abs(crop_a.reshape(-1, 3).mean(0) - crop_b.reshape(-1, 3).mean(0)).sum()
    after = np.abs(moved.reshape(-1, 3).mean(0) - crop_b.reshape(-1, 3).mean(0)).sum()
    assert before > 5 and after < 0.5 * before, (before, after)


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a.ravel(), b.ravel())[0, 1])


def test_the_cover_threshold_is_numpys_quantile_to_the_bit() -> None:
    rng = np.random.default_rng(3)
    for _ in range(300):
        values = rng.random((int(rng.integers(1, 40)), int(rng.integers(1, 40))), dtype=np.float32)
        q = float(rng.choice([0.0, 1.0, 0.5, rng.random()]))
        assert quantile(values, q) == float(np.quantile(values, q))


def test_clouds_cover_their_fraction_and_cast_shadows_away_from_the_sun() -> None:
    crop = np.full((128, 128, 3), 100, np.uint8)
    layer = CloudLayer(cover=0.2, thickness=1.0, sun_azimuth_deg=90.0, sun_elevation_deg=45.0,
                       height_m=300.0)  # fmt: skip
    out = crop.copy()
    paint_clouds(out, layer, look_rng(3, 1), gsd_m=10.0)  # each shadow 30 px west of its cloud
    lit, shade = (out[..., 0] > 110).astype(float), (out[..., 0] < 90).astype(float)
    assert 0.15 < lit.mean() < 0.25, lit.mean()  # about the cover (its soft edges aside)
    assert _corr(shade[:, :98], lit[:, 30:]) > 0.4  # the sun in the east: shadows west
    assert _corr(shade[:, 30:], lit[:, :98]) < 0.1
    # a camera heading east sees the east at its top: the shadows fall toward its bottom
    turned = crop.copy()
    paint_clouds(turned, layer, look_rng(3, 1), gsd_m=10.0, yaw=math.pi / 2)
    lit, shade = (turned[..., 0] > 110).astype(float), (turned[..., 0] < 90).astype(float)
    assert _corr(shade[30:], lit[:98]) > 0.4 and _corr(shade[:98], lit[30:]) < 0.1
    again = crop.copy()
    paint_clouds(again, layer, look_rng(3, 1), gsd_m=10.0)
    assert np.array_equal(again, out)  # the same sample, the same clouds
    other = crop.copy()
    paint_clouds(other, layer, look_rng(4, 1), gsd_m=10.0)
    assert not np.array_equal(other, out)  # never the same clouds twice
    clear = crop.copy()
    paint_clouds(clear, layer.model_copy(update={"cover": 0.0}), look_rng(3, 1), gsd_m=10.0)
    assert np.array_equal(clear, crop)


def test_a_seed_reproduces_its_look_and_augmentation_moves_no_pose(region: Region) -> None:
    aug = Augmentation(cloud_probability=0.5)
    looked = BatchMaker(region, RenderContext(CAM, ALT, augmentation=aug))
    plain = BatchMaker(region, RenderContext(CAM, ALT))
    seeds = list(range(12))
    out_a, out_b, out_p = (np.empty((12, 64, 64, 3), np.uint8) for _ in range(3))
    h_a, poses_a = looked.batch(seeds, out_a, replica="r", sequence=0)
    h_b, _ = looked.batch(seeds, out_b, replica="r", sequence=0)
    h_p, poses_p = plain.batch(seeds, out_p, replica="r", sequence=0)
    assert np.array_equal(out_a, out_b) and h_a == h_b  # the seeds reproduce the looks
    assert np.array_equal(poses_a, poses_p)  # the same poses, the same scenes
    assert [s.scene_id for s in h_a.samples] == [s.scene_id for s in h_p.samples]
    assert h_a.version == 5 and h_a.augmentation == aug and h_p.augmentation is None
    assert all(s.look is not None for s in h_a.samples) and h_p.version == 3
    assert any(s.look.clouds for s in h_a.samples) and not all(s.look.clouds for s in h_a.samples)  # type: ignore[union-attr]
    train_ids = {s.id for s in region.split(Split.train)}
    for s in h_a.samples:  # a training date's colours only, never the sample's own
        assert s.look is not None and s.look.transfer in (train_ids - {s.scene_id}) | {None}
        assert s.look == draw_look(aug, s.seed, sorted(train_ids - {s.scene_id}))
    assert not np.array_equal(out_a, out_p)


def test_a_frames_looks_drawn_and_applied_together_are_those_of_one_at_a_time(
    region: Region,
) -> None:
    # every step on: the colour transfer, clouds, gamma, blur and noise on many of the crops
    aug = Augmentation(
        cloud_probability=0.5, gamma_probability=0.5, blur_probability=0.5, transfer=0.7
    )
    ids = [s.id for s in region.scenes][:2]  # two dates, each lending the other its colours
    seeds = [int(s) for s in np.random.SeedSequence(7).generate_state(48, dtype=np.uint64)]
    others = [[i for i in ids if i != ids[k % 2]] for k in range(len(seeds))]
    looks = draw_looks(aug, seeds, others)
    assert looks == [draw_look(aug, s, o) for s, o in zip(seeds, others, strict=True)]
    drawn = [lk for lk in looks if lk is not None]
    for step in ("transfer", "clouds", "gamma", "blur", "noise"):
        assert sum(bool(getattr(lk, step) != getattr(PLAIN, step)) for lk in drawn) >= 5, step
    rng = np.random.default_rng(3)
    crops = np.clip(120 + rng.normal(0, 30, (len(seeds), 64, 64, 3)), 0, 255).astype(np.uint8)
    poses = [
        Pose(x=float(x), y=float(y), altitude=1800.0, yaw=float(t))
        for x, y, t in rng.uniform((-300, -300, 0), (300, 300, 6.28), (len(seeds), 3))
    ]
    scene_ids = [ids[k % 2] for k in range(len(seeds))]
    painter = LookPainter({s.id: s for s in region.scenes}, CAM)
    together, one_by_one = crops.copy(), crops.copy()
    painter.apply_many(together, looks, poses, scene_ids, seeds)
    for k, look in enumerate(looks):
        if look is not None:
            painter.apply(one_by_one[k], look, poses[k], scene_ids[k], seeds[k])
    assert np.array_equal(together, one_by_one)
    assert (together != crops).any(axis=(1, 2, 3)).sum() == len(drawn)  # each drawn look shows


def test_augment_probability_leaves_the_other_crops_as_the_scene_is() -> None:
    every, half = (
        Augmentation(cloud_probability=0.3),
        Augmentation(cloud_probability=0.3, probability=0.5),
    )
    looks = [(draw_look(every, s, ["other"]), draw_look(half, s, ["other"])) for s in range(400)]
    lit = [h for _, h in looks if h is not None and h.gain != PLAIN.gain]
    assert 160 <= len(lit) <= 240  # about half the crops take a photometric look
    for a, h in looks:
        assert a is not None and h is not None and h.clouds == a.clouds  # clouds drawn apart
        if h.gain != PLAIN.gain:  # a drawn look is the one it would be on every crop
            assert h == a
        else:
            assert h.model_copy(update={"clouds": None}) == PLAIN
    # a header's augmentation at the default says nothing of it, as before the setting was
    assert "probability" not in every.model_dump() and half.model_dump()["probability"] == 0.5
    assert Augmentation.model_validate(half.model_dump()) == half
    assert (
        not Augmentation(probability=0.0).drawn
        and Augmentation(probability=0.0, cloud_probability=0.1).drawn
    )
    with pytest.raises(SettingsError, match=r"--augment-probability"):
        load_settings(augment=True, augment_probability=1.5)


def test_evaluation_sets_take_no_training_look_only_the_clouds_asked_for(region: Region) -> None:
    server = RenderServer(
        region, RenderContext(CAM, ALT, augmentation=Augmentation()), SocketOptions("inproc://x")
    )

    def ask(req: RenderRequest):  # type: ignore[no-untyped-def]
        return decode_reply(server.handle(encode_request(req)))  # type: ignore[arg-type]

    clear = ask(RenderRequest(seed=5, count=6))
    cloudy = ask(RenderRequest(seed=5, count=6, clouds=(0.1, 0.3)))
    assert clear.header.augmentation is None and all(s.look is None for s in clear.header.samples)
    assert np.array_equal(clear.poses, cloudy.poses)  # the same samples, under clouds
    for s in cloudy.header.samples:
        assert s.look is not None and s.look.clouds is not None
        assert 0.1 <= s.look.clouds.cover <= 0.3 and s.look.gain == (1.0, 1.0, 1.0)
    assert cloudy.header.augmentation == only_clouds((0.1, 0.3), Augmentation())
    assert not np.array_equal(clear.images, cloudy.images)


def test_look_settings_are_named_and_off_by_default(monkeypatch: pytest.MonkeyPatch) -> None:
    assert load_settings().augmentation is None and load_settings().render.augmentation is None
    monkeypatch.setenv("HINTED_AUGMENT", "true")
    monkeypatch.setenv("HINTED_AUGMENT_HAZE", "0,0.2")
    s = load_settings(clouds=0.25, clouds_cover=(0.0, 0.1))
    aug = s.augmentation
    assert aug is not None and aug.photometric and aug.haze == (0.0, 0.2)
    assert aug.cloud_probability == 0.25 and aug.cloud_cover == (0.0, 0.1)
    assert s.render.augmentation == aug
    with pytest.raises(SettingsError, match=r"--augment-haze.*within 0 to 1"):
        load_settings(augment_haze=(0.5, 2.0))
    with pytest.raises(SettingsError, match=r"--clouds-cover.*low <= high"):
        load_settings(clouds_cover=(0.3, 0.1))
    with pytest.raises(SettingsError, match=r"--clouds\b"):
        load_settings(clouds=1.5)


def test_the_preview_shows_what_training_sees(region: Region) -> None:
    client = TestClient(create_app(region, RenderContext(CAM, ALT), max_size=256))
    scene = region.scenes[0].id
    b = region.grid.bounds
    q = f"/preview?scene={scene}&x={(b[0] + b[2]) / 2}&y={(b[1] + b[3]) / 2}&altitude=1800"

    def png(url: str) -> tuple[np.ndarray, dict[str, str]]:
        r = client.get(url)
        assert r.status_code == 200, r.text
        img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
        return img, dict(r.headers)

    plain, h0 = png(q)
    cloudy, h1 = png(q + "&clouds=0.4&look_seed=3")
    assert "x-look" not in h0 and json.loads(h1["x-look"])["clouds"]["cover"] == 0.4
    assert not np.array_equal(plain, cloudy)
    assert np.array_equal(cloudy, png(q + "&clouds=0.4&look_seed=3")[0])  # the seed draws it
    looked, h2 = png(q + "&augment=true&look_seed=3")
    assert "gain" in json.loads(h2["x-look"]) and not np.array_equal(plain, looked)
    _, h3 = png("/preview/random?seed=2&clouds=0.2")
    assert math.isclose(json.loads(h3["x-look"])["clouds"]["cover"], 0.2)
    for bad in ("&clouds=1.5", "&clouds=x", "&look_seed=-1"):
        r = client.get(q + bad)
        assert r.status_code == 422 and r.json()["detail"][0]["loc"][0] == "query", bad
    doc = client.get("/openapi.json").json()["paths"]
    for path in ("/preview", "/preview/random"):  # the header is documented where it is sent
        assert "X-Look" in doc[path]["get"]["responses"]["200"]["headers"], path


def test_a_checkpoint_says_what_its_crops_went_through(region: Region, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from trainer.data.stream import LocalSource
    from trainer.infer.hints import RefineConfig
    from trainer.nets.checkpoint import CHECKPOINT, load_checkpoint
    from trainer.nets.models import ModelConfig
    from trainer.train import TrainConfig, Trainer

    aug = Augmentation(noise=(0.0, 2.0))
    maker = BatchMaker(region, RenderContext(Camera(width=32, height=32), ALT, augmentation=aug))

    def make(i: int):  # type: ignore[no-untyped-def]
        from protocols import decode_batch, encode_batch

        out = np.empty((8, 32, 32, 3), np.uint8)
        header, poses = maker.batch(list(range(8 * i, 8 * i + 8)), out, replica="r", sequence=i)
        return decode_batch([bytes(p) for p in encode_batch(header, out, poses)])

    def cfg(steps: int) -> TrainConfig:
        return TrainConfig(
            model=ModelConfig(kind="posenet2", backbone="small", hidden=(16,)), steps=steps,
            whitening_poses=1000, eval_every=0, log_every=1000, refine=RefineConfig(max_iter=1),
        )  # fmt: skip

    Trainer(cfg(3), LocalSource(make), tmp_path / "run").train()
    looks = load_checkpoint(tmp_path / "run" / CHECKPOINT)["looks"]
    assert looks == [{"augmentation": aug.model_dump(mode="json"), "batches": 3}]
    Trainer(cfg(5), LocalSource(make), tmp_path / "run").train()  # resumed: counted on
    assert load_checkpoint(tmp_path / "run" / CHECKPOINT)["looks"][0]["batches"] == 5
