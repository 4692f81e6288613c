"""Pixels: RGB crops of a prepared scene for any pose, rotated by yaw and anti-aliased.

The pyramid level is chosen from the ratio of ground sample distances (output
metres per pixel over scene metres per pixel): at level floor(log2(ratio)) the
bilinear warp shrinks by less than 2, so a footprint many times wider than the
output does not alias, and a footprint narrower than the output is upsampled
bilinearly from level 0.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import numpy.typing as npt

from generator.cache import PreparedScene
from generator.camera import check_inside, check_valid, level_for, warp_matrix
from protocols import Camera, Pose

_FLAGS = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP


class Renderer:
    """Renders crops of one scene; ``max_invalid`` None skips the no-data check (poses pre-checked)."""

    def __init__(self, scene: PreparedScene, camera: Camera | None = None) -> None:
        self.scene = scene
        self.camera = camera or Camera()
        self.grid = scene.grid

    def render(
        self, pose: Pose, out: npt.NDArray[np.uint8] | None = None, max_invalid: float | None = 0.0
    ) -> npt.NDArray[np.uint8]:
        """(H, W, 3) uint8 crop; raises FootprintOutsideSceneError rather than render no-data."""
        cam, scene = self.camera, self.scene
        if max_invalid is None:
            check_inside(pose, cam, self.grid, scene.id)
        else:
            check_valid(pose, cam, self.grid, scene.validity, max_invalid, scene.id)
        level = level_for(cam, pose.altitude, self.grid.pixel_size, len(scene.levels))
        m = warp_matrix(pose, cam, self.grid, level)
        if out is None:
            out = np.empty((cam.height, cam.width, 3), dtype=np.uint8)
        cv2.warpAffine(
            scene.levels[level],
            m,
            (cam.width, cam.height),
            dst=out,
            flags=_FLAGS,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=(0, 0, 0),
        )
        return out

    def render_batch(
        self, poses: Sequence[Pose], max_invalid: float | None = 0.0
    ) -> npt.NDArray[np.uint8]:
        """(N, H, W, 3) uint8, one contiguous buffer (the layout a frame sends)."""
        batch = np.empty((len(poses), self.camera.height, self.camera.width, 3), dtype=np.uint8)
        for i, p in enumerate(poses):
            self.render(p, out=batch[i], max_invalid=max_invalid)
        return batch
