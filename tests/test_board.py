"""The optional TensorBoard log: scalars, evaluation medians, crops with predicted footprints."""

from __future__ import annotations

import builtins
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from protocols import Batch, BatchHeader, Camera, Pose, SampleInfo, footprint_corners
from trainer.board import draw_footprint, open_board, to_crop_pixels
from trainer.errors import TrainerError

CAM = Camera(width=32, height=24)


def test_a_footprint_maps_onto_the_crop_it_was_taken_from() -> None:
    pose = Pose(x=600_000.0, y=5_000_000.0, altitude=300.0, yaw=0.7)
    px = to_crop_pixels(pose, CAM, footprint_corners(pose, CAM))
    assert px == pytest.approx(np.array([[-0.5, -0.5], [31.5, -0.5], [31.5, 23.5], [-0.5, 23.5]]))
    crop = np.zeros((24, 32, 3), np.uint8)
    drawn = draw_footprint(crop, pose, pose, CAM)
    assert (drawn[0, 5] == [255, 230, 0]).all()  # the heading edge, yellow, along the top
    assert (drawn[12, 0] == [255, 60, 240]).all() and not drawn[12, 16].any()
    # a prediction 90 degrees off is drawn turned: its heading edge crosses the right side
    turned = Pose(x=pose.x, y=pose.y, altitude=pose.altitude, yaw=pose.yaw + math.pi / 2)
    t = draw_footprint(crop, pose, turned, CAM)
    yellow = np.argwhere((t == [255, 230, 0]).all(axis=2))
    assert len(yellow) and yellow[:, 1].mean() > 16


def _make(i: int) -> Batch:
    rng = np.random.default_rng(i)
    poses = np.column_stack([rng.uniform(0, 4000, (8, 2)), rng.uniform(300, 400, 8),
                             rng.uniform(-3, 3, 8)])  # fmt: skip
    header = BatchHeader(region="r", replica="t", sequence=i, batch_size=8,
                         camera=Camera(width=32, height=32), image_shape=(8, 32, 32, 3),
                         samples=tuple(SampleInfo(scene_id="s", seed=k) for k in range(8)))  # fmt: skip
    return Batch(header, rng.integers(0, 256, (8, 32, 32, 3), dtype=np.uint8), poses)


def test_training_writes_the_board(tmp_path: Path) -> None:
    pytest.importorskip("tensorboard", reason="pip install tensorboard (the dev extra)")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from trainer.data.stream import LocalSource
    from trainer.infer.hints import RefineConfig
    from trainer.nets.models import ModelConfig
    from trainer.train import TrainConfig, Trainer

    b = _make(99)
    cfg = TrainConfig(
        model=ModelConfig(kind="hinted_residual", backbone="small", hidden=(16,)), steps=4,
        whitening_poses=1000, eval_every=2, log_every=2, checkpoint_every=4,
        refine=RefineConfig(max_iter=2),
    )  # fmt: skip
    evals = (torch.from_numpy(np.asarray(b.images)), np.asarray(b.poses))
    Trainer(cfg, LocalSource(_make), tmp_path / "run", eval_set=evals,
            tensorboard=tmp_path / "run" / "tensorboard").train()  # fmt: skip
    acc = EventAccumulator(str(tmp_path / "run" / "tensorboard"), size_guidance={"images": 0})
    acc.Reload()
    scalars = set(acc.Tags()["scalars"])
    assert {
        "train/loss",
        "train/l_x",
        "train/s_x",
        "train/images_per_s",
        "eval/eval_lateral_m",
    } <= scalars
    assert [e.step for e in acc.Scalars("train/loss")] == [2, 4]
    (tag,) = acc.Tags()["images"]
    assert len(acc.Images(tag)) == 2  # one per evaluation


def test_a_missing_tensorboard_is_one_clear_error(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    real = builtins.__import__

    def blocked(name: str, *args: Any, **kw: Any) -> Any:
        if name.startswith("torch.utils.tensorboard") or name == "tensorboard":
            raise ImportError(f"No module named {name!r}")
        return real(name, *args, **kw)

    monkeypatch.setattr(builtins, "__import__", blocked)
    with pytest.raises(TrainerError, match="pip install tensorboard"):
        open_board(tmp_path)
