"""What a service renders with: the camera, the altitudes, the no-data allowance, the
filter and the looks its training samples are drawn with, one object from the settings to
every part that draws poses or crops."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal, get_args

from protocols import Camera
from protocols.defaults import ALTITUDE_RANGE
from protocols.looks import Augmentation

Filter = Literal["exact", "fast", "ladder"]
FILTERS: tuple[str, ...] = get_args(Filter)


@dataclass(frozen=True)
class RenderContext:
    """What a service renders with, one object from the settings to every part that draws
    poses or crops (the batch maker, the render server, the preview): the camera, the
    altitudes poses are drawn from, the no-data fraction a crop may hold, the filter, and
    the augmentation each drawn sample's look comes from (None: crops as the scenes are;
    the render server's evaluation sets never take it, only the clouds a request asks for)."""

    camera: Camera = field(default_factory=Camera)
    altitude_range: tuple[float, float] = ALTITUDE_RANGE
    max_invalid: float = 0.0
    filter: Filter = "ladder"
    augmentation: Augmentation | None = None

    def with_camera(self, camera: Camera) -> RenderContext:
        """The same, through another lens (a request's own width, height and field of view)."""
        return replace(self, camera=camera)

    def __post_init__(self) -> None:
        if self.filter not in FILTERS:
            raise ValueError(
                f"unknown render filter {self.filter!r}; choose one of {', '.join(FILTERS)}"
            )
