"""A many-valued truth known by construction (issue 26, first part): the synthetic region's
look-alike patches recorded in its scene descriptor, each evaluation sample's modes, and
the errors against them (trainer/infer/modes.py)."""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from generator.render.context import RenderContext
from generator.render.renderer import Renderer
from generator.scenes.cache import SceneCache
from generator.scenes.synthetic import (
    DEFAULT_DATES,
    SyntheticConfig,
    lookalike_centres,
    lookalike_corners,
    synthetic_region,
)
from generator.serve.batches import BatchMaker
from protocols import Camera, Lookalikes, Pose, modes_of
from trainer.infer.modes import mode_errors, recall_and_best

CAM = Camera(width=64, height=64)
CFG = SyntheticConfig(size=1024, lookalike_px=320, n_towns=1, dates=DEFAULT_DATES[2:3])


def test_a_footprint_inside_a_patch_has_one_mode_per_copy_and_one_across_its_edge() -> None:
    group = Lookalikes(
        width=3000.0, height=3000.0, centres=((0.0, 0.0), (5000.0, 0.0), (0.0, 8000.0))
    )
    # 600 m at the default 100 degree field of view: 1.43 km across, inside the 3 km square
    inside = Pose(x=100.0, y=-50.0, altitude=600.0, yaw=0.3)
    assert modes_of(inside, CAM, [group]) == [(100.0, -50.0), (5100.0, -50.0), (100.0, 7950.0)]
    in_a_copy = Pose(x=5100.0, y=-50.0, altitude=600.0, yaw=0.3)
    assert modes_of(in_a_copy, CAM, [group])[0] == (100.0, -50.0)
    across = Pose(x=700.0, y=0.0, altitude=600.0, yaw=0.3)  # a corner past x = 1500
    assert modes_of(across, CAM, [group]) == [(700.0, 0.0)]


def test_mode_errors_score_a_pick_a_blend_and_k_answers_by_hand() -> None:
    modes = [((0.0, 0.0), (1000.0, 0.0)), ()]
    truth = np.array([[0.0, 0.0], [50.0, 50.0]])
    pick = np.array([[1000.0, 30.0], [50.0, 90.0]])  # the other copy; the second one's own
    e = mode_errors(pick, truth, modes)
    assert e["nearest_mode_m"] == pytest.approx([30.0, 40.0])
    assert e["centroid_m"] == pytest.approx([np.hypot(500, 30), 40.0])
    blend = np.array([[500.0, 0.0], [50.0, 50.0]])  # mode averaging: the centroid
    e = mode_errors(blend, truth, modes)
    assert e["centroid_m"] == pytest.approx([0.0, 0.0]) and e["nearest_mode_m"][0] == 500.0
    answers = np.array([[[0.0, 100.0], [50.0, 50.0]], [[990.0, 0.0], [900.0, 0.0]]])  # K = 2
    rb = recall_and_best(answers, truth, modes, radius=200.0)
    assert rb["recall"] == pytest.approx([1.0, 1.0])
    assert rb["best_of_k_m"] == pytest.approx([10.0, 0.0])
    rb = recall_and_best(answers[:1], truth, modes, radius=200.0)
    assert rb["recall"] == pytest.approx([0.5, 1.0])


def test_the_synthetic_region_records_its_patches_and_samples_their_modes(tmp_path: Path) -> None:
    region = synthetic_region(CFG, cache=SceneCache(tmp_path / "cache"))
    (group,) = region.scenes[0].descriptor.lookalikes
    assert (group.width, group.height) == (3200.0, 3200.0)
    assert list(group.centres) == lookalike_centres(CFG) and "copied" in group.how
    maker = BatchMaker(region, RenderContext(CAM, (600.0, 600.0)))
    samples = [maker.sample(seed) for seed in range(400)]
    many = [s for s in samples if s.modes]
    assert 0 < len(many) < len(samples)
    renderer = Renderer(region.scenes[0], RenderContext(CAM))
    for s in many[:5]:
        assert len(s.modes) == 3 and (s.pose.x, s.pose.y) in s.modes
        assert s.info.modes == s.modes  # what the evaluation set's header carries
        # every mode renders the sample's image (the patches are copies, terrain and all)
        images = [
            renderer.render(s.pose.model_copy(update={"x": x, "y": y})).astype(int)
            for x, y in s.modes
        ]
        assert max(np.abs(images[0] - im).mean() for im in images[1:]) < 1.0
    assert all(not s.info.modes for s in samples if not s.modes)
    # no look-alikes asked for: a region of one-valued truth, its descriptor says so
    plain = synthetic_region(replace(CFG, n_lookalikes=0), cache=SceneCache(tmp_path / "c2"))
    assert plain.scenes[0].descriptor.lookalikes == ()


def test_the_look_alike_settings_reach_the_region_and_a_patch_too_large_is_refused() -> None:
    from generator.errors import RegionError
    from generator.loader import synthetic_config
    from generator.settings import GeneratorSettings

    # every setting given: an earlier test's environment may have set some
    default = synthetic_config(
        GeneratorSettings(synthetic_size=4096, synthetic_lookalikes=3, synthetic_lookalike_px=None)
    )
    assert default == SyntheticConfig()  # the region every earlier run used
    cfg = synthetic_config(
        GeneratorSettings(synthetic_size=1024, synthetic_lookalikes=5, synthetic_lookalike_px=200)
    )
    assert (cfg.size, cfg.n_lookalikes, cfg.lookalike_px) == (1024, 5, 200)
    with pytest.raises(RegionError, match="synthetic_lookalike_px 600: a patch must be at most"):
        synthetic_config(GeneratorSettings(synthetic_size=1024, synthetic_lookalike_px=600))


def test_placed_patches_lie_where_the_setting_says_and_their_modes_render_alike(
    tmp_path: Path,
) -> None:
    from generator.errors import RegionError
    from generator.loader import synthetic_config
    from generator.settings import load_settings

    at = "0.2,0.2 0.8,0.3;0.35,0.8"  # the environment's form; ';' between pairs works too
    settings = load_settings(
        synthetic_size=1024,
        synthetic_lookalikes=3,
        synthetic_lookalike_px=256,
        synthetic_lookalike_at=at,
    )
    cfg = replace(synthetic_config(settings), n_towns=1, dates=DEFAULT_DATES[2:3])
    assert cfg.n_lookalikes == 3 and cfg.lookalike_at == ((0.2, 0.2), (0.8, 0.3), (0.35, 0.8))
    left, top = cfg.origin
    side = cfg.size * cfg.pixel_size
    # each centre where its fractions put it, to the pixel the patch's corner rounds to
    want = [(left + fx * side, top - fy * side) for fx, fy in cfg.lookalike_at]
    assert np.abs(np.subtract(lookalike_centres(cfg), want)).max() <= cfg.pixel_size / 2
    # the key of every earlier region is as it was (their cache entries stay theirs)
    assert "lookalike_at" not in SyntheticConfig().key() and "lookalike_at" in cfg.key()
    region = synthetic_region(cfg, cache=SceneCache(tmp_path / "cache"))
    (group,) = region.scenes[0].descriptor.lookalikes
    assert "places set" in group.how and list(group.centres) == lookalike_centres(cfg)
    maker = BatchMaker(region, RenderContext(CAM, (500.0, 500.0)))
    many = [s for s in (maker.sample(seed) for seed in range(600)) if s.modes][:4]
    assert many
    renderer = Renderer(region.scenes[0], RenderContext(CAM))
    for s in many:
        images = [
            renderer.render(s.pose.model_copy(update={"x": x, "y": y})).astype(int)
            for x, y in s.modes
        ]
        assert max(np.abs(images[0] - im).mean() for im in images[1:]) < 1.0
    # places that cannot be: each refused, naming the setting and what to change
    bad = {
        "0.2,0.2 0.99,0.5": "patch 1 at \\(0.99, 0.5\\) leaves the region",
        "0.3,0.3 0.4,0.35": "patches 0 and 1 overlap",
    }
    for places, message in bad.items():
        with pytest.raises(RegionError, match=f"synthetic_lookalike_at: look-alike {message}"):
            synthetic_config(
                load_settings(
                    synthetic_size=1024, synthetic_lookalike_px=256, synthetic_lookalike_at=places
                )
            )
    nan = replace(cfg, lookalike_at=((0.2, 0.2), (float("nan"), 0.5)))
    with pytest.raises(ValueError, match=re.escape("patch 1 at (nan, 0.5) leaves the region")):
        lookalike_corners(nan)
    with pytest.raises(
        RegionError, match="synthetic_lookalikes 5 but synthetic_lookalike_at places 2"
    ):
        synthetic_config(
            load_settings(
                synthetic_size=1024,
                synthetic_lookalikes=5,
                synthetic_lookalike_at="0.2,0.2 0.8,0.8",
            )
        )


def test_a_sample_s_modes_travel_in_the_header_and_a_one_valued_one_stays_as_it_was() -> None:
    import json

    from protocols import BatchHeader, SampleInfo, decode_batch, encode_batch

    samples = (
        SampleInfo(scene_id="s", seed=1, modes=((1.0, 2.0), (3.0, 4.0))),
        SampleInfo(scene_id="s", seed=2),
    )
    header = BatchHeader(
        region="r", replica="t", sequence=0, batch_size=2, camera=CAM,
        image_shape=(2, 64, 64, 3), samples=samples,
    )  # fmt: skip
    images = np.zeros((2, 64, 64, 3), np.uint8)
    poses = np.array([[0.0, 0.0, 500.0, 0.0]] * 2)
    parts = encode_batch(header, images, poses)
    doc = json.loads(parts[0])
    assert doc["samples"][0]["modes"] == [[1.0, 2.0], [3.0, 4.0]]
    assert set(doc["samples"][1]) == {"scene_id", "seed"}
    assert decode_batch([bytes(p) for p in parts]).header.samples == samples


def test_hinted_eval_s_table_of_the_many_valued_samples() -> None:
    from protocols import to_targets
    from trainer.infer.evaluate import EvalResult, errors, trivial_baseline
    from trainer.infer.modes import mode_table

    poses = np.array([[0.0, 0.0, 500.0, 0.0], [5000.0, 0.0, 500.0, 0.0], [90.0, 0.0, 500.0, 0.0]])
    modes = [((0.0, 0.0), (1000.0, 0.0)), (), ((90.0, 0.0), (1090.0, 0.0))]
    pick = to_targets(np.array([[1000.0, 0.0, 500.0, 0.0], [5000.0, 0.0, 500.0, 0.0],
                                [100.0, 0.0, 500.0, 0.0]]))  # fmt: skip
    top = [[(pick[0], 0.5), (to_targets(poses[:1])[0], 0.5)], [(pick[1], 1.0)], [(pick[2], 1.0)]]
    e = errors(pick, poses)
    hinted = EvalResult("hinted", {}, [], 1.0, 0.0, pick, poses, e, np.ones(3, np.int64), top=top)
    mean = trivial_baseline(to_targets(poses).mean(axis=0), poses)
    text = mode_table([mean, hinted], modes, radius=50.0)
    lines = text.splitlines()
    assert lines[0].startswith(
        "many-valued truth: 2 of 3 samples lie in a look-alike patch (2 modes)"
    )
    row = lines[-1].split()
    # on the two ambiguous samples: 1,000 and 10 m from the truth, 0 and 10 m from a mode,
    # 500 and 490 m from the centroid; both modes of the first and one of the second recalled
    assert row[0] == "hinted" and row[1:3] == ["505", "m"] and row[3:5] == ["5", "m"]
    assert row[5:7] == ["495", "m"] and row[7] == "0.75" and row[8:10] == ["5", "m"]
    assert lines[2].startswith("mean pose (trivial)") and lines[2].split()[-2:] == ["-", "-"]


@pytest.mark.slow
def test_an_experiment_on_a_many_valued_region_tables_its_modes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import yaml

    from orchestration.experiment.cli import main
    from trainer.infer.predictions import read_predictions

    monkeypatch.setenv("HINTED_CACHE_DIR", str(tmp_path / "cache"))
    config = {
        "name": "lookalikes",
        # a 5 km region with three 2 km copies of one patch; 0.7-0.95 km footprints
        "generator": {
            "synthetic_size": 512,
            "synthetic_lookalike_px": 200,
            "altitude": [300, 400],
            "width": 32,
            "height": 32,
            "batch_size": 16,
        },
        "generators": 1,
        "backbone": "small",
        "steps": 12,
        "seeds": [0],
        "eval_count": 64,
        "eval_every": 0,
        "max_iter": 3,
        "whitening_poses": 1000,
        "timeout": 300,
        "informed_more": [1000.0],
        "multi_hints": 4,
        "multi_choose": ["consensus"],
        "models": [
            {"label": "PoseNet2", "kind": "posenet2"},
            {"label": "Hinted Residual", "kind": "hinted_residual"},
        ],
    }
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(config))
    out = tmp_path / "out"
    assert main(["run", str(tmp_path / "c.yaml"), "--out", str(out)]) == 0
    rows = read_predictions(out / "predictions.csv")
    many = [r for r in rows if r["modes"] not in ("", "1")]
    assert many and all(r["modes"] == "3" for r in many)
    assert all(float(r["nearest_mode_m"]) <= float(r["lateral_m"]) + 1e-6 for r in many)
    chosen = [r for r in many if r["model"] == "Hinted Residual, 4 hints, consensus"]
    assert chosen and all(r["mode_recall"] != "" for r in chosen)
    table = (out / "table.md").read_text()
    # uninformed, informed, training scenes, and the informed start with a 1 km fix
    assert table.count("Many-valued truth: the ") == 4
    assert "### Test scenes, informed first hint (a position fix 1,000 m off)" in table
    fixes = {r["start"] for r in rows if r["model"] == "the position fix itself (no network)"}
    assert fixes == {"informed", "informed-1000m"}
    n = len({r["index"] for r in many if r["start"] == "uninformed"})
    assert f"Many-valued truth: the {n} samples" in table
    (line, *_) = [  # the many-valued table's row: its recall and best hypothesis given
        x
        for x in table.splitlines()
        if x.startswith("| Hinted Residual, 4 hints") and x.count("|") == 10
    ]
    assert not line.endswith("|  |  |")  # and its recall from all 4 answers
    assert main(["table", str(out), "--check"]) == 0
    assert (out / "modes.jpg").stat().st_size > 10_000  # the figure of one ambiguous sample


def test_the_figure_shows_the_ambiguous_sample_with_the_most_hypotheses() -> None:
    from orchestration.experiment.plots import pick_ambiguous

    def row(i: int, top: str = "", start: str = "uninformed") -> dict[str, object]:
        return {"start": start, "index": i, "top": top}

    two = "1 2 300 0 0.5; 9 9 300 0 0.5"
    modes = [[[0.0, 0.0]], [[0.0, 0.0], [5.0, 5.0]], [[1.0, 1.0], [6.0, 6.0]]]
    assert pick_ambiguous([row(0, two), row(1), row(2)], modes) == 1  # one-valued 0 skipped
    assert pick_ambiguous([row(1, "1 2 300 0 1"), row(2, two)], modes) == 2
    assert pick_ambiguous([row(2, two, start="informed")], modes) is None
    assert pick_ambiguous([row(0, two)], modes) is None


def _repeat_tiles(root: Path, fake_dn: np.ndarray, extra: str) -> Path:
    from tests.conftest import write_tif

    area = root / "area"
    area.mkdir(parents=True)
    for i in range(4):  # four dates, each its own content
        write_tif(area / f"s{i}.tif", (fake_dn.astype(np.int64) + 700 * i).clip(1, 60000).astype(np.uint16),
                  descriptions=("B04", "B03", "B02"))  # fmt: skip
    splits = ("train", "train", "test", "test")
    (area / "region.yaml").write_text(
        extra
        + "scenes:\n"
        + "".join(f"  - {{path: s{i}.tif, id: s{i}, split: {sp}}}\n" for i, sp in enumerate(splits))
    )
    return root


def test_a_real_area_repeated_on_a_larger_grid_is_exact_copies_with_their_modes(
    tmp_path: Path, fake_dn: np.ndarray
) -> None:
    from generator.scenes.tiles import region_from_tiles

    tiles = _repeat_tiles(tmp_path / "tiles", fake_dn, "repeat: [2, 3]\n")
    base = region_from_tiles(
        _repeat_tiles(tmp_path / "plain", fake_dn, ""), "area", cache=SceneCache(tmp_path / "c0")
    )
    region = region_from_tiles(tiles, "area", cache=SceneCache(tmp_path / "c"))
    assert (region.grid.width, region.grid.height) == (300, 200)
    assert (
        region.grid.bounds[0] == base.grid.bounds[0]
        and region.grid.bounds[3] == base.grid.bounds[3]
    )
    for scene, original in zip(region.scenes, base.scenes, strict=True):
        img, src = np.asarray(scene.levels[0]), np.asarray(original.levels[0])
        for i in range(2):
            for j in range(3):
                assert np.array_equal(img[i * 100 : (i + 1) * 100, j * 100 : (j + 1) * 100], src)
        (group,) = scene.descriptor.lookalikes
        assert (group.width, group.height, len(group.centres)) == (1000.0, 1000.0, 6)
        assert group.how == "the area repeated 2 x 3, exact copies"
    left, _, _, top = base.grid.bounds
    pose = Pose(x=left + 500.0, y=top - 500.0, altitude=300.0, yaw=0.2)  # the first copy's centre
    modes = modes_of(pose, Camera(width=32, height=32, hfov_deg=60.0), [group])
    assert len(modes) == 6 and (left + 2500.0, top - 1500.0) in modes


def test_copies_by_date_show_one_date_of_the_same_split_each_in_every_scene_of_it(
    tmp_path: Path, fake_dn: np.ndarray
) -> None:
    # each copy fixed to one date of its split: a date's crop of a place lies in one copy
    # only, whichever scene of the split it was drawn from (turned a scene, every copy would
    # show every date somewhere in the split: exact copies again for the network)
    from generator.scenes.tiles import region_from_tiles

    tiles = _repeat_tiles(tmp_path / "tiles", fake_dn, "repeat: [1, 3]\nrepeat_dates: true\n")
    plain = _repeat_tiles(tmp_path / "plain", fake_dn, "")
    base = {
        s.id: np.asarray(s.levels[0])
        for s in region_from_tiles(plain, "area", cache=SceneCache(tmp_path / "c0")).scenes
    }
    region = region_from_tiles(tiles, "area", cache=SceneCache(tmp_path / "c"))
    dates = {"train": ("s0", "s1", "s0"), "test": ("s2", "s3", "s2")}  # never across splits
    for scene in region.scenes:
        img = np.asarray(scene.levels[0])
        for c, shown in enumerate(dates[scene.descriptor.split.value]):
            assert np.array_equal(img[:, c * 100 : (c + 1) * 100], base[shown]), (scene.id, c)
        assert "each copy one date of the same split" in scene.descriptor.lookalikes[0].how
    assert [s.id for s in region.scenes] == ["s0", "s1", "s2", "s3"]  # each keeps its own id


@pytest.mark.parametrize(
    ("repeat", "message"),
    [("[1, 1]", "makes no copy"), ("[9, 1]", "less than or equal to 8"), ("[2]", "repeat")],
)
def test_a_bad_repeat_is_refused_naming_the_manifest(
    tmp_path: Path, fake_dn: np.ndarray, repeat: str, message: str
) -> None:
    from generator.errors import ConfigError
    from generator.scenes.tiles import region_from_tiles

    tiles = _repeat_tiles(tmp_path / "tiles", fake_dn, f"repeat: {repeat}\n")
    with pytest.raises(ConfigError, match=r"region\.yaml: not a valid region manifest") as e:
        region_from_tiles(tiles, "area", cache=SceneCache(tmp_path / "c"))
    assert message in str(e.value)


def test_the_repeat_setting_repeats_a_region_without_a_manifest_of_its_own(
    tmp_path: Path, fake_dn: np.ndarray, monkeypatch: pytest.MonkeyPatch
) -> None:
    # HINTED_REPEAT / HINTED_REPEAT_DATES (a real area from a read-only folder, repeated) give
    # the region its manifest's repeat would; a bad value, a repeat of the synthetic region
    # or repeat_dates alone are refused naming the setting
    from generator.errors import ConfigError, GeneratorError, RegionError
    from generator.loader import open_region
    from generator.scenes.tiles import region_from_tiles
    from generator.settings import load_settings

    by_manifest = region_from_tiles(
        _repeat_tiles(tmp_path / "m", fake_dn, "repeat: [1, 2]\nrepeat_dates: true\n"),
        "area",
        cache=SceneCache(tmp_path / "c0"),
    )
    plain = _repeat_tiles(tmp_path / "plain", fake_dn, "")
    monkeypatch.setenv("HINTED_REPEAT", "1,2")
    monkeypatch.setenv("HINTED_REPEAT_DATES", "true")
    settings = load_settings(tiles=plain, region="area", cache_dir=tmp_path / "c1")
    assert (settings.repeat, settings.repeat_dates) == ((1, 2), True)
    region_from = open_region(settings)
    assert region_from.grid == by_manifest.grid
    for a, b in zip(region_from.scenes, by_manifest.scenes, strict=True):
        assert np.array_equal(np.asarray(a.levels[0]), np.asarray(b.levels[0]))
        assert a.descriptor.lookalikes == b.descriptor.lookalikes
    monkeypatch.setenv("HINTED_REPEAT_DATES", "false")  # the setting stands for the manifest's
    exact = open_region(
        load_settings(tiles=tmp_path / "m", region="area", cache_dir=tmp_path / "c2")
    )
    assert "exact copies" in exact.scenes[0].descriptor.lookalikes[0].how
    monkeypatch.delenv("HINTED_REPEAT_DATES")
    monkeypatch.setenv("HINTED_REPEAT", "9,1")
    with pytest.raises(RegionError, match=r"'area': repeat \[9, 1\]: give rows and columns"):
        open_region(load_settings(tiles=plain, region="area", cache_dir=tmp_path / "c3"))
    monkeypatch.setenv("HINTED_REPEAT", "2,2")
    with pytest.raises(RegionError, match="repeat a tiles region"):
        open_region(load_settings(cache_dir=tmp_path / "c4", synthetic_size=256))
    monkeypatch.delenv("HINTED_REPEAT")
    monkeypatch.setenv("HINTED_REPEAT_DATES", "1")
    with pytest.raises(ConfigError, match="repeat_dates without repeat"):
        open_region(load_settings(tiles=plain, region="area", cache_dir=tmp_path / "c5"))
    # two dates, one in each split: repeat_dates would make exact copies, and says so
    two = tmp_path / "two" / "area"
    two.mkdir(parents=True)
    for f in sorted((plain / "area").glob("s[02].tif")):
        (two / f.name).write_bytes(f.read_bytes())
    (two / "region.yaml").write_text(
        "scenes:\n  - {path: s0.tif, id: s0, split: train}\n  - {path: s2.tif, id: s2, split: test}\n"
    )
    monkeypatch.setenv("HINTED_REPEAT", "2,2")
    with pytest.raises(RegionError, match=r"its (train|test) split has one date \(s[02]\)"):
        open_region(load_settings(tiles=two.parent, region="area", cache_dir=tmp_path / "c6"))
    monkeypatch.setenv("HINTED_REPEAT", "two")
    with pytest.raises((GeneratorError, ValueError), match="repeat"):
        load_settings(tiles=plain, region="area")


def test_repeat_and_repeat_dates_as_flags_and_as_an_experiment_passes_them() -> None:
    # a setting that may stay unset (repeat_dates: None, the manifest's) has --X and --no-X,
    # so an experiment's `repeat_dates: false` reaches its generators as a flag they take
    import argparse

    from generator.settings import GeneratorSettings, load_settings
    from orchestration.processes import generator_flags
    from protocols.settings import add_setting_flags, flags_of

    p = argparse.ArgumentParser()
    add_setting_flags(p, GeneratorSettings, only=("repeat", "repeat_dates"))
    for argv, want in (
        ([], (None, None)),
        (["--repeat", "2", "2", "--no-repeat-dates"], ((2, 2), False)),
        (["--repeat", "2", "3", "--repeat-dates"], ((2, 3), True)),
    ):
        s = load_settings(**flags_of(p.parse_args(argv), GeneratorSettings))
        assert (s.repeat, s.repeat_dates) == want, argv
    flags = generator_flags({"repeat": [2, 2], "repeat_dates": False})
    s = load_settings(**flags_of(p.parse_args(flags), GeneratorSettings))
    assert (s.repeat, s.repeat_dates) == ((2, 2), False), flags
