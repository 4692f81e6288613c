"""A 6-DoF run's image index (``protocols/posed_images.py``): each evaluated test image, its
nearest training image, their thumbnails, and the training cameras' positions, written
beside the predictions so that the viewer can show them without the dataset.

The nearest training image is the nearest in position among those whose rotation is within
``NEAREST_DEG`` of the test image's (a camera a metre away facing the other way sees
another scene), and the nearest in position where none is.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from PIL import Image

from protocols.posed_images import MAX_POSITIONS, NAME, ROTATION_OF, THUMB_PX, thumb_path
from trainer.data.posed import PosedSet, quaternion_angle_deg

log = logging.getLogger("hinted.posed")

NEAREST_DEG = 45.0
"""How far a training image's rotation may be from a test image's to count as its view."""


def nearest_training(
    test: npt.NDArray[np.float64], train: npt.NDArray[np.float64], chunk: int = 256
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """For each (N, 7) test pose, the index of its nearest (M, 7) training pose (by the rule
    above), the position distance and the rotation angle in degrees to it."""
    idx = np.empty(len(test), np.int64)
    for k in range(0, len(test), chunk):
        t = test[k : k + chunk]
        d = np.linalg.norm(t[:, None, :3] - train[None, :, :3], axis=-1)  # (n, M)
        a = quaternion_angle_deg(t[:, None, 3:], train[None, :, 3:])
        facing = np.where(a <= NEAREST_DEG, d, np.inf)
        best = np.argmin(facing, axis=1)
        none = ~np.isfinite(facing[np.arange(len(t)), best])
        best[none] = np.argmin(d[none], axis=1)
        idx[k : k + chunk] = best
    dist = np.linalg.norm(test[:, :3] - train[idx, :3], axis=-1)
    return idx, dist, quaternion_angle_deg(test[:, 3:], train[idx, 3:])


def _thumbnail(src: Path, dst: Path) -> bool:
    """``src`` shrunk to ``THUMB_PX`` on its longer side as a JPEG at ``dst`` (written to a
    temporary name, then renamed); False, with a warning, where it does not decode."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".tmp")
    try:
        with Image.open(src) as f:
            f.draft("RGB", (THUMB_PX, THUMB_PX))
            img = f.convert("RGB")
        img.thumbnail((THUMB_PX, THUMB_PX), Image.Resampling.BOX)
        img.save(tmp, "JPEG", quality=85)
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as e:
        tmp.unlink(missing_ok=True)
        log.warning("no thumbnail of %s (%s: %s): the viewer shows its path only", src,
                    type(e).__name__, e)  # fmt: skip
        return False
    tmp.replace(dst)
    return True


def write_image_index(out: Path, layout: str, test: PosedSet, train: PosedSet) -> Path:
    """``out/images.json`` and ``out/thumbs/`` for the evaluated ``test`` images (in the
    predictions' index order) against the ``train`` split; the index last, atomically, so
    that a reader never meets one naming thumbnails not yet written."""
    if test.kind != "6dof" or train.kind != "6dof":
        raise ValueError("an image index is of 6-DoF sets (an aerial run is drawn on its map)")
    root = Path(os.path.commonpath([*map(str, test.paths), *map(str, train.paths)]))
    if root in test.paths or root in train.paths:  # a single image: its folder
        root = root.parent

    def rel(p: Path) -> str:
        return p.relative_to(root).as_posix()

    idx, dist, angle = nearest_training(test.poses, train.poses)
    train_doc: dict[str, dict[str, Any]] = {}
    for j in sorted(set(idx.tolist())):
        ok = _thumbnail(train.paths[j], thumb_path(out, "train", j))
        train_doc[str(j)] = {"path": rel(train.paths[j]), "pose": train.poses[j].tolist(),
                             "thumb": ok}  # fmt: skip
    test_doc = []
    for i, path in enumerate(test.paths):
        ok = _thumbnail(path, thumb_path(out, "test", i))
        test_doc.append({"path": rel(path), "thumb": ok, "nearest": int(idx[i]),
                         "nearest_m": round(float(dist[i]), 4),
                         "nearest_deg": round(float(angle[i]), 3)})  # fmt: skip
    positions = train.poses[:, :3]
    if len(positions) > MAX_POSITIONS:
        keep = np.sort(np.random.default_rng(0).choice(len(positions), MAX_POSITIONS, False))
        positions = positions[keep]
    doc = {
        "dataset": f"{layout}:{test.scene}",
        "rotation": ROTATION_OF[layout],
        "test": test_doc,
        "train": train_doc,
        "positions": np.round(positions, 4).tolist(),
    }
    tmp = out / (NAME + ".tmp")
    tmp.write_text(json.dumps(doc))
    tmp.replace(out / NAME)
    return out / NAME
