"""The classic matcher: the query frame against the whole map by normalized cross-correlation.

What a field engineer tries first, with no training: the frame, scaled to the map's pixels
for each of ``altitudes`` altitudes over the camera's range and turned to each of
``headings`` headings, is slid over the map (``cv2.matchTemplate`` with
``TM_CCOEFF_NORMED``, which OpenCV computes through the FFT for large templates), and the
best peak of all is the answer. The map is turned rather than the frame (once a heading,
kept), so every template is the whole frame, scaled. With a position fix only a window around it is searched (``window``).

Its cost grows with the map's area (each template's correlation covers every map pixel) and
so do its gross failures (a larger map holds more look-alikes of any one template).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from generator.scenes.cache import PreparedScene
from protocols import Camera, Pose, wrap_angle


@dataclass(frozen=True)
class Match:
    pose: Pose
    score: float  # the peak's normalized cross-correlation, in [-1, 1]
    templates: int  # how many (altitude, heading) templates were slid


def grey(image: npt.NDArray[np.uint8]) -> npt.NDArray[np.float32]:
    """(H, W) float32 luma of (H, W, 3) RGB."""
    return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY).astype(np.float32)


def turned(
    area: npt.NDArray[np.float32], yaw: float
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float64]]:
    """The map ``area`` turned so that a camera at heading ``yaw`` sees it unturned, and the
    2 x 3 matrix from a pixel of the turned canvas back to the area's pixel. A crop's pixel
    p shows the map at R(yaw) p (generator/render/renderer.py's ``warp_matrix``), so the
    canvas at q is the map at R(yaw) (q - canvas centre) + area centre. The corners the
    turn brings in hold the area's mean (they correlate with nothing)."""
    h, w = area.shape
    c, s = math.cos(yaw), math.sin(yaw)
    cw = math.ceil(abs(c) * w + abs(s) * h)
    ch = math.ceil(abs(s) * w + abs(c) * h)
    back = np.array([[c, -s, 0.0], [s, c, 0.0]])
    back[:, 2] = np.array([(w - 1) / 2, (h - 1) / 2]) - back[:, :2] @ [(cw - 1) / 2, (ch - 1) / 2]
    canvas = cv2.warpAffine(
        area,
        back,
        (cw, ch),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=float(area.mean()),
    )
    return np.asarray(canvas, np.float32), back


class NCCMatcher:
    """Matches frames of ``camera`` against one scene (the map) over ``altitudes`` altitudes
    spread evenly over ``altitude_range`` and ``headings`` headings spread evenly over the
    full turn."""

    def __init__(
        self,
        scene: PreparedScene,
        camera: Camera,
        altitude_range: tuple[float, float],
        altitudes: int = 5,
        headings: int = 36,
    ) -> None:
        if altitudes < 1 or headings < 1:
            raise ValueError("the matcher needs at least one altitude and one heading")
        lo, hi = altitude_range
        if not (0 < lo <= hi and math.isfinite(hi)):
            raise ValueError(f"an altitude range of {altitude_range}; give 0 < low <= high metres")
        self.scene, self.camera = scene, camera
        self.grid = scene.grid
        self.map = grey(np.asarray(scene.levels[0]))
        self.altitudes = np.linspace(lo, hi, altitudes) if altitudes > 1 else np.array([lo])
        self.yaws = np.arange(headings) * (2 * math.pi / headings)
        self._canvases: dict[float, tuple[npt.NDArray[np.float32], npt.NDArray[np.float64]]] = {}

    def _turned(
        self, area: npt.NDArray[np.float32], yaw: float, whole: bool
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float64]]:
        """``turned(area, yaw)``; the whole map's canvases are made once and kept."""
        if not whole:
            return turned(area, yaw)
        if yaw not in self._canvases:
            self._canvases[yaw] = turned(area, yaw)
        return self._canvases[yaw]

    def window(self, x: float, y: float, half_m: float) -> tuple[int, int, npt.NDArray[np.float32]]:
        """The map's pixels within ``half_m`` metres of (x, y), with the window's first
        column and row (the whole map where it is smaller)."""
        left, _, _, top = self.grid.bounds
        ps = self.grid.pixel_size
        h, w = self.map.shape
        c0 = max(0, math.floor((x - half_m - left) / ps))
        c1 = min(w, math.ceil((x + half_m - left) / ps))
        r0 = max(0, math.floor((top - y - half_m) / ps))
        r1 = min(h, math.ceil((top - y + half_m) / ps))
        return c0, r0, self.map[r0:r1, c0:c1]

    def match(
        self,
        image: npt.NDArray[np.uint8],
        near: tuple[float, float, float] | None = None,
    ) -> Match:
        """The pose of one (H, W, 3) uint8 frame of this camera. ``near`` (x, y, radius in
        metres): search only the map within the radius of (x, y), plus half the widest
        footprint (an informed search, a position fix's window)."""
        if image.shape[:2] != (self.camera.height, self.camera.width):
            raise ValueError(
                f"a {image.shape[1]} x {image.shape[0]} frame; the matcher takes this camera's "
                f"{self.camera.width} x {self.camera.height} (fit it first)"
            )
        q = grey(image)
        c0, r0, area = 0, 0, self.map
        if near is not None:
            widest = self.camera.gsd(float(self.altitudes[-1])) * self.camera.width
            c0, r0, area = self.window(near[0], near[1], near[2] + widest / 2)
        ps = self.grid.pixel_size
        best = (-math.inf, 0.0, 0.0, 0.0, 0.0)  # score, column, row, altitude, yaw
        n = 0
        for yaw in self.yaws:
            canvas, back = self._turned(area, float(yaw), near is None)
            for alt in self.altitudes:
                scale = self.camera.gsd(float(alt)) / ps
                t = cv2.resize(
                    q, None, fx=scale, fy=scale,
                    interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR,
                )  # fmt: skip
                if t.shape[0] > canvas.shape[0] or t.shape[1] > canvas.shape[1]:
                    continue
                if float(t.std()) < 1e-3:  # a flat template correlates with nothing
                    continue
                r = cv2.matchTemplate(canvas, t, cv2.TM_CCOEFF_NORMED)
                n += 1
                _, peak, _, (u, v) = cv2.minMaxLoc(r)
                if peak > best[0]:
                    centre = np.array([u + (t.shape[1] - 1) / 2, v + (t.shape[0] - 1) / 2, 1.0])
                    col, row = back @ centre
                    best = (peak, c0 + col, r0 + row, alt, yaw)
        if n == 0:
            raise ValueError(
                "no template fits the map's window: the window is smaller than a frame"
            )
        score, col, row, alt, yaw = best
        left, _, _, top = self.grid.bounds
        pose = Pose(
            x=left + (col + 0.5) * ps,
            y=top - (row + 0.5) * ps,
            altitude=float(alt),
            yaw=wrap_angle(float(yaw)),
        )
        return Match(pose, float(score), n)
