"""The images of a 6-DoF run (``images.json`` and ``thumbs/`` beside ``predictions_6dof.csv``):
what the viewer shows of a posed-image evaluation, read with the standard library only.

``hinted-eval --out`` on a posed-image set (trainer/data/posed.py) writes it; the generator's
viewer reads it, without importing the trainer or opening the dataset (which may live on
another machine, and whose paths a request must never name). The index says:

- ``dataset``: the layout and the scene's folder name (``cambridge:KingsCollege``), no path;
- ``rotation``: how the layout's quaternions turn, ``camera_to_world`` (7-Scenes' pose
  matrices, a folder's ``qw..qz``) or ``world_to_camera`` (Cambridge's, from VisualSFM's NVM
  model, whose camera position is the centre): the viewer draws a camera's optical axis
  (its +z, x right, y down) from it;
- ``test``: per evaluated test image, in the predictions' ``index`` order, its path relative
  to the dataset (shown, never opened), whether its thumbnail was written, and its nearest
  training image (``nearest``: its key in ``train``; ``nearest_m`` and ``nearest_deg``, the
  position distance and rotation angle between the two poses);
- ``train``: the training images that are some test image's nearest, by key, each with its
  path, pose (x, y, z, qw, qx, qy, qz) and whether its thumbnail was written;
- ``positions``: the training cameras' positions (every one up to ``MAX_POSITIONS``, a
  seeded sample past that), the map the viewer draws the test cameras on.

Thumbnails are ``thumbs/test/INDEX.jpg`` and ``thumbs/train/KEY.jpg``: the whole image, its
longer side ``THUMB_PX``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

NAME = "images.json"
THUMBS = "thumbs"
THUMB_PX = 240
MAX_POSITIONS = 5000
ROTATIONS = ("camera_to_world", "world_to_camera")
ROTATION_OF = {"cambridge": "world_to_camera", "sevenscenes": "camera_to_world",
               "folder": "camera_to_world"}  # fmt: skip


def thumb_path(folder: Path, split: str, key: int) -> Path:
    """Where the thumbnail of test image ``key`` (``split`` "test") or of training image
    ``key`` ("train") lies in a run folder."""
    if split not in ("test", "train"):
        raise ValueError(f"split {split!r}: test or train")
    return folder / THUMBS / split / f"{int(key)}.jpg"


def _finite(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def read_index(folder: Path) -> dict[str, Any] | None:
    """A run folder's image index (None where it has none). Raises ValueError, naming the
    file, where it is damaged: not JSON, or not of the shape above (its numbers finite)."""
    path = folder / NAME
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
    except RecursionError:
        raise ValueError(f"{path}: nested too deeply to be an image index") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not JSON ({e})") from None
    again = "write it again with hinted-eval --out"
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: not an image index (a JSON object); {again}")
    if doc.get("rotation") not in ROTATIONS:
        raise ValueError(f"{path}: rotation is {doc.get('rotation')!r}, not one of {ROTATIONS}")
    test, train, positions = doc.get("test"), doc.get("train"), doc.get("positions")
    if not isinstance(test, list) or not isinstance(train, dict) or not isinstance(positions, list):
        raise ValueError(f"{path}: not an image index (test, train and positions); {again}")
    for i, t in enumerate(test):
        if not (
            isinstance(t, dict)
            and isinstance(t.get("path"), str)
            and (t.get("nearest") is None or str(t["nearest"]) in train)
            and all(t.get(k) is None or _finite(t[k]) for k in ("nearest_m", "nearest_deg"))
        ):
            raise ValueError(f"{path}: test image {i} is not a path and a nearest key; {again}")
    for key, t in train.items():
        pose = t.get("pose") if isinstance(t, dict) else None
        if not (
            key.isdigit()
            and isinstance(t, dict)
            and isinstance(t.get("path"), str)
            and isinstance(pose, list)
            and len(pose) == 7
            and all(map(_finite, pose))
        ):
            raise ValueError(f"{path}: training image {key!r} is not a path and a pose; {again}")
    if not all(isinstance(p, list) and len(p) == 3 and all(map(_finite, p)) for p in positions):
        raise ValueError(f"{path}: positions are not [x, y, z] triples; {again}")
    return doc
