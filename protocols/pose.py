"""Pose, camera and scene descriptor: the shared vocabulary, written down once.

Conventions (every package uses these, none restates them):

* ``x`` and ``y`` are easting and northing in metres in the scene's projected
  CRS, and name the camera's nadir point: the ground point straight below it,
  which is the centre of the rendered image.
* ``altitude`` is metres above the ground (the scene is flat), strictly positive.
* ``yaw`` is the heading in radians: 0 means the top of the image points to grid
  north, and it grows clockwise like a compass heading, so pi/2 means the top
  of the image points east. Values are wrapped into [-pi, pi).
* The camera looks straight down and is orthographic: the ground footprint is
  ``2 * altitude * tan(hfov / 2)`` metres wide, and as tall as the image aspect
  ratio makes it (square pixels).
"""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Sequence
from enum import StrEnum
from typing import Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from protocols.defaults import HFOV_DEG, HFOV_RANGE

PROTOCOL_VERSION: Literal[5] = 5  # 5: looks (augmentation, clouds) in batches and requests
"""The newest wire version this side reads and writes, bumped whenever a frame can carry
something an older reader would refuse (2: the camera in the batch header, the pose once per
sample, in the pose array only; 3: batch headers carry the CRS; 4: ``SampleInfo.modes``;
5: ``SampleInfo.look``, ``BatchHeader.augmentation`` and ``RenderRequest.clouds``).
``protocols.frames`` says which versions each side accepts (``OLDEST_VERSION``)."""

POSE_FIELDS = ("x", "y", "altitude", "yaw")
"""The columns of the pose array form, (N, 4) float64."""
TARGET_FIELDS = ("x", "y", "altitude", "cos", "sin")
"""The columns of the target form, (N, 5): what a network regresses (before whitening)."""
F64 = npt.NDArray[np.float64]


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class Pose(_Model):
    """A camera pose; see the module docstring for the conventions."""

    x: float = Field(description="easting of the nadir point, metres, scene CRS")
    y: float = Field(description="northing of the nadir point, metres, scene CRS")
    altitude: float = Field(description="metres above ground, > 0")
    yaw: float = Field(0.0, description="heading, radians, clockwise from grid north")

    @field_validator("altitude")
    @classmethod
    def _positive_altitude(cls, v: float) -> float:
        if not v > 0:
            raise ValueError(
                f"altitude must be a positive number of metres above ground, got {v!r}"
            )
        return v

    @field_validator("yaw")
    @classmethod
    def _wrap_yaw(cls, v: float) -> float:
        return wrap_angle(v)


def wrap_angle(a: float) -> float:
    """Wrap an angle in radians into [-pi, pi)."""
    w = (a + math.pi) % (2 * math.pi) - math.pi
    return w if w < math.pi else -math.pi


def wrap_angles(a: npt.ArrayLike) -> F64:
    """``wrap_angle`` on an array."""
    w = (np.asarray(a, np.float64) + math.pi) % (2 * math.pi) - math.pi
    return np.where(w < math.pi, w, -math.pi)


# -- the pose's forms, each with one function to and from -----------------------------------


def poses_array(poses: Sequence[Pose]) -> F64:
    """Poses to the (N, 4) float64 array form (x, y, altitude, yaw): the wire's."""
    return np.array([[p.x, p.y, p.altitude, p.yaw] for p in poses], dtype="<f8").reshape(-1, 4)


def poses_from_array(a: npt.ArrayLike) -> list[Pose]:
    """The (N, 4) array form back to validated poses."""
    arr = np.asarray(a, np.float64).reshape(-1, 4)
    return [Pose(x=r[0], y=r[1], altitude=r[2], yaw=r[3]) for r in arr.tolist()]


def to_targets(poses: npt.ArrayLike) -> F64:
    """(N, 4) poses to (N, 5) targets (x, y, altitude, cos yaw, sin yaw)."""
    p = np.asarray(poses, np.float64).reshape(-1, 4)
    return np.concatenate([p[:, :3], np.cos(p[:, 3:4]), np.sin(p[:, 3:4])], axis=1)


def from_targets(targets: npt.ArrayLike) -> F64:
    """(N, 5) targets back to (N, 4) poses; the heading is the angle of (cos, sin), whatever
    its length (a network's output is not a unit vector), wrapped into [-pi, pi)."""
    t = np.asarray(targets, np.float64).reshape(-1, 5)
    yaw = wrap_angles(np.arctan2(t[:, 4], t[:, 3]))
    return np.concatenate([t[:, :3], yaw[:, None]], axis=1)


def heading_error_deg(yaw_a: npt.ArrayLike, yaw_b: npt.ArrayLike) -> F64:
    """The unsigned difference of two headings in [0, 180] degrees."""
    return np.degrees(np.abs(wrap_angles(np.asarray(yaw_a) - np.asarray(yaw_b))))


class Camera(_Model):
    """An orthographic, downward-looking camera."""

    width: int = Field(224, ge=1, le=8192, description="output width, pixels")
    height: int = Field(224, ge=1, le=8192, description="output height, pixels")
    hfov_deg: float = Field(HFOV_DEG, description="horizontal field of view, degrees")

    @field_validator("hfov_deg")
    @classmethod
    def _possible_fov(cls, v: float) -> float:
        # a field of view near 0 makes tan() underflow and footprints vanish; near 180 they
        # grow without bound: the camera is a sane one or none
        if not HFOV_RANGE[0] <= v <= HFOV_RANGE[1]:
            raise ValueError(
                f"hfov_deg must lie between {HFOV_RANGE[0]:g} and {HFOV_RANGE[1]:g} degrees "
                f"(the paper uses 100), got {v!r}"
            )
        return v

    @property
    def hfov(self) -> float:
        """Horizontal field of view in radians."""
        return math.radians(self.hfov_deg)

    def footprint(self, altitude: float) -> tuple[float, float]:
        """Ground footprint (width, height) in metres at ``altitude``."""
        w = 2.0 * altitude * math.tan(self.hfov / 2.0)
        return w, w * self.height / self.width

    def gsd(self, altitude: float) -> float:
        """Ground sample distance of the output image, metres per pixel."""
        return self.footprint(altitude)[0] / self.width


def footprint_corners(pose: Pose, camera: Camera) -> F64:
    """(4, 2) ground (E, N) of the footprint corners: top-left, top-right, bottom-right,
    bottom-left (the first edge is the image's top, the heading edge)."""
    w, h = camera.footprint(pose.altitude)
    u = np.array([-w, w, w, -w]) / 2.0
    v = np.array([-h, -h, h, h]) / 2.0
    cos, sin = math.cos(pose.yaw), math.sin(pose.yaw)
    e = pose.x + u * cos - v * sin
    n = pose.y - u * sin - v * cos
    return np.stack([e, n], axis=1)


class Split(StrEnum):
    train = "train"
    test = "test"


class Bounds(_Model):
    """An axis-aligned rectangle in a projected CRS, metres."""

    left: float
    bottom: float
    right: float
    top: float

    @model_validator(mode="after")
    def _ordered(self) -> Bounds:
        if not (self.left < self.right and self.bottom < self.top):
            raise ValueError(f"bounds must satisfy left < right and bottom < top, got {self!r}")
        return self

    @property
    def width(self) -> float:
        return self.right - self.left

    @property
    def height(self) -> float:
        return self.top - self.bottom


class ConversionRecord(_Model):
    """How a scene's 16-bit digital numbers became 8 bits (kept with the scene)."""

    method: Literal["range", "percentile", "passthrough"]
    quantification: float = Field(10000.0, gt=0)
    offset: float = 0.0
    low: float | None = Field(None, description="reflectance mapped to 1 (range method)")
    high: float | None = Field(None, description="reflectance mapped to 255 (range method)")
    gamma: float = Field(1.0, gt=0)
    percentiles: tuple[float, float] | None = None
    # Per-band reflectance limits actually used (after a percentile stretch).
    band_limits: tuple[tuple[float, float], ...] | None = None


class Lookalikes(_Model):
    """Places that look the same by construction: rectangles of one content (the synthetic
    region's copied patches, terrain and all; a real area repeated on a larger grid),
    ``width`` x ``height`` metres, at ``centres`` (x, y). A footprint inside one of them is
    seen at the same offset inside each of the others (pixel for pixel, or, for copies
    made from other dates of the area, the same place on another day)."""

    width: float = Field(gt=0, description="metres, east-west")
    height: float = Field(gt=0, description="metres, north-south")
    centres: tuple[tuple[float, float], ...] = Field(min_length=2)
    how: str = Field("", description="how the copies were made")


def copy_of(pose: Pose, camera: Camera, groups: Sequence[Lookalikes]) -> tuple[int, int] | None:
    """(group, copy) whose square holds ``pose``'s whole footprint; None where none does."""
    corners = footprint_corners(pose, camera)
    for gi, g in enumerate(groups):
        for ci, (cx, cy) in enumerate(g.centres):
            d = np.abs(corners - (cx, cy))
            if np.all(d[:, 0] <= g.width / 2) and np.all(d[:, 1] <= g.height / 2):
                return gi, ci
    return None


def modes_of(pose: Pose, camera: Camera, groups: Sequence[Lookalikes]) -> list[tuple[float, float]]:
    """The (x, y) of every pose that gives the same image as ``pose`` (same altitude and
    heading): one a copy where its footprint lies inside a look-alike square, else its own."""
    found = copy_of(pose, camera, groups)
    if found is None:
        return [(pose.x, pose.y)]
    gi, ci = found
    g = groups[gi]
    cx, cy = g.centres[ci]
    return [
        (pose.x, pose.y) if k == ci else (pose.x + (ox - cx), pose.y + (oy - cy))
        for k, (ox, oy) in enumerate(g.centres)
    ]


class SceneDescriptor(_Model):
    """One acquisition of an area, on a north-up metric pixel grid."""

    id: str = Field(min_length=1)
    crs: str = Field(description="projected CRS, e.g. 'EPSG:32632'")
    bounds: Bounds
    pixel_size: float = Field(gt=0, description="metres per pixel (square)")
    width: int = Field(ge=1, description="pixels")
    height: int = Field(ge=1, description="pixels")
    date: dt.date | None = Field(None, description="acquisition date")
    split: Split | None = None
    conversion: ConversionRecord | None = None
    sources: tuple[str, ...] = ()
    # where the area looks the same by construction (the synthetic region's copied patches)
    lookalikes: tuple[Lookalikes, ...] = ()
