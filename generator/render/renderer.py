"""Pixels: RGB crops of a prepared scene for any pose, rotated by yaw and anti-aliased.

Three filters, chosen by measurement: their rates and memory are benchmarks/render_bench.py's
(figures in benchmarks/results/render_bench.json), their aliasing and fidelity tests/test_antialias.py's and
tests/test_ladder.py's (the tolerances are in the tests). ``ladder`` is the default,
``exact`` the reference the quality tests compare with.

``exact`` averages a k x k grid of bilinear taps per output pixel (``exact_plan``), at the
pyramid level where an output pixel spans 2 to 4 level pixels: a box prefilter over the
rotated footprint of each output pixel at every altitude and yaw. A box over the footprint,
rather than supersampling the pyramid's own level or a Gaussian on it, because the
pyramid's 2 x 2 box plus a bilinear tap blurs differently from the footprint; its cost is
k^2 taps a pixel, which is what limits it.

``fast`` is one bilinear warp at the level where it shrinks by less than 2: no aliasing
across octaves, but content just above the output's Nyquist frequency inside an octave
shows as moire. Use it where throughput matters more than those frequencies.

``ladder`` is one bilinear tap per output pixel from a rung of prefiltered copies of the
scene between the octaves (``generator/render/ladder.py``: rungs an octave apart by a fraction,
each a box two of its pixels wide, sharpened to take half the tap's blur back out). It
nearly matches the reference, at one warp a crop, as the fast filter, from a rung about
twice as fine as the fast filter's octave; where it departs, the reference's rotated box
cancels a checker that the rungs' axis-aligned one does not. The rungs are files beside
the scene's cache entry, memory-mapped and shared by every process on the host; only those
a service's camera and altitudes ask for are built (``limit_rungs``: ahead for a stream, on
first use for a preview), once per host under the cache's lock while other processes wait
and then open them; a crop at another altitude or lens is drawn with the exact filter.

The exact and fast filters read only pixels within one source pixel of the footprint, so
the no-data check of the footprint (``check_valid``) stays exact for either; the ladder's
rungs average valid pixels only, so a footprint that passes the check blends no no-data.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np
import numpy.typing as npt

from generator.errors import PoseError
from generator.render.camera import check_inside, check_valid
from generator.render.context import Filter, RenderContext
from generator.render.ladder import LADDER_STEPS, rung_index
from generator.render.rungs import rungs, scene_rung
from generator.scenes.cache import PreparedScene
from generator.scenes.sources import Grid
from protocols import Camera, Pose

_FLAGS = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP

# The exact filter's taps per side of an output pixel, at most: at the level it samples,
# an output pixel spans 2 to 4 of that level's pixels (below 2x: level 0), so 4 x 4 taps
# sample each level pixel at least once and the pyramid's own 2 x 2 box stays within half
# an output pixel. Chosen by measurement on tests/test_antialias.py's checkers: fewer taps
# (ceil(ratio)) leave moire there that 4 do not (benchmarks/README.md's design notes).
MAX_TAPS = 4


def fast_plan(camera: Camera, altitude: float, pixel_size: float, n_levels: int) -> int:
    """The fast filter's pyramid level: the one whose pixels are at most as large as the
    output's ground pixels (one bilinear warp from it)."""
    ratio = camera.gsd(altitude) / pixel_size
    if ratio <= 1.0:
        return 0
    return min(math.floor(math.log2(ratio) + 1e-9), n_levels - 1)


def warp_matrix(pose: Pose, camera: Camera, grid: Grid, level: int = 0) -> npt.NDArray[np.float64]:
    """2 x 3 matrix from output pixel (c, r) to scene pixel (col, row) at ``level``, OpenCV centres."""
    left, _, _, top = grid.bounds
    scale = grid.pixel_size * (1 << level)  # metres per pixel at this level
    s = camera.gsd(pose.altitude) / scale
    cos, sin = math.cos(pose.yaw), math.sin(pose.yaw)
    u0 = 0.5 - camera.width / 2.0
    v0 = 0.5 - camera.height / 2.0
    cx = (pose.x - left) / scale - 0.5 + s * (u0 * cos - v0 * sin)
    cy = (top - pose.y) / scale - 0.5 + s * (u0 * sin + v0 * cos)
    return np.array([[s * cos, -s * sin, cx], [s * sin, s * cos, cy]])


def exact_plan(
    camera: Camera, altitude: float, pixel_size: float, n_levels: int
) -> tuple[int, int]:
    """(level, k): the exact filter's pyramid level and taps per side of an output pixel.

    k is 1 where the output is no coarser than level 0 (bilinear upsampling cannot alias),
    else ceil(2 x ratio) up to MAX_TAPS: taps no further apart than half a level pixel.
    """
    ratio = camera.gsd(altitude) / pixel_size
    if ratio <= 1.0:
        return 0, 1
    level = min(max(0, math.floor(math.log2(ratio) + 1e-9) - 1), n_levels - 1)
    k = min(MAX_TAPS, math.ceil(2.0 * ratio / (1 << level) - 1e-9))
    return level, k


def _corners(cam: Camera) -> npt.NDArray[np.float64]:
    """(4, 3) homogeneous output-pixel coordinates of the image's outer corners."""
    w, h = cam.width - 0.5, cam.height - 0.5
    return np.array([[-0.5, -0.5, 1.0], [w, -0.5, 1.0], [-0.5, h, 1.0], [w, h, 1.0]])


class Renderer:
    """Renders crops of one scene; ``max_invalid`` None skips the no-data check (poses pre-checked).

    Holds a scratch buffer: use one Renderer per thread.
    """

    def __init__(self, scene: PreparedScene, render: RenderContext | None = None) -> None:
        render = render or RenderContext()
        self.scene = scene
        self.camera = render.camera
        self.filter = render.filter
        self.grid = scene.grid
        # plain ndarray views of the memory maps: no subclass overhead per call
        self._levels = [np.asarray(lv) for lv in scene.levels]
        self._corners = _corners(self.camera)
        # Reused for every crop: a fresh 0.5 MB array each time costs an mmap and page faults.
        self._tile = np.empty(0, np.uint8)
        self._fine = np.empty(0, np.uint8)  # the exact filter's supersampled crop
        self._fine_cams: dict[int, Camera] = {}
        self._coarser: dict[int, Renderer] = {}  # draw's coarse views, by pool

    def render(
        self, pose: Pose, out: npt.NDArray[np.uint8] | None = None, max_invalid: float | None = 0.0
    ) -> npt.NDArray[np.uint8]:
        """(H, W, 3) uint8 crop; raises FootprintOutsideSceneError rather than render no-data."""
        cam, scene = self.camera, self.scene
        if max_invalid is None:
            check_inside(pose, cam, self.grid, scene.id)
        else:
            check_valid(pose, cam, self.grid, scene.validity, max_invalid, scene.id)
        if out is None:
            out = np.empty((cam.height, cam.width, 3), dtype=np.uint8)
        if self.filter == "ladder":
            self._ladder(pose, out)
        else:
            self._octaves(pose, out, self.filter)
        return out

    def _octaves(self, pose: Pose, out: npt.NDArray[np.uint8], filter: Filter) -> None:
        """The exact or the fast filter: warps from the pyramid's octaves."""
        cam = self.camera
        if filter == "exact":
            level, k = exact_plan(cam, pose.altitude, self.grid.pixel_size, len(self._levels))
        else:
            level, k = fast_plan(cam, pose.altitude, self.grid.pixel_size, len(self._levels)), 1
        if k == 1:
            self._warp(pose, cam, level, out)
            return
        fine_cam = self._fine_cams.get(k)
        if fine_cam is None:
            fine_cam = Camera(width=cam.width * k, height=cam.height * k, hfov_deg=cam.hfov_deg)
            self._fine_cams[k] = fine_cam
        n = fine_cam.width * fine_cam.height * 3
        if self._fine.size < n:
            self._fine = np.empty(n, np.uint8)
        fine = self._fine[:n].reshape(fine_cam.height, fine_cam.width, 3)
        self._warp(pose, fine_cam, level, fine)
        # an integer factor: INTER_AREA is the exact k x k box average
        cv2.resize(fine, (cam.width, cam.height), dst=out, interpolation=cv2.INTER_AREA)

    def _ladder(self, pose: Pose, out: npt.NDArray[np.uint8]) -> None:
        """One bilinear tap per output pixel from the rung for this altitude."""
        j = rung_index(self.camera.gsd(pose.altitude) / self.grid.pixel_size, LADDER_STEPS)
        if j is None:  # no coarser than level 0: a bilinear tap of it cannot alias
            self._warp(pose, self.camera, 0, out)
            return
        if not rungs(self.scene).allowed(j, LADDER_STEPS):
            # not a rung the service's camera and altitudes ask for (a preview or a render
            # request at another altitude or lens): the exact filter, which builds nothing
            self._octaves(pose, out, "exact")
            return
        rung = scene_rung(self.scene, j, LADDER_STEPS)
        m = rung.matrix(warp_matrix(pose, self.camera, self.grid, 0))
        # a tap near the scene's edge reads one rung pixel past it: the edge, replicated
        self._warp_from(rung.pixels, m, self.camera, out, cv2.BORDER_REPLICATE)

    def _warp(self, pose: Pose, cam: Camera, level: int, out: npt.NDArray[np.uint8]) -> None:
        """One bilinear warp of ``level`` into ``out`` (the camera ``cam``'s pixels)."""
        m = warp_matrix(pose, cam, self.grid, level)
        self._warp_from(self._levels[level], m, cam, out, cv2.BORDER_CONSTANT)

    def _warp_from(
        self,
        src: npt.NDArray[np.uint8],
        m: npt.NDArray[np.float64],
        cam: Camera,
        out: npt.NDArray[np.uint8],
        border: int,
    ) -> None:
        # Copy the footprint's bounding box out of the big level first: the rotated walk
        # through a few hundred KB stays in cache, where walking the whole level's rows
        # misses on nearly every pixel (render_bench chose it; benchmarks/README.md says by
        # how much).
        corners = self._corners if cam is self.camera else _corners(cam)
        c = corners @ m.T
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
        cv2.warpAffine(
            tile,
            m,
            (cam.width, cam.height),
            dst=out,
            flags=_FLAGS,
            borderMode=border,
            borderValue=(0, 0, 0),
        )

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

    def draw(
        self, poses: Sequence[Pose], pool: int = 1
    ) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.bool_]]:
        """((N, H // pool, W // pool, 3) uint8, (N,) bool): the crop at each pose whose
        footprint lies inside the scene, and which did; the others are left black. What a
        check against the map renders its hypotheses with (trainer/infer/verify.py's
        ``Render``): a search's candidates may step off the map's edge, and that must cost a
        candidate, not the search. ``pool`` (a divisor of the camera's width and height):
        the same footprints through a camera of 1/pool the pixels, with the fast filter (a
        search's coarse levels compare coarse views: fewer pixels, the same ground)."""
        r = self if pool == 1 else self._coarse(pool)
        cam = r.camera
        out = np.zeros((len(poses), cam.height, cam.width, 3), np.uint8)
        drawn = np.zeros(len(poses), bool)
        for i, p in enumerate(poses):
            try:
                r.render(p, out=out[i], max_invalid=None)
            except PoseError:
                continue
            drawn[i] = True
        return out, drawn

    def draw_wide(
        self, pose: Pose, pool: int, margin: int
    ) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.bool_]]:
        """((H', W', 3) uint8, (H', W') bool): the view at ``pose`` through this camera at
        1/pool of its pixels, widened by ``margin`` of those pixels on every side (the same
        ground a pixel), and which of its pixels lie on the map (the rest black). What a
        search slides the query over (trainer/infer/verify.py's ``WideRender``): every offset
        within the margin at once, where a grid of views would draw each. One bilinear warp
        from the pyramid level whose pixels are no larger than the view's (the fast filter)."""
        cam = self.camera
        w, h = cam.width // pool + 2 * margin, cam.height // pool + 2 * margin
        gsd = cam.gsd(pose.altitude) * pool
        half = math.degrees(math.atan(w * gsd / (2 * pose.altitude)))
        if 2 * half > 170.0:
            raise ValueError(
                f"a wide view of {w * gsd:.0f} m at {pose.altitude:.0f} m altitude needs a lens "
                "above 170 degrees; give a smaller margin"
            )
        wide = Camera(width=w, height=h, hfov_deg=2 * half)
        level = fast_plan(wide, pose.altitude, self.grid.pixel_size, len(self._levels))
        m = warp_matrix(pose, wide, self.grid, level)
        src = self._levels[level]
        out = cv2.warpAffine(
            src, m, (w, h), flags=_FLAGS, borderMode=cv2.BORDER_CONSTANT,
            borderValue=(0, 0, 0),
        )  # fmt: skip
        cols, rows = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        sc = m[0, 0] * cols + m[0, 1] * rows + m[0, 2]
        sr = m[1, 0] * cols + m[1, 1] * rows + m[1, 2]
        inside = (sc >= 0) & (sc <= src.shape[1] - 1) & (sr >= 0) & (sr <= src.shape[0] - 1)
        return np.asarray(out, np.uint8), inside

    def _coarse(self, pool: int) -> Renderer:
        """A renderer of this scene through this camera at 1/pool of its pixels (kept)."""
        cam = self.camera
        if pool < 1 or cam.width % pool or cam.height % pool:
            raise ValueError(
                f"pool {pool}: give a divisor of the camera's {cam.width} x {cam.height} pixels"
            )
        coarse = self._coarser.get(pool)
        if coarse is None:
            small = Camera(
                width=cam.width // pool, height=cam.height // pool, hfov_deg=cam.hfov_deg
            )
            coarse = Renderer(self.scene, RenderContext(small, filter="fast"))
            self._coarser[pool] = coarse
        return coarse


def overview(scene: PreparedScene, max_side: int) -> npt.NDArray[np.uint8]:
    """The whole scene, its largest side ``max_side`` pixels: the smallest pyramid level at
    least that large, then an exact area resize. Its corners are the scene's bounds."""
    d = scene.descriptor
    k = max(0, min(len(scene.levels) - 1, math.floor(math.log2(max(d.width, d.height) / max_side))))
    level = np.asarray(scene.levels[k])
    scale = max_side / max(level.shape[:2])
    size = (max(1, round(level.shape[1] * scale)), max(1, round(level.shape[0] * scale)))
    return np.ascontiguousarray(cv2.resize(level, size, interpolation=cv2.INTER_AREA), np.uint8)
