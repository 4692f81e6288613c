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
from enum import StrEnum
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

PROTOCOL_VERSION: Literal[1] = 1
"""Bumped whenever a model or frame layout changes incompatibly."""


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


class Camera(_Model):
    """An orthographic, downward-looking camera."""

    width: int = Field(224, ge=1, le=8192, description="output width, pixels")
    height: int = Field(224, ge=1, le=8192, description="output height, pixels")
    hfov_deg: float = Field(100.0, description="horizontal field of view, degrees")

    @field_validator("hfov_deg")
    @classmethod
    def _possible_fov(cls, v: float) -> float:
        if not 0 < v < 180:
            raise ValueError(
                f"hfov_deg must lie strictly between 0 and 180 degrees "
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
