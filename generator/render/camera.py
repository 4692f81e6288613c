"""Footprints and poses: where an orthographic, downward-looking camera sees the ground.

Conventions are those of ``protocols.pose``. Output pixel (c, r), with OpenCV's
convention that integer coordinates are pixel centres, sees the ground point

    E = x + g * ( u cos(yaw) - v sin(yaw))
    N = y + g * (-u sin(yaw) - v cos(yaw)),   u = c + 0.5 - W / 2,  v = r + 0.5 - H / 2

with g the ground sample distance: the top of the image (v < 0) looks along the
heading (sin yaw, cos yaw) and its right along (cos yaw, -sin yaw). A raster
transform counts from pixel corners, so scene pixel (col, row) in OpenCV's
convention is the corner coordinate minus 0.5.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from generator.errors import FootprintOutsideSceneError, FootprintTooLargeError, NoValidPoseError
from generator.scenes.pyramid import Validity
from generator.scenes.sources import Grid
from protocols import Camera, Pose

TWO_PI = 2.0 * math.pi
log = logging.getLogger("hinted.camera")


def half_extent(camera: Camera, altitude: float, yaw: float) -> tuple[float, float]:
    """Half the east and north extent of the rotated footprint."""
    w, h = camera.footprint(altitude)
    c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
    return (w * c + h * s) / 2.0, (w * s + h * c) / 2.0


def _describe(pose: Pose) -> str:
    return (
        f"pose (x={pose.x:.1f}, y={pose.y:.1f}, altitude={pose.altitude:.1f} m, "
        f"yaw={math.degrees(pose.yaw):.1f} deg)"
    )


def max_altitude(camera: Camera, grid: Grid) -> float:
    """The highest altitude at which some footprint (yaw 0 or 90 degrees) fits in the grid."""
    left, bottom, right, top = grid.bounds
    fw, fh = camera.footprint(1.0)  # metres per metre of altitude
    span_e, span_n = right - left, top - bottom
    upright = min(span_e / fw, span_n / fh)
    sideways = min(span_e / fh, span_n / fw)
    return max(upright, sideways)


def check_inside(pose: Pose, camera: Camera, grid: Grid, scene: str) -> None:
    """Raise unless the whole rotated footprint lies inside the grid's bounds."""
    left, bottom, right, top = grid.bounds
    # scalar arithmetic: this runs once per rendered crop, where numpy's overhead would show
    ex, ey = half_extent(camera, pose.altitude, pose.yaw)
    inside = (
        pose.x - ex >= left - 1e-6
        and pose.x + ex <= right + 1e-6
        and pose.y - ey >= bottom - 1e-6
        and pose.y + ey <= top + 1e-6
    )
    if inside:
        return
    w, h = camera.footprint(pose.altitude)
    if 2 * ex > right - left or 2 * ey > top - bottom:
        raise FootprintTooLargeError(
            f"{_describe(pose)}: its {w:.0f} x {h:.0f} m footprint is larger than scene {scene!r} "
            f"({right - left:.0f} x {top - bottom:.0f} m); fly lower than "
            f"{max_altitude(camera, grid):.0f} m or use a larger scene"
        )
    raise FootprintOutsideSceneError(
        f"{_describe(pose)}: its footprint leaves scene {scene!r}; at this altitude and yaw x must lie "
        f"in [{left + ex:.1f}, {right - ex:.1f}] and y in [{bottom + ey:.1f}, {top - ey:.1f}]"
    )


def invalid_fraction(
    pose: Pose, camera: Camera, grid: Grid, validity: Validity, exact_zero: bool
) -> float:
    """The fraction of invalid pixels under the footprint, from point samples of the validity pyramid.

    With ``exact_zero`` it returns 0.0 only when no invalid pixel can be under the
    footprint (a conservative test: a pose within one block of invalid pixels
    counts as touching them) and 1.0 otherwise.
    """
    if validity.all_valid:
        left, bottom, right, top = grid.bounds
        ex, ey = half_extent(camera, pose.altitude, pose.yaw)
        inside = (
            left <= pose.x - ex
            and pose.x + ex <= right
            and bottom <= pose.y - ey
            and pose.y + ey <= top
        )
        return 0.0 if inside else 1.0
    w, h = camera.footprint(pose.altitude)
    p = grid.pixel_size
    n = 16
    spacing = max(w, h) / n
    level = max(0, min(validity.levels - 1, math.ceil(math.log2(max(spacing / p, 1.0)))))
    block = p * (1 << level)
    nu = max(2, math.ceil(w / block))
    nv = max(2, math.ceil(h / block))
    u = ((np.arange(nu) + 0.5) / nu - 0.5) * w
    v = ((np.arange(nv) + 0.5) / nv - 0.5) * h
    uu, vv = np.meshgrid(u, v)
    cos, sin = math.cos(pose.yaw), math.sin(pose.yaw)
    left, _, _, top = grid.bounds
    col = np.floor((pose.x + uu * cos - vv * sin - left) / block).astype(np.int64)
    row = np.floor((top - (pose.y - uu * sin - vv * cos)) / block).astype(np.int64)
    table = validity.any[level] if exact_zero else validity.frac[level]
    hh, ww = table.shape
    outside = (col < 0) | (row < 0) | (col >= ww) | (row >= hh)
    if outside.any():
        return 1.0
    vals = table[row, col]
    if exact_zero:
        return 1.0 if vals.any() else 0.0
    return float(vals.mean()) / 255.0


def check_valid(
    pose: Pose, camera: Camera, grid: Grid, validity: Validity, max_invalid: float, scene: str
) -> None:
    check_inside(pose, camera, grid, scene)
    frac = invalid_fraction(pose, camera, grid, validity, exact_zero=max_invalid <= 0)
    if frac > max_invalid:
        raise FootprintOutsideSceneError(
            f"{_describe(pose)}: its footprint covers no-data pixels of scene {scene!r} "
            f"(about {100 * frac:.0f} %, at most {100 * max_invalid:.0f} % allowed); "
            "choose another position or allow a larger invalid fraction"
        )


_warned: set[str] = set()


def _warn_truncated(name: str, altitudes: tuple[float, float]) -> None:
    if name not in _warned:
        _warned.add(name)
        log.warning(
            "region %r is too small for some headings at altitudes %s: those poses are redrawn, "
            "so high altitudes are under-represented; lower the altitude range to sample uniformly",
            name,
            altitudes,
        )


@dataclass(frozen=True)
class PoseSampler:
    """Random poses whose whole rotated footprint lies on valid ground, reproducible from a seed.

    yaw is uniform in [-pi, pi) and altitude uniform in [min, max]; for each
    (yaw, altitude), x and y are uniform over the positions whose footprint is
    valid (rejection sampling, which keeps yaw and altitude exactly uniform).
    """

    camera: Camera
    grid: Grid
    validity: Validity
    altitude_range: tuple[float, float] = (2000.0, 3000.0)
    max_invalid: float = 0.0
    max_tries: int = 1000
    name: str = "region"

    def __post_init__(self) -> None:
        lo, hi = self.altitude_range
        if not (0 < lo <= hi) or not math.isfinite(hi):
            raise ValueError(
                f"altitude range must satisfy 0 < min <= max, got {self.altitude_range}"
            )
        if not 0 <= self.max_invalid <= 1:
            raise ValueError(f"max_invalid must be a fraction in [0, 1], got {self.max_invalid}")
        top = max_altitude(self.camera, self.grid)
        if lo > top:
            left, bottom, right, up = self.grid.bounds
            raise FootprintTooLargeError(
                f"at the minimum altitude {lo:.0f} m the {self.camera.footprint(lo)[0]:.0f} m wide "
                f"footprint does not fit in {self.name!r} ({right - left:.0f} x {up - bottom:.0f} m); "
                f"use altitudes below {top:.0f} m"
            )

    def sample(self, rng: np.random.Generator) -> Pose:
        """One pose. Where the scene is too small for some (yaw, altitude) pairs, those are
        redrawn (logged once): the service keeps running on the poses that do fit."""
        lo, hi = self.altitude_range
        left, bottom, right, top = self.grid.bounds
        exact = self.max_invalid <= 0
        for _attempt in range(64):
            u_yaw, u_alt = rng.random(2).tolist()
            yaw = -math.pi + 2.0 * math.pi * u_yaw
            alt = lo + (hi - lo) * u_alt
            ex, ey = half_extent(self.camera, alt, yaw)
            if 2 * ex > right - left or 2 * ey > top - bottom:
                _warn_truncated(self.name, self.altitude_range)
                continue
            x0, sx = left + ex, right - left - 2 * ex
            y0, sy = bottom + ey, top - bottom - 2 * ey
            tries = 0
            while tries < self.max_tries:
                # a few candidates per draw: most land on valid ground in a mostly valid scene
                n = min(8, self.max_tries - tries)
                ux, uy = rng.random((2, n))
                tries += n
                for a, b in zip(ux.tolist(), uy.tolist(), strict=True):
                    pose = Pose(x=x0 + sx * a, y=y0 + sy * b, altitude=alt, yaw=yaw)
                    frac = invalid_fraction(pose, self.camera, self.grid, self.validity, exact)
                    if frac <= self.max_invalid:
                        return pose
        raise NoValidPoseError(
            f"no valid footprint in {self.name!r} for altitudes {self.altitude_range} after "
            f"{64 * self.max_tries} draws; lower the altitude range, allow more invalid pixels "
            "(max_invalid), or use a scene with more valid area"
        )

    def sample_many(self, seed: int | np.random.Generator, count: int) -> list[Pose]:
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        return [self.sample(rng) for _ in range(count)]
