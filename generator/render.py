"""Pixels: RGB crops of a prepared scene for any pose, rotated by yaw and anti-aliased.

The pyramid level is chosen from the ratio of ground sample distances (output
metres per pixel over scene metres per pixel): at level floor(log2(ratio)) the
bilinear warp shrinks by less than 2, so a footprint many times wider than the
output does not alias, and a footprint narrower than the output is upsampled
bilinearly from level 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np
import numpy.typing as npt

from generator.cache import PreparedScene
from generator.camera import check_inside, check_valid, level_for, warp_matrix
from protocols import Camera, Pose

_FLAGS = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP


def _corners(cam: Camera) -> npt.NDArray[np.float64]:
    """(4, 3) homogeneous output-pixel coordinates of the image's outer corners."""
    w, h = cam.width - 0.5, cam.height - 0.5
    return np.array([[-0.5, -0.5, 1.0], [w, -0.5, 1.0], [-0.5, h, 1.0], [w, h, 1.0]])


class Renderer:
    """Renders crops of one scene; ``max_invalid`` None skips the no-data check (poses pre-checked).

    Holds a scratch buffer: use one Renderer per thread.
    """

    def __init__(self, scene: PreparedScene, camera: Camera | None = None) -> None:
        self.scene = scene
        self.camera = camera or Camera()
        self.grid = scene.grid
        # plain ndarray views of the memory maps: no subclass overhead per call
        self._levels = [np.asarray(lv) for lv in scene.levels]
        self._corners = _corners(self.camera)
        # Reused for every crop: a fresh 0.5 MB array each time costs an mmap and page faults.
        self._tile = np.empty(0, np.uint8)

    def render(
        self, pose: Pose, out: npt.NDArray[np.uint8] | None = None, max_invalid: float | None = 0.0
    ) -> npt.NDArray[np.uint8]:
        """(H, W, 3) uint8 crop; raises FootprintOutsideSceneError rather than render no-data."""
        cam, scene = self.camera, self.scene
        if max_invalid is None:
            check_inside(pose, cam, self.grid, scene.id)
        else:
            check_valid(pose, cam, self.grid, scene.validity, max_invalid, scene.id)
        level = level_for(cam, pose.altitude, self.grid.pixel_size, len(self._levels))
        m = warp_matrix(pose, cam, self.grid, level)
        src = self._levels[level]
        # Copy the footprint's bounding box out of the big level first: the rotated walk
        # through a few hundred KB stays in cache, where walking the whole level's rows
        # misses on nearly every pixel (about 2x faster on a 10980^2 scene).
        c = self._corners @ m.T
        x0 = max(math.floor(c[:, 0].min()) - 1, 0)
        y0 = max(math.floor(c[:, 1].min()) - 1, 0)
        x1 = min(math.ceil(c[:, 0].max()) + 2, src.shape[1])
        y1 = min(math.ceil(c[:, 1].max()) + 2, src.shape[0])
        m[0, 2] -= x0
        m[1, 2] -= y0
        h, w = y1 - y0, x1 - x0
        if self._tile.size < h * w * 3:
            self._tile = np.empty(h * w * 3, np.uint8)
        tile = self._tile[: h * w * 3].reshape(h, w, 3)
        np.copyto(tile, src[y0:y1, x0:x1])
        if out is None:
            out = np.empty((cam.height, cam.width, 3), dtype=np.uint8)
        cv2.warpAffine(
            tile,
            m,
            (cam.width, cam.height),
            dst=out,
            flags=_FLAGS,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=(0, 0, 0),
        )
        return out

    def render_batch(
        self,
        poses: Sequence[Pose],
        max_invalid: float | None = 0.0,
        out: npt.NDArray[np.uint8] | None = None,
    ) -> npt.NDArray[np.uint8]:
        """(N, H, W, 3) uint8, one contiguous buffer (the layout a frame sends).

        Pass ``out`` to reuse a batch buffer: a new one costs page faults on first touch.
        """
        shape = (len(poses), self.camera.height, self.camera.width, 3)
        if out is None:
            out = np.empty(shape, dtype=np.uint8)
        elif out.shape != shape or out.dtype != np.uint8:
            raise ValueError(
                f"out must be a uint8 array of shape {shape}, got {out.dtype} {out.shape}"
            )
        for i, p in enumerate(poses):
            self.render(p, out=out[i], max_invalid=max_invalid)
        return out


def overview(scene: PreparedScene, max_side: int) -> npt.NDArray[np.uint8]:
    """The whole scene, its largest side ``max_side`` pixels: the smallest pyramid level at
    least that large, then an exact area resize. Its corners are the scene's bounds."""
    d = scene.descriptor
    k = max(0, min(len(scene.levels) - 1, math.floor(math.log2(max(d.width, d.height) / max_side))))
    level = np.asarray(scene.levels[k])
    scale = max_side / max(level.shape[:2])
    size = (max(1, round(level.shape[1] * scale)), max(1, round(level.shape[0] * scale)))
    return np.ascontiguousarray(cv2.resize(level, size, interpolation=cv2.INTER_AREA), np.uint8)
