"""An optional TensorBoard log beside the CSV (``hinted-train --tensorboard``).

At every log step: the loss and its parts, the s values, images/s and the wait fraction; at
every evaluation: the medians, and a few evaluation crops with the predicted footprint
drawn into them (magenta, its heading edge yellow): where the network thinks the camera
looked, in the frame of where it did. Needs the ``tensorboard`` package (not a dependency
of the trainer: ``pip install tensorboard``); the run says so in one line without it.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from protocols import Camera, Pose, footprint_corners, from_targets
from trainer.errors import TrainerError

SAMPLES = 8  # evaluation crops drawn at each evaluation
MAGENTA = np.array([255, 60, 240], np.uint8)
YELLOW = np.array([255, 230, 0], np.uint8)


def open_board(folder: Path) -> Any:
    """A ``SummaryWriter`` on ``folder``, or a clear error where TensorBoard is missing."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as e:
        raise TrainerError(
            "--tensorboard needs the tensorboard package, which this installation lacks: "
            "pip install tensorboard (or run without --tensorboard)"
        ) from e
    return SummaryWriter(str(folder))


def to_crop_pixels(
    pose: Pose, camera: Camera, ground: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    """(N, 2) ground points (E, N) as (col, row) OpenCV pixel centres of the crop at ``pose``
    (the inverse of ``footprint_corners``' mapping)."""
    gsd = camera.gsd(pose.altitude)
    c, s = math.cos(pose.yaw), math.sin(pose.yaw)
    dx, dy = ground[:, 0] - pose.x, ground[:, 1] - pose.y
    u, v = dx * c - dy * s, -dx * s - dy * c
    return np.stack([u / gsd + camera.width / 2 - 0.5, v / gsd + camera.height / 2 - 0.5], axis=1)


def draw_footprint(
    crop: npt.NDArray[np.uint8], truth: Pose, predicted: Pose, camera: Camera
) -> npt.NDArray[np.uint8]:
    """A copy of ``crop`` (taken at ``truth``) with ``predicted``'s footprint outlined."""
    out = crop.copy()
    px = to_crop_pixels(truth, camera, footprint_corners(predicted, camera))
    h, w = out.shape[:2]
    for k in range(4):
        a, b = px[k], px[(k + 1) % 4]
        t = np.linspace(0.0, 1.0, 4 * max(h, w))
        pts = np.rint(a[None] + t[:, None] * (b - a)[None]).astype(np.int64)
        ok = (pts[:, 0] >= 0) & (pts[:, 0] < w) & (pts[:, 1] >= 0) & (pts[:, 1] < h)
        out[pts[ok, 1], pts[ok, 0]] = YELLOW if k == 0 else MAGENTA
    return out


def log_row(board: Any, row: dict[str, float], step: int) -> None:
    for k, v in row.items():
        if k != "step" and math.isfinite(v):
            group = "eval" if k.startswith("eval_") else "train"
            board.add_scalar(f"{group}/{k}", v, step)


def log_crops(
    board: Any,
    images: npt.NDArray[np.uint8],
    truth: npt.NDArray[np.float64],
    predicted_targets: npt.NDArray[np.float64],
    camera: Camera,
    step: int,
    tag: str = "eval/predicted_footprint_in_the_true_crop",
) -> None:
    """The first ``SAMPLES`` evaluation crops with their predicted footprints."""
    poses = from_targets(predicted_targets[:SAMPLES])
    drawn = []
    for i in range(min(SAMPLES, len(images))):
        t = Pose(x=truth[i, 0], y=truth[i, 1], altitude=truth[i, 2], yaw=truth[i, 3])
        p = poses[i]
        pred = Pose(x=p[0], y=p[1], altitude=max(float(p[2]), 1e-3), yaw=float(p[3]))
        drawn.append(draw_footprint(np.asarray(images[i]), t, pred, camera))
    if drawn:
        board.add_images(tag, np.stack(drawn), step, dataformats="NHWC")
