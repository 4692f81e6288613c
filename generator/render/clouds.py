"""Synthetic clouds: a fractal noise layer over a crop, thresholded to a cover, with its shadow.

A layer is drawn at a quarter of the crop's resolution (clouds have no detail finer than a
few output pixels) and scaled up once: fractal noise (octaves of bilinearly enlarged
uniform noise, each half the last's amplitude) over the crop and the margin its shadow
needs, thresholded at the quantile that leaves ``cover`` of the crop under cloud, with
edges that soften over a quarter of the noise's rise above the threshold, its opacity
growing to ``thickness`` in the thick cores. The shadow is the same layer moved away from the sun by the cloud's
height over the tangent of the sun's elevation, in ground metres, so it lands where the
sun would cast it on a flat ground; it darkens the ground beneath by up to half.

The noise's scale follows the ground: the coarsest octave has a cell per 3 km of the
footprint, so a cloud is of a cloud's size at any altitude. A crop's clouds come from its
own generator (the sample's seed): no cloud is in the same place twice, and the same
sample has the same clouds.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import numpy.typing as npt

from protocols.looks import CloudLayer

CELL_M = 3000.0  # the coarsest octave's cell on the ground
OCTAVES = 5
SOFT = 0.25  # the edge's width, a fraction of the noise's rise above the threshold
SHADOW = 0.5  # the most a shadow darkens the ground
SCALE = 4  # the layer's resolution: one of its pixels a SCALE x SCALE block of the crop


def fractal(rng: np.random.Generator, h: int, w: int, cells: float) -> npt.NDArray[np.float32]:
    """(h, w) fractal noise in about [0, 1]: ``cells`` coarse cells across the wider side."""
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for k in range(OCTAVES):
        n = max(2, math.ceil(cells * (1 << k)) + 1)
        g = rng.random((max(2, math.ceil(n * h / max(h, w)) + 1), n + 1), dtype=np.float32)
        out += amp * cv2.resize(g, (w, h), interpolation=cv2.INTER_LINEAR)
        total += amp
        amp *= 0.5
    out /= total
    return out


def quantile(values: npt.NDArray[np.float32], q: float) -> float:
    """``np.quantile(values, q)`` (its default, linear method), the same number to the bit,
    from a partition of the two order statistics it interpolates: ``np.quantile``'s general
    path took a third of a 64 px layer's time."""
    flat = values.ravel()
    n = flat.size
    virtual = (n - 1) * q
    lo = min(max(math.floor(virtual), 0), n - 1)
    hi = min(lo + 1, n - 1)
    part = np.partition(flat, (lo, hi))
    a, b = part[lo], part[hi]
    t = virtual - lo
    diff = b - a  # in the values' precision, as numpy's _lerp has it
    return float(b - diff * (1.0 - t)) if t >= 0.5 else float(a + diff * t)


def _three(plane: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    """An (H, W) plane as (H, W, 3), each channel the same."""
    return cv2.merge([plane, plane, plane])  # type: ignore[return-value]


def shadow_offset_px(layer: CloudLayer, gsd_m: float) -> tuple[float, float]:
    """The shadow's offset from its cloud in output pixels (right, down) of a crop whose up
    is north; a turned crop's caller turns the azimuth by its heading first."""
    ground = layer.height_m / math.tan(math.radians(layer.sun_elevation_deg))
    az = math.radians(layer.sun_azimuth_deg)
    # away from the sun: the sun in the azimuth's direction casts toward the opposite one
    return -ground * math.sin(az) / gsd_m, ground * math.cos(az) / gsd_m


def paint_clouds(
    crop: npt.NDArray[np.uint8],
    layer: CloudLayer,
    rng: np.random.Generator,
    gsd_m: float,
    yaw: float = 0.0,
) -> None:
    """Blend ``layer``'s clouds and shadows over ``crop`` (H, W, 3) in place. ``gsd_m`` is an
    output pixel's ground size, ``yaw`` the camera's heading (the sun is fixed on the ground,
    so it turns in the crop)."""
    if layer.cover <= 0 or layer.thickness <= 0:
        return
    h, w = crop.shape[:2]
    hq, wq = math.ceil(h / SCALE), math.ceil(w / SCALE)
    rotated = CloudLayer(
        **{**layer.model_dump(), "sun_azimuth_deg": layer.sun_azimuth_deg - math.degrees(yaw)}
    )
    dx, dy = shadow_offset_px(rotated, gsd_m)
    # the shadow's source lies the offset back: the field covers it too (beyond a crop's
    # side a shadow falls outside the crop, so the margin needs no more)
    mx = min(wq, math.ceil(abs(dx) / SCALE) + 1)
    my = min(hq, math.ceil(abs(dy) / SCALE) + 1)
    cells = (max(w, h) * gsd_m / CELL_M) * (max(wq + 2 * mx, hq + 2 * my) / max(wq, hq))
    field = fractal(rng, hq + 2 * my, wq + 2 * mx, cells)
    inner = field[my : my + hq, mx : mx + wq]
    threshold = quantile(inner, 1.0 - layer.cover) if layer.cover < 1 else -1.0
    spread = max(float(field.max()) - threshold, 1e-6)
    core = np.clip((field - threshold) / spread, 0.0, 1.0)
    edge = np.clip(core / SOFT, 0.0, 1.0)
    alpha = edge * (0.7 + 0.3 * core) * layer.thickness  # thicker toward the cores
    cloud = np.ascontiguousarray(alpha[my : my + hq, mx : mx + wq])
    sx = round(max(-mx, min(mx, dx / SCALE)))
    sy = round(max(-my, min(my, dy / SCALE)))
    shadow = np.ascontiguousarray(alpha[my - sy : my - sy + hq, mx - sx : mx - sx + wq])
    size = (w, h)
    a = np.asarray(cv2.resize(cloud, size, interpolation=cv2.INTER_LINEAR), np.float32)
    sh = np.asarray(cv2.resize(shadow, size, interpolation=cv2.INTER_LINEAR), np.float32)
    bright = np.asarray(cv2.resize(np.ascontiguousarray(core[my : my + hq, mx : mx + wq]), size))
    # out = ground * (1 - SHADOW s) * (1 - a) + a * white: the shadow darkens the ground, the
    # cloud covers the darkened ground by its opacity; both factors are single planes, made
    # three-channel once, so that the crop itself takes one multiply and one add
    keep = (1.0 - SHADOW * sh) * (1.0 - a)
    cover = a * (215.0 + 40.0 * bright)  # sunlit tops brighter than thin edges
    img = np.asarray(cv2.multiply(crop, _three(keep), dtype=cv2.CV_32F), np.float32)
    cv2.add(img, _three(cover), dst=img)
    img += 0.5  # rounded to the nearest level: at most 255 by construction, never below 0
    crop[...] = img
