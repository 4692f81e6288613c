"""Rungs: prefiltered copies of a scene between the pyramid's octaves, for the ``ladder``
render filter (one bilinear tap per output pixel; issue 25).

Rung ``j`` of a ladder with ``steps`` rungs an octave has pixels ``s = 2^(j/steps)`` level-0
pixels wide. It is made in two exact steps:

1. an area resample of level 0 to that pitch (each pixel the mean of the source over its
   s x s square, partial pixels weighted by their overlap, as ``cv2.INTER_AREA``; here
   ``area_taps`` down the columns and ``cv2.INTER_AREA`` along the rows, a strip at a
   time, in float32);
2. the mean of each 2 x 2 group of neighbours, lightly sharpened: the separable kernel
   ``[-a, 1 + a, 1 + a, -a] / 2`` on the step-1 pixels (``a = SHARPEN``), so that a rung
   pixel is a box two of its own pixels wide (zero response at its own Nyquist frequency,
   which the pitch would otherwise fold back as moire) with part of the blur of the later
   bilinear tap taken back out (the tap adds s^2/6 to the kernel's variance; a = 1/12
   would subtract all of it, a = 1/24 half).

A rung pixel ``i`` is centred on level-0 edge coordinate ``(i + 1) * sx`` (between step-1
pixels ``i`` and ``i + 1``), with ``sx = W / W_j`` exactly (``W_j = round(W / s)``), so the
geometry stays exact at every rung (``Rung.matrix``).

No-data is never blended in: where the scene has invalid pixels both steps are normalised
by the valid weight they saw (the mean of the valid pixels under the kernel), so a rung
pixel that touches no-data holds valid ground only; a footprint that passes the no-data
check reads rung pixels whose kernels all overlap it.

Which rung renders an altitude (``rung_index``): the one whose pitch is at most
``PITCH`` of an output pixel, the largest such. ``LADDER_STEPS``, ``PITCH`` and
``SHARPEN`` were chosen by measurement against the quality tests' 4 x 4 supersampled
reference (tests/test_antialias.py's patterns, markers and the shared real areas), with
the alternatives tried and what each left: benchmarks/README.md, "The ladder's design".
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from protocols import Camera

LADDER_STEPS = 8
"""Rungs an octave (chosen by measurement: the module docstring says where)."""
PITCH = 0.55
"""A rung renders output pixels at least 1 / PITCH of its pixels wide."""
SHARPEN = 1.0 / 24.0
"""The sharpening: half the bilinear tap's blur (variance s^2 / 6) taken back out."""
LADDER_VERSION = 3  # 2: SHARPEN 1/24 (was 1/12); 3: step 1 in float32 a strip at a time
"""Bump when a rung's content changes: it is part of a cached rung's key."""
_STRIP = 256  # rung rows built at a time: bounds the build's float32 scratch
_BAND = 32  # rows of the vertical pass's banded product at a time


def rung_scale(j: float, steps: int = LADDER_STEPS) -> float:
    """Level-0 pixels per rung pixel (before the exact rounding of the rung's size)."""
    return 2.0 ** (j / steps)


def rung_index(ratio: float, steps: int = LADDER_STEPS) -> int | None:
    """The rung that renders output pixels ``ratio`` level-0 pixels wide; None where the
    output is no coarser than level 0 (one bilinear tap of level 0 cannot alias)."""
    if ratio <= 1.0:
        return None
    return max(0, math.floor(steps * math.log2(max(PITCH * ratio, 1.0)) + 1e-9))


def rungs_for(
    camera: Camera, altitudes: tuple[float, float], pixel_size: float, steps: int = LADDER_STEPS
) -> list[int]:
    """Every rung a camera can ask for over an altitude range (ground sampling grows with
    altitude, so the ends bound it)."""
    lo, hi = (rung_index(camera.gsd(a) / pixel_size, steps) for a in altitudes)
    if hi is None:
        return []
    return list(range(0 if lo is None else lo, hi + 1))


@dataclass(frozen=True)
class Rung:
    """One rung: its (H_j - 1, W_j - 1, 3) pixels and level-0 pixels per rung pixel."""

    j: int
    steps: int
    pixels: npt.NDArray[np.uint8]
    sx: float
    sy: float

    def matrix(self, level0: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """A 2 x 3 map from output pixels to level-0 pixel centres, as a map to this rung's
        pixel centres (OpenCV's convention: pixel p centred at p)."""
        m = level0.copy()
        m[0] /= self.sx
        m[1] /= self.sy
        m[0, 2] += 0.5 / self.sx - 1.0
        m[1, 2] += 0.5 / self.sy - 1.0
        return m


def _sizes(height: int, width: int, j: int, steps: int) -> tuple[int, int]:
    s = rung_scale(j, steps)
    return max(2, round(height / s)), max(2, round(width / s))


def area_taps(n: int, m: int) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.float32]]:
    """An exact area resample of ``n`` pixels to ``m`` as taps: (m, T) source indices and
    weights, output ``i`` the mean of the source over ``[i n/m, (i + 1) n/m)``, partial
    pixels weighted by their overlap (what ``cv2.INTER_AREA`` computes; written out
    because ``cv2.resize`` of a strip of rows would place the strip's own grid, not the
    whole scene's, so a rung built a strip at a time needs the taps themselves)."""
    f = n / m
    lo = np.arange(m) * f
    hi = np.minimum(lo + f, n)
    first = np.floor(lo).astype(np.intp)
    idx = first[:, None] + np.arange(math.ceil(f) + 1)[None, :]
    overlap = np.minimum(idx + 1, hi[:, None]) - np.maximum(idx, lo[:, None])
    w = np.clip(overlap, 0.0, None) / f
    return np.minimum(idx, n - 1), w.astype(np.float32)  # taps past the end weigh 0


def _area_rows(
    src: npt.NDArray[np.generic],
    a: int,
    b: int,
    taps: tuple[npt.NDArray[np.intp], npt.NDArray[np.float32]],
    width: int,
    mask: npt.NDArray[np.uint8] | None = None,
) -> npt.NDArray[np.float32]:
    """Rows ``a`` to ``b - 1`` of the area resample of an (h, w[, c]) array to
    ``len(taps[0])`` x ``width``, in float32 (``mask``: of ``src * mask``), reading only
    the source rows they cover: the vertical pass as a small banded matrix product a few
    rows at a time, the horizontal one by ``cv2.INTER_AREA`` (rows left alone, so exact)."""
    iy, wy = taps
    out = np.empty((b - a, width, *src.shape[2:]), np.float32)
    for c0 in range(a, b, _BAND):
        c1 = min(c0 + _BAND, b)
        s0, s1 = int(iy[c0].min()), int(iy[c1 - 1].max()) + 1
        m = np.zeros((c1 - c0, s1 - s0), np.float32)
        np.add.at(m, (np.arange(c1 - c0)[:, None], iy[c0:c1] - s0), wy[c0:c1])
        block = np.asarray(src[s0:s1], np.float32)
        if mask is not None:
            block *= mask[s0:s1].reshape(s1 - s0, -1, *([1] * (src.ndim - 2)))
        col = (m @ block.reshape(s1 - s0, -1)).reshape(c1 - c0, *src.shape[1:])
        out[c0 - a : c1 - a] = cv2.resize(col, (width, c1 - c0), interpolation=cv2.INTER_AREA)
    return out


def _second_step(
    step1: Callable[[int, int], npt.NDArray[np.float32]], h: int, w: int
) -> Iterator[tuple[slice, npt.NDArray[np.float32]]]:
    """The 2 x 2 mean with the sharpening of the (h, w[, c]) step-1 image whose rows
    ``a`` to ``b - 1`` ``step1(a, b)`` computes, a strip of rows at a time: (rows,
    float32 block) of the (h - 1, w - 1[, c]) result, pixel i between step-1 pixels i
    and i + 1 (the scene's edge replicated)."""
    a = SHARPEN
    k = np.array([-a, 1 + a, 1 + a, -a], np.float32) / 2
    for r0 in range(0, h - 1, _STRIP):
        r1 = min(r0 + _STRIP, h - 1)
        # output rows r0 .. r1 - 1 take step-1 rows r0 - 1 .. r1 + 1, the scene's edge
        # replicated beyond it (and one column either side)
        lo, hi = max(r0 - 1, 0), min(r1 + 2, h)
        block = cv2.copyMakeBorder(
            step1(lo, hi), lo - (r0 - 1), r1 + 2 - hi, 1, 1, cv2.BORDER_REPLICATE
        )
        # anchor 0: output p is sum_t k[t] * block[p + t], wholly inside the block
        f = np.asarray(cv2.sepFilter2D(block, cv2.CV_32F, k, k, anchor=(0, 0)), np.float32)
        yield slice(r0, r1), f[: r1 - r0, : w - 1]


def build_rung(
    level0: npt.NDArray[np.uint8],
    valid: npt.NDArray[np.bool_] | None,
    j: int,
    steps: int = LADDER_STEPS,
) -> Rung:
    """Rung ``j`` of a scene (``valid`` None: every pixel is valid).

    Built a strip of rows at a time (``_STRIP``), in float32, so that beside level 0 and
    the rung it holds a bounded scratch, not a copy of the whole level (the peak resident
    memory of both versions is in benchmarks/README.md, "The ladder's design")."""
    height, width = level0.shape[:2]
    hj, wj = _sizes(height, width, j, steps)
    sx, sy = width / wj, height / hj
    src = np.asarray(level0)
    ty = area_taps(height, hj)
    pixels = np.empty((hj - 1, wj - 1, 3), np.uint8)
    if valid is None:
        for rows, block in _second_step(lambda lo, hi: _area_rows(src, lo, hi, ty, wj), hj, wj):
            pixels[rows] = np.clip(np.rint(block), 0, 255)
        return Rung(j, steps, pixels, sx, sy)
    # normalised by the valid weight each step saw: the mean of the valid pixels alone
    mask = np.asarray(valid, np.uint8)
    num = _second_step(lambda lo, hi: _area_rows(src, lo, hi, ty, wj, mask), hj, wj)
    den = _second_step(lambda lo, hi: _area_rows(mask, lo, hi, ty, wj), hj, wj)
    for (rows, n), (_, d) in zip(num, den, strict=True):
        w = d[..., None]
        mean = np.where(w > 1e-3, n / np.maximum(w, 1e-3), 0.0)
        pixels[rows] = np.clip(np.rint(mean), 0, 255)
    return Rung(j, steps, pixels, sx, sy)
