"""Posed image folders (trainer/data/posed.py): the three layouts parsed exactly, every bad input a
one-line error naming its file and line, epochs that resume exactly mid-epoch, and a short
training on aerial frames rendered from the fake tile that beats the mean pose."""

from __future__ import annotations

import csv
import json
import math
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from protocols import Split
from trainer.data.posed import (
    DatasetError,
    PosedSource,
    Preprocess,
    canonical_quaternion,
    load_eval_set,
    matrix_to_quaternion,
    quaternion_angle_deg,
    read_dataset,
)


def rotation(q: np.ndarray) -> np.ndarray:
    """The 3 x 3 matrix of a unit quaternion (w, x, y, z), written out here independently."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def image(path: Path, value: int = 100, size: tuple[int, int] = (40, 30)) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.full((size[1], size[0], 3), value, np.uint8)
    img[: size[1] // 2, :, 0] = 255 - value  # BGR: blue on the top half
    assert cv2.imwrite(str(path), img)


# -- poses ------------------------------------------------------------------------------------

H = math.sqrt(0.5)


@pytest.mark.parametrize(
    ("matrix", "quaternion"),
    [
        (np.eye(3), (1, 0, 0, 0)),
        (np.diag([1.0, -1.0, -1.0]), (0, 1, 0, 0)),  # 180 degrees about x: w = 0
        (np.diag([-1.0, 1.0, -1.0]), (0, 0, 1, 0)),  # 180 degrees about y
        (np.diag([-1.0, -1.0, 1.0]), (0, 0, 0, 1)),  # 180 degrees about z
        (np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]]), (0, H, H, 0)),  # 180 about (1, 1, 0)
        (np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]), (H, 0, 0, H)),  # 90 about z
        (np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1.0]]), (H, 0, 0, -H)),  # -90 about z
        (np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]]), (H, H, 0, 0)),  # 90 about x
    ],
)
def test_rotations_give_the_hand_computed_quaternions(
    matrix: np.ndarray, quaternion: tuple[float, ...]
) -> None:
    assert matrix_to_quaternion(matrix) == pytest.approx(quaternion, abs=1e-12)


def test_the_sign_rule_makes_the_first_non_zero_component_positive() -> None:
    assert canonical_quaternion([-0.5, 0.5, 0.5, 0.5]) == pytest.approx([0.5, -0.5, -0.5, -0.5])
    assert canonical_quaternion([0, -2.0, 0, 0]) == pytest.approx([0, 1, 0, 0])
    assert canonical_quaternion([0, 0, -3.0, 4.0]) == pytest.approx([0, 0, 0.6, -0.8])
    assert canonical_quaternion([1e-12, -1.0, 0, 0]) == pytest.approx([0, 1, 0, 0])  # noise is 0
    for bad in ([0, 0, 0, 0], [1, math.nan, 0, 0], [1, 0, 0]):
        with pytest.raises(ValueError):
            canonical_quaternion(bad)


def test_matrices_and_quaternions_round_trip_and_the_angle_is_the_rotations() -> None:
    rng = np.random.default_rng(3)
    for q in rng.normal(size=(200, 4)):
        q = canonical_quaternion(q)
        assert matrix_to_quaternion(rotation(q)) == pytest.approx(q, abs=1e-9)
        assert quaternion_angle_deg(q, -q) == pytest.approx(0.0, abs=1e-5)
    turn = canonical_quaternion([math.cos(math.radians(15)), 0, math.sin(math.radians(15)), 0])
    assert quaternion_angle_deg([1, 0, 0, 0], turn) == pytest.approx(30.0)
    with pytest.raises(ValueError, match="no rotation"):
        matrix_to_quaternion(np.diag([1.0, 1.0, -1.0]))  # a reflection
    with pytest.raises(ValueError, match="no rotation"):
        matrix_to_quaternion(2 * np.eye(3))


# -- layouts ----------------------------------------------------------------------------------


def cambridge(root: Path, lines: list[str] | None = None) -> Path:
    image(root / "seq1" / "frame00001.png")
    image(root / "seq1" / "frame00002.png", 150)
    lines = lines or [
        "seq1/frame00001.png 1.5 -2.25 3.0 0.5 0.5 0.5 0.5",
        "seq1/frame00002.png 10 20 30 -2 0 0 0",  # w < 0 and not unit: normalised, flipped
    ]
    header = ["Visual Landmark Dataset V1", "ImageFile, Camera Position [X Y Z], Camera "
              "Orientation [W P Q R]", ""]  # fmt: skip
    (root / "dataset_train.txt").write_text("\n".join(header + lines) + "\n")
    (root / "dataset_test.txt").write_text("\n".join(header + lines[:1]) + "\n")
    return root


def test_cambridge_lines_parse_to_exact_poses(tmp_path: Path) -> None:
    root = cambridge(tmp_path / "KingsCollege")
    train = read_dataset(f"cambridge:{root}", Split.train)
    assert train.kind == "6dof" and len(train) == 2 and train.scene == "KingsCollege"
    assert train.poses.tolist() == [[1.5, -2.25, 3.0, 0.5, 0.5, 0.5, 0.5], [10, 20, 30, 1, 0, 0, 0]]
    assert train.paths[1] == (root / "seq1" / "frame00002.png").resolve()
    assert len(read_dataset(f"cambridge:{root}", Split.test)) == 1


def sevenscenes(root: Path, matrix: np.ndarray | None = None) -> Path:
    m = np.eye(4)
    m[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]) if matrix is None else matrix
    m[:3, 3] = [0.25, -1.5, 2.0]
    for seq, frames in ((1, 2), (2, 1)):
        for f in range(frames):
            base = root / f"seq-{seq:02d}" / f"frame-{f:06d}"
            image(base.with_name(base.name + ".color.png"), 60 + 40 * f, (64, 48))
            rows = m if f == 0 else np.diag([1.0, -1.0, -1.0, 1.0])  # the second: 180 about x
            text = "\n".join("\t".join(f"{v:.7e}" for v in r) + "\t" for r in rows)
            base.with_name(base.name + ".pose.txt").write_text(text + "\n")
    (root / "TrainSplit.txt").write_text("sequence1\n")
    (root / "TestSplit.txt").write_text("sequence2\n\n")
    return root


def test_sevenscenes_matrices_become_positions_and_quaternions(tmp_path: Path) -> None:
    root = sevenscenes(tmp_path / "chess")
    train = read_dataset(f"sevenscenes:{root}", Split.train)
    assert train.kind == "6dof" and len(train) == 2
    assert train.poses[0] == pytest.approx([0.25, -1.5, 2.0, H, 0, 0, H], abs=1e-7)
    assert train.poses[1] == pytest.approx([0, 0, 0, 0, 1, 0, 0], abs=1e-12)
    assert [p.name for p in train.paths] == ["frame-000000.color.png", "frame-000001.color.png"]
    test = read_dataset(f"sevenscenes:{root}", Split.test)
    assert len(test) == 1 and test.paths[0].parent.name == "seq-02"


def test_a_folder_csv_gives_aerial_poses_in_radians_or_6dof_poses(tmp_path: Path) -> None:
    root = tmp_path / "survey"
    image(root / "img" / "a.jpg")
    image(root / "img" / "b.png")
    (root / "train.csv").write_text(
        "path,x,y,altitude,yaw_deg\nimg/a.jpg,500000.5,4800000,350,90\nimg/b.png,1,2,3,-190\n"
    )
    (root / "test.csv").write_text("path,x,y,altitude,yaw\nimg/b.png,1,2,3,0.5\n")
    (root / "crs.txt").write_text("EPSG:32632\n")
    train = read_dataset(f"folder:{root}", Split.train)
    assert train.kind == "aerial" and train.crs == "EPSG:32632"
    assert train.poses[0] == pytest.approx([500000.5, 4800000, 350, math.pi / 2])
    assert train.poses[1, 3] == pytest.approx(math.radians(170))  # wrapped to [-pi, pi]
    assert read_dataset(f"folder:{root}", Split.test).poses.tolist() == [[1, 2, 3, 0.5]]
    six = tmp_path / "six.csv"
    six.write_text("path,x,y,z,qw,qx,qy,qz\nsurvey/img/a.jpg,1,2,3,0,0,-1,0\n")
    one = read_dataset(f"folder:{six}", Split.test)
    assert one.kind == "6dof" and one.poses.tolist() == [[1, 2, 3, 0, 0, 1, 0]] and one.crs is None


def _bad_cases() -> dict[str, tuple[str, str]]:
    """name: (what to write, the message's distinctive part)."""
    return {
        "fields": ("seq1/frame00001.png 1 2 3 1 0 0", "line 4: 7 fields"),
        "number": ("seq1/frame00001.png 1 two 3 1 0 0 0", "line 4: Y is 'two', not a number"),
        "nan": ("seq1/frame00001.png 1 2 nan 1 0 0 0", "line 4: Z is nan; poses must be finite"),
        "inf": ("seq1/frame00001.png 1 2 3 inf 0 0 0", "line 4: W is inf"),
        "zero-q": ("seq1/frame00001.png 1 2 3 0 0 0 0", "line 4: the quaternion has norm zero"),
        "missing": ("seq1/frame09999.png 1 2 3 1 0 0 0", "line 4: the image seq1/frame09999.png"),
    }


@pytest.mark.parametrize("case", sorted(_bad_cases()))
def test_every_bad_cambridge_line_is_one_line_naming_file_and_line(
    tmp_path: Path, case: str
) -> None:
    line, message = _bad_cases()[case]
    root = cambridge(tmp_path / "Shop", ["seq1/frame00002.png 0 0 0 1 0 0 0", line])
    with pytest.raises(DatasetError) as e:
        read_dataset(f"cambridge:{root}", Split.train)
    text = str(e.value).replace(", line 5", ", line 4")  # the good line first
    assert message in text and "dataset_train.txt" in text and "\n" not in text, text


def test_bad_sevenscenes_and_folder_inputs_are_one_line_errors(tmp_path: Path) -> None:
    cases: list[tuple[str, str]] = []
    bad = sevenscenes(tmp_path / "a", np.diag([1.0, 1.0, -1.0]))  # a reflection
    cases.append((f"sevenscenes:{bad}", "frame-000000.pose.txt: the 3 x 3 block is no rotation"))
    short = sevenscenes(tmp_path / "b")
    (short / "seq-01" / "frame-000001.pose.txt").write_text("1 0 0 0\n0 1 0 0\n")
    cases.append((f"sevenscenes:{short}", "frame-000001.pose.txt: a pose file holds 4 rows"))
    gone = sevenscenes(tmp_path / "c")
    (gone / "seq-01" / "frame-000001.pose.txt").unlink()
    cases.append((f"sevenscenes:{gone}", "the pose of frame-000001 is missing"))
    named = sevenscenes(tmp_path / "d")
    (named / "TrainSplit.txt").write_text("sequence1\nseq 2\n")
    cases.append((f"sevenscenes:{named}", "TrainSplit.txt, line 2: 'seq 2' is not 'sequenceN'"))
    seven = sevenscenes(tmp_path / "d2")
    (seven / "TrainSplit.txt").write_text("sequence7\n")
    cases.append((f"sevenscenes:{seven}", "line 1: names seq-07, which is missing"))
    nan = sevenscenes(tmp_path / "e")
    (nan / "seq-01" / "frame-000000.pose.txt").write_text("1 0 0 nan\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    cases.append((f"sevenscenes:{nan}", "frame-000000.pose.txt, line 1: column 4 is nan"))
    folder = tmp_path / "f"
    image(folder / "a.png")
    for csv_text, message in (
        ("path,x,y,alt,yaw\na.png,1,2,3,0\n", "line 1: the columns are path,x,y,alt,yaw; use"),
        ("path,x,y,altitude,yaw\na.png,1,2,0,0\n", "line 2: altitude 0; it must be above ground"),
        ("path,x,y,altitude,yaw\na.png,1,2,3\n", "line 2: 4 fields, the header names 5"),
        ("path,x,y,altitude,yaw\n\na.png,1,2,3,nan\n", "line 3: yaw is nan"),
        ("path,x,y,z,qw,qx,qy,qz\na.png,1,2,3,0,0,0,0\n", "line 2: the quaternion has norm zero"),
        ("", "empty; the first line names the columns"),
    ):
        (folder / "train.csv").write_text(csv_text)
        cases.append((f"folder:{folder}", message))
        with pytest.raises(DatasetError) as e:
            read_dataset(f"folder:{folder}", Split.train)
        assert message in str(e.value) and "train.csv" in str(e.value), str(e.value)
    (folder / "train.csv").write_bytes(b"path,x\n\xff\xfe\n")
    for spec, message in [
        *cases[:6],
        (f"folder:{folder}", "train.csv: not a readable CSV"),
        (f"folder:{tmp_path / 'nowhere'}", "does not exist"),
        (f"cambridge:{folder}", "dataset_train.txt is missing; a cambridge set holds"),
        (f"tum:{folder}", "give KIND:PATH with KIND one of cambridge, sevenscenes, folder"),
        (str(folder), "give KIND:PATH"),
    ]:
        with pytest.raises(DatasetError) as e:
            read_dataset(spec, Split.train)
        assert message in str(e.value) and "\n" not in str(e.value), (spec, str(e.value))


# -- the source -------------------------------------------------------------------------------


def numbered(root: Path, n: int) -> Path:
    """``n`` images whose pixels carry their index (value i, 64 x 48), poses x = i."""
    lines = ["path,x,y,z,qw,qx,qy,qz"]
    for i in range(n):
        img = np.full((48, 64, 3), i, np.uint8)
        cv2.imwrite(str(root / f"{i:03d}.png"), img)
        lines.append(f"{i:03d}.png,{i},0,0,1,0,0,0")
    (root / "train.csv").write_text("\n".join(lines) + "\n")
    return root


def test_preprocessing_resizes_the_shorter_side_and_crops_random_or_centred(tmp_path: Path) -> None:
    root = tmp_path / "s"
    image(root / "a.png", 100, (80, 40))  # 2:1, blue top half
    (root / "train.csv").write_text("path,x,y,z,qw,qx,qy,qz\na.png,0,0,0,1,0,0,0\n")
    data = read_dataset(f"folder:{root}", Split.train)
    images, _ = load_eval_set(data, Preprocess(resize=20, crop=16), workers=0)
    assert images.shape == (1, 16, 16, 3) and images.dtype == torch.uint8
    img = images[0].numpy()
    assert img[0, 0].tolist() == [100, 100, 155] and img[-1, 0].tolist() == [100, 100, 100]  # RGB
    src = PosedSource(data, 1, Preprocess(resize=20, crop=16, random_crop=True), workers=0)
    tops = {tuple(src.next().images[0, :, 0, 2].tolist()) for _ in range(12)}
    assert len(tops) > 1  # the crop moves (the 40 x 20 resize leaves 4 rows and 24 columns)
    with pytest.raises(DatasetError, match="the crop must be 8 px or more and no larger"):
        Preprocess(resize=16, crop=20)


@pytest.mark.parametrize("workers", [0, 2])
def test_epochs_are_seeded_permutations_and_resume_exactly_mid_epoch(
    tmp_path: Path, workers: int
) -> None:
    data = read_dataset(f"folder:{numbered(tmp_path, 20)}", Split.train)
    pre = Preprocess(resize=48, crop=32, random_crop=True)

    def source() -> PosedSource:
        return PosedSource(data, batch_size=6, pre=pre, seed=5, workers=workers)

    straight = source()
    batches = [straight.next() for _ in range(8)]  # 3 batches an epoch: into the third epoch
    for b in batches:  # each image is the pose it was listed with
        assert b.images[:, 0, 0, 0].tolist() == b.poses[:, 0].int().tolist()
    for epoch in range(2):
        seen = [int(x) for b in batches[3 * epoch : 3 * epoch + 3] for x in b.poses[:, 0]]
        assert len(set(seen)) == 18  # 20 images, 3 full batches: 2 dropped, none twice
    assert batches[0].poses.tolist() != batches[3].poses.tolist()  # a new order each epoch
    first = source()
    for _ in range(4):
        first.next()
    state = first.state_dict()
    assert state == {"epoch": 1, "batch": 1}
    first.close()
    resumed = source()
    resumed.load_state_dict(state)
    for want in batches[4:]:
        got = resumed.next()
        assert torch.equal(got.images, want.images) and torch.equal(got.poses, want.poses)
    other = PosedSource(data, batch_size=6, pre=pre, seed=6, workers=0)
    assert other.next().poses.tolist() != batches[0].poses.tolist()
    for s in (straight, resumed, other):
        s.close()


def test_a_corrupt_image_is_a_one_line_error_naming_it(tmp_path: Path) -> None:
    root = numbered(tmp_path, 8)
    (root / "003.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    data = read_dataset(f"folder:{root}", Split.train)
    with pytest.raises(DatasetError) as e:
        src = PosedSource(data, batch_size=8, pre=Preprocess(48, 32), workers=1)
        src.next()
    assert "003.png: not an image that decodes" in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(DatasetError, match="8 images, fewer than one batch of 9"):
        PosedSource(data, batch_size=9)


# -- training on aerial frames ----------------------------------------------------------------


@pytest.fixture
def aerial_frames(fake_tile: Path, tmp_path: Path) -> Path:
    """A folder of frames rendered from the fake tile (its colours are gradients: position can
    be read off a frame) with train.csv (320 frames) and test.csv (64)."""
    from generator.render.context import RenderContext
    from generator.scenes.cache import SceneCache
    from generator.scenes.regions import build_region
    from generator.scenes.sources import SceneSource
    from generator.serve.batches import BatchMaker, batch_seeds
    from protocols import Camera

    region = build_region(
        "fake", [SceneSource(fake_tile, scene_id="fake")], cache=SceneCache(tmp_path / "c")
    )
    context = RenderContext(Camera(width=32, height=32), (120.0, 200.0))
    maker = BatchMaker(region, context, split=None)
    root = tmp_path / "frames"
    root.mkdir()
    for split, n, seed in (("train", 320, 0), ("test", 64, 1)):
        buf = np.empty((n, 32, 32, 3), np.uint8)
        _, poses = maker.batch(batch_seeds(seed, "frames", 0, n), buf, replica="r", sequence=0)
        lines = ["path,x,y,altitude,yaw"]
        for i, (img, p) in enumerate(zip(buf, poses, strict=True)):
            cv2.imwrite(str(root / f"{split}-{i:03d}.png"), img[..., ::-1])
            lines.append(f"{split}-{i:03d}.png," + ",".join(repr(float(v)) for v in p))
        (root / f"{split}.csv").write_text("\n".join(lines) + "\n")
    return root


def test_a_short_training_on_an_aerial_folder_beats_the_mean_pose(
    aerial_frames: Path, tmp_path: Path
) -> None:
    """Trained on through PosedSource, evaluated on the held-out frames."""
    from trainer.config import ModelConfig
    from trainer.infer.evaluate import mean_target, trivial_baseline
    from trainer.train import TrainConfig, Trainer

    train = read_dataset(f"folder:{aerial_frames}", Split.train)
    test = read_dataset(f"folder:{aerial_frames}", Split.test)
    pre = Preprocess(resize=32, crop=32)
    source = PosedSource(train, batch_size=16, pre=pre, seed=0, workers=1)
    cfg = TrainConfig(
        model=ModelConfig(kind="posenet2", backbone="small", hidden=(64,)), steps=300, lr=1e-3,
        whitening_poses=2000, eval_every=0, log_every=50, checkpoint_every=1000,
        precision="float32",
    )  # fmt: skip
    trainer = Trainer(cfg, source, tmp_path / "run", eval_set=load_eval_set(test, pre, 0))
    trainer.train()
    source.close()
    result = trainer.run_eval()
    assert result is not None
    base = trivial_baseline(mean_target(train.poses), test.poses)
    # measured here: 21 m and 6 degrees against the mean pose's 180 m and 95 degrees
    for key in ("lateral_m", "heading_deg"):
        assert result.median[key] < 0.5 * base.median[key], (result.median, base.median)
    assert source.state_dict() == {"epoch": 14, "batch": 20}  # 20 batches an epoch


def test_a_run_on_posed_images_resumed_mid_epoch_ends_as_a_straight_one(
    aerial_frames: Path, tmp_path: Path
) -> None:
    """Stopped at step 25 of a 20-batch epoch (5 into the second), resumed from the
    checkpoint: the same batches follow, so the weights end identical to an unbroken run's
    (random crops and hints included: a 6-DoF set would crop at random; this aerial one is
    trained with hints)."""
    from trainer.config import ModelConfig
    from trainer.train import TrainConfig, Trainer

    train = read_dataset(f"folder:{aerial_frames}", Split.train)

    def cfg(steps: int) -> TrainConfig:
        return TrainConfig(
            model=ModelConfig(kind="hinted_residual", backbone="small", hidden=(32,)),
            steps=steps, lr=1e-3, eval_every=0, log_every=10, checkpoint_every=25,
            precision="float32",
        )  # fmt: skip

    def source() -> PosedSource:
        return PosedSource(train, batch_size=16, pre=Preprocess(32, 32), seed=3, workers=1)

    straight = Trainer(cfg(40), source(), tmp_path / "a")
    straight.train()
    first = Trainer(cfg(25), source(), tmp_path / "b")
    first.train()  # "killed" after step 25: only the checkpoint survives
    assert first.source.state_dict() == {"epoch": 1, "batch": 5}
    resumed = Trainer(cfg(40), source(), tmp_path / "b")
    assert resumed.step == 25 and resumed.source.state_dict() == {"epoch": 1, "batch": 5}
    resumed.train()
    for (k, a), (_, b) in zip(
        straight.model.state_dict().items(), resumed.model.state_dict().items(), strict=True
    ):
        assert torch.equal(a, b), k
    for t in (straight, first, resumed):
        t.source.close()


SMALL = ["--kind", "posenet2", "--backbone", "small", "--lr", "1e-3",
         "--precision", "float32", "--image-size", "32", "--batch-size", "16",
         "--dataset-workers", "1", "--log-every", "50", "--eval-every", "0", "--threads", "1"]  # fmt: skip


def test_hinted_train_and_eval_on_a_folder_and_fine_tuning_from_a_checkpoint(
    aerial_frames: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from orchestration.train_cli import eval_main, train_main
    from trainer.nets.checkpoint import load_checkpoint

    data = f"folder:{aerial_frames}"
    run = tmp_path / "run"
    assert train_main(["--dataset", data, "--out", str(run), "--steps", "200", *SMALL]) == 0
    assert "posenet2: " in capsys.readouterr().out  # evaluated on the test split at the end
    first = load_checkpoint(run / "checkpoint.pt")
    assert first["step"] == 200 and first["source"] == {"epoch": 9, "batch": 20}
    assert first["config"]["data"]["dataset"] == data
    out = tmp_path / "eval"
    eval_flags = ["--dataset", data, "--image-size", "32", "--dataset-workers", "0"]
    assert eval_main([str(run / "checkpoint.pt"), *eval_flags, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "mean pose (trivial)" in text and "posenet2 (run, step 200)" in text
    assert (out / "results.json").is_file() and (out / "predictions.csv").is_file()
    # fine-tuning: the first run's weights and whitening, a new step count, on the test frames
    (aerial_frames / "tune").mkdir()
    (aerial_frames / "tune" / "train.csv").write_text(
        (aerial_frames / "test.csv").read_text().replace("\ntest-", "\n../test-")
    )
    tune = tmp_path / "tune"
    argv = ["--dataset", f"folder:{aerial_frames / 'tune'}", "--out", str(tune), "--steps", "20",
            "--init", str(run / "checkpoint.pt"), *SMALL]  # fmt: skip
    assert train_main(argv) == 0
    assert "starting from" in (tune / "train.log").read_text()
    tuned = load_checkpoint(tune / "checkpoint.pt")
    assert tuned["step"] == 20
    for name in ("whitening.mean", "whitening.w"):
        assert torch.equal(tuned["model"][name], first["model"][name])
    other = ["--kind", "hinted_residual", *SMALL[2:]]
    argv = [
        "--dataset",
        data,
        "--out",
        str(tmp_path / "x"),
        "--init",
        str(run / "checkpoint.pt"),
        *other,
    ]
    assert train_main(argv) == 1
    assert "holds a" in capsys.readouterr().err


def plane_scene(root: Path, n_train: int = 320, n_test: int = 64) -> Path:
    """A Cambridge-layout set of one generated scene: a textured plane z = 0 (40 x 40 m, its
    colours gradients and a sinusoid, so where the camera is can be read off a frame) seen
    by a 32 x 32 px pinhole camera 8 to 12 m from it (z from -12 to -8, looking along +z),
    turned up to 60 degrees about its axis and tilted up to 10 degrees. Each image is the
    plane projected through the camera's pose (camera-to-world rotation, its quaternion
    written as W P Q R). The rotations stay within 70 degrees of the identity, so w > 0 and
    the sign rule never flips a quaternion (near w = 0 it would, as for any set whose
    rotations straddle 180 degrees)."""
    n = 400  # texture pixels a side, 0.1 m each
    r, c = np.mgrid[0:n, 0:n].astype(np.float64)
    tex = np.stack([40 + 180 * c / n, 40 + 180 * r / n,
                    128 + 90 * np.sin(2 * np.pi * (r + c) / 80)], axis=2).astype(np.uint8)  # fmt: skip
    k = np.array([[30.0, 0, 16], [0, 30.0, 16], [0, 0, 1]])
    metres = np.diag([0.1, 0.1, 1.0])  # texture pixel to plane metres
    rng = np.random.default_rng(7)
    root.mkdir(parents=True)
    header = [
        "Generated plane",
        "ImageFile, Camera Position [X Y Z], Camera Orientation [W P Q R]",
        "",
    ]
    for split, count in (("train", n_train), ("test", n_test)):
        lines = list(header)
        for i in range(count):
            yaw, tx, ty = np.radians(rng.uniform([-60, -10, -10], [60, 10, 10]))
            cz, sz = np.cos(yaw), np.sin(yaw)
            rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
            rx = np.array([[1, 0, 0], [0, np.cos(tx), -np.sin(tx)], [0, np.sin(tx), np.cos(tx)]])
            ry = np.array([[np.cos(ty), 0, np.sin(ty)], [0, 1, 0], [-np.sin(ty), 0, np.cos(ty)]])
            rot = rz @ rx @ ry  # camera to world
            centre = np.array([*rng.uniform(12, 28, 2), -rng.uniform(8, 12)])
            h = k @ np.column_stack([rot.T[:, 0], rot.T[:, 1], -rot.T @ centre]) @ metres
            img = cv2.warpPerspective(tex, h, (32, 32), flags=cv2.INTER_AREA)
            name = f"{split}/frame{i:04d}.png"
            (root / split).mkdir(exist_ok=True)
            cv2.imwrite(str(root / name), img)
            q = matrix_to_quaternion(rot)
            lines.append(name + " " + " ".join(repr(float(v)) for v in (*centre, *q)))
        (root / f"dataset_{split}.txt").write_text("\n".join(lines) + "\n")
    return root


def test_a_6dof_model_learns_a_generated_scene_and_is_evaluated_in_the_papers_terms(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:

    from orchestration.train_cli import eval_main, train_main
    from trainer.nets.checkpoint import load_checkpoint

    root = plane_scene(tmp_path / "Plane")
    data = f"cambridge:{root}"
    run, hinted = tmp_path / "posenet2", tmp_path / "hinted"
    assert train_main(["--dataset", data, "--out", str(run), "--steps", "300", *SMALL]) == 0
    # a hinted model trains on 7-D hints (0.3 on every whitened axis, the paper's setting);
    # 30 steps: too few for its refinement to converge, enough for the pipeline
    argv = ["--dataset", data, "--out", str(hinted), "--steps", "30", "--kind", "hinted_residual",
            "--hint-sigma", "0.3", "0.3", "0.3", "0.3", "0.3", *SMALL[2:]]  # fmt: skip
    assert train_main(argv) == 0
    for folder in (run, hinted):
        state = load_checkpoint(folder / "checkpoint.pt")
        assert state["config"]["model"]["pose"] == "6dof"
        assert state["model"]["whitening.mean"].shape == (7,)
        last = max((k for k in state["model"] if k.startswith("head.") and k.endswith(".weight")),
                   key=lambda k: int(k.split(".")[1]))  # fmt: skip
        assert state["model"][last].shape[0] == 7  # the head's output: x, y, z, quaternion
    out = tmp_path / "eval"
    argv = [str(run / "checkpoint.pt"), str(hinted / "checkpoint.pt"), "--dataset", data,
            "--image-size", "32", "--dataset-workers", "0", "--max-iter", "5", "--out", str(out)]  # fmt: skip
    assert eval_main(argv) == 0
    text = capsys.readouterr().out
    assert "position" in text and "orientation" in text and "mean pose (trivial)" in text
    doc = json.loads((out / "results.json").read_text())
    base, model = doc[0]["median"], doc[1]["median"]
    assert doc[2]["name"].startswith("hinted_residual")
    # measured here: 2.0 m and 10 degrees against the mean pose's 6.6 m and 29 degrees
    for key in ("position_m", "orientation_deg"):
        assert model[key] < 0.5 * base[key], (model, base)
    assert (out / "error_distributions.png").is_file()
    from trainer.errors import CheckpointError
    from trainer.infer.locate import Locator

    with pytest.raises(CheckpointError, match=r"a 6dof model .* localizes no aerial frame"):
        Locator(run / "checkpoint.pt")
    assert not (out / "predictions.csv").exists()  # the viewer's file holds aerial rows only
    from protocols.predictions import FIELDS_6DOF, NAME_6DOF

    with (out / NAME_6DOF).open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == FIELDS_6DOF and len(rows) == 3 * 64  # the mean pose, two models
    mine = [r for r in rows if r["model"] == doc[1]["name"]]
    assert float(np.median([float(r["position_m"]) for r in mine])) == pytest.approx(
        model["position_m"]
    )
    q = np.array([[float(r[f"pred_q{c}"]) for c in "wxyz"] for r in mine])
    truth = np.array([[float(r[f"q{c}"]) for c in "wxyz"] for r in mine])
    angle = quaternion_angle_deg(q / np.linalg.norm(q, axis=1, keepdims=True), truth)
    assert angle == pytest.approx([float(r["orientation_deg"]) for r in mine], abs=1e-6)


def test_a_bad_dataset_spec_or_a_model_of_the_other_pose_kind_is_refused(
    aerial_frames: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from orchestration.train_cli import train_main

    assert train_main(["--dataset", "nope:/x", "--out", str(tmp_path / "r2")]) == 1
    assert "give KIND:PATH" in capsys.readouterr().err
    run = tmp_path / "run"
    assert train_main(["--dataset", f"folder:{aerial_frames}", "--out", str(run), "--steps", "2",
                       *SMALL]) == 0  # fmt: skip
    capsys.readouterr()
    six = plane_scene(tmp_path / "Plane", 20, 4)  # an aerial checkpoint, resumed on 6-DoF data
    argv = ["--dataset", f"cambridge:{six}", "--out", str(run), "--steps", "4", *SMALL]
    assert train_main(argv) == 1
    err = capsys.readouterr().err
    assert "holds a" in err and "'pose': 'aerial'" in err
    argv = ["--dataset", f"cambridge:{six}", "--out", str(tmp_path / "s"), "--start", "informed"]
    assert train_main([*argv, *SMALL]) == 1
    assert "draws first hints from aerial poses" in capsys.readouterr().err


EXPERIMENT = """\
name: plane
description: a generated plane scene
dataset: {{path: "cambridge:{root}", batch_size: 16, image_size: 32, workers: 1,
           train_eval_count: 48}}
backbone: small
precision: float32
steps: 150
lr: 0.001
seeds: [0]
eval_count: 48
eval_every: 50
max_iter: 5
models:
  - {{label: PoseNet2, kind: posenet2}}
  - {{label: Hinted Residual, kind: hinted_residual, hint_sigma: [0.3, 0.3, 0.3, 0.3, 0.3]}}
reference:
  - {{label: "PoseNet2 (the paper's)", source: "the paper, King's College",
      median: {{position_m: 1.30, orientation_deg: 1.78}}, steps: 100000}}
"""


def test_hinted_experiment_runs_a_6dof_dataset_with_the_papers_numbers_as_reference(
    tmp_path: Path,
) -> None:
    from orchestration.experiment.cli import main
    from orchestration.experiment.tables import summarize
    from protocols.predictions import FIELDS_6DOF, NAME, NAME_6DOF
    from trainer.infer.predictions import read_predictions

    root = plane_scene(tmp_path / "Plane", n_train=200, n_test=48)
    config, out = tmp_path / "plane.yaml", tmp_path / "out"
    config.write_text(EXPERIMENT.format(root=root))
    assert main(["run", str(config), "--out", str(out)]) == 0
    assert not (out / NAME).exists()  # the viewer's file holds aerial rows only
    rows = read_predictions(out / NAME_6DOF)
    assert list(rows[0]) == FIELDS_6DOF
    runs = json.loads((out / "runs.json").read_text())
    summary = summarize(rows, runs)
    # no position fix for a 6-DoF pose: the test split and the training split, uninformed
    assert {v["start"] for v in summary.values()} == {"uninformed", "uninformed-train"}
    base, posenet = summary["uninformed|mean pose (trivial)"], summary["uninformed|PoseNet2"]
    assert posenet["steps"] == 150 and posenet["iterations"] == 1.0
    for key in ("position_m", "orientation_deg"):  # measured: 2.1 m, 9.6° against 6.8 m, 34°
        assert posenet[key] < 0.5 * base[key], (posenet, base)
    assert len([r for r in rows if r["model"] == "PoseNet2"]) == 2 * 48
    table = (out / "table.md").read_text()
    assert "| model | position (m) | orientation (°) |" in table and "lateral" not in table
    assert "### Test split, uninformed" in table and "### Training split" in table
    assert "informed first hint (a noisy position fix)" not in table
    (ref,) = [line for line in table.splitlines() if line.startswith("| PoseNet2 (the paper's)")]
    assert "| 1.300 | 1.78 |" in ref and "100,000" in ref
    assert "the paper's number, not measured here (the paper, King's College)" in ref
    assert table.count("(the paper's)") == 1  # in the test split's table only
    assert main(["table", str(out), "--check"]) == 0
    assert (out / "convergence.png").is_file() and (out / "error_distributions.png").is_file()
    # the viewer's image index of the test split, every image with its nearest training one
    from protocols.posed_images import read_index, thumb_path

    index = read_index(out)
    assert index is not None and len(index["test"]) == 48
    assert all(thumb_path(out, "test", i).is_file() for i in range(48))
    # a rerun into the same --out resumes every row's checkpoint: nothing retrains
    stats = out / "runs" / "seed-0" / "posenet2" / "train_stats.json"
    before = stats.read_text()
    assert main(["run", str(config), "--out", str(out), "--models", "PoseNet2"]) == 0
    assert json.loads(stats.read_text())["train_wall_s"] == pytest.approx(
        json.loads(before)["train_wall_s"]
    )
    assert read_predictions(out / NAME_6DOF) != [] and (out / "table.md").read_text() == table


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ("generator: {width: 64}\n", "generator and dataset: give one"),
        (
            "reference:\n  - {label: x, source: y, median: {lateral: 3}}\n",
            "median keys ['lateral']: give some of",
        ),
        ("reference:\n  - {label: x, source: y, median: {}}\n", "median keys (none)"),
    ],
)
def test_a_dataset_experiment_config_names_what_is_wrong(
    tmp_path: Path, extra: str, message: str
) -> None:
    from orchestration.experiment.config import load_config
    from trainer.errors import TrainerError

    text = EXPERIMENT.format(root=tmp_path).split("reference:")[0] + extra
    (tmp_path / "c.yaml").write_text(text)
    with pytest.raises(TrainerError, match=re.escape(message)):
        load_config(tmp_path / "c.yaml")


def test_a_dataset_experiment_without_a_test_split_is_refused_before_training(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from orchestration.experiment.cli import main

    root = plane_scene(tmp_path / "Plane", n_train=20, n_test=4)
    (root / "dataset_test.txt").unlink()
    (tmp_path / "c.yaml").write_text(EXPERIMENT.format(root=root))
    assert main(["run", str(tmp_path / "c.yaml"), "--out", str(tmp_path / "out")]) == 1
    assert "no test split to evaluate on" in capsys.readouterr().err
    assert not (tmp_path / "out" / "runs").exists()


def test_every_terrestrial_config_is_the_papers_setting() -> None:
    from orchestration.experiment.config import load_config

    paths = sorted((Path(__file__).parents[1] / "experiments").glob("terrestrial-*.yaml"))
    assert len(paths) == 12  # five Cambridge Landmarks scenes, seven 7-Scenes ones
    for path in paths:
        c = load_config(path)
        assert c.dataset is not None and not c.generator
        layout = c.dataset.path.split(":")[0]
        assert c.steps == {"sevenscenes": 50_000, "cambridge": 100_000}[layout], path
        assert (c.lr, c.dataset.batch_size, c.dataset.image_size) == (1e-4, 64, 224)
        assert [m.kind for m in c.models] == ["posenet2", "hinted_embedding", "hinted_residual"]
        assert all(m.hint_sigma == (0.3,) * 5 for m in c.models[1:])
        # the paper's terrestrial table, all four columns (issue 40)
        assert [r.label for r in c.reference] == [
            "PoseNet2, learned loss (published)", "PoseNet2 (the paper's)",
            "Hinted Embedding (the paper's)", "Hinted Residual (the paper's)",
        ]  # fmt: skip
        assert all(r.steps in (None, c.steps) for r in c.reference), path
        assert all(set(r.median) == {"position_m", "orientation_deg"} for r in c.reference)
