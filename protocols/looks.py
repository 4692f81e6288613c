"""How a sample was made to look: photometric augmentation and synthetic clouds, on the wire.

Two models. ``Augmentation`` is a generator's distribution (the ranges it draws from, the
probability of clouds): a batch header carries it, so a trainer, and the checkpoint it
writes, says what its crops went through. ``Look`` is one sample's draw from it: the gains,
contrasts and gammas per channel, the saturation, the haze, the blur, the sensor noise, the
date whose colours it took, and its cloud layer. A sample's seed reproduces its look (and
the noise and cloud fields the numbers do not spell out); the numbers are there to be read,
by a user and by the trainer's logs.

Pixels are not made here: ``generator/render/looks.py`` applies a look to an 8-bit crop,
``generator/render/clouds.py`` draws the layer.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    model_serializer,
    model_validator,
)


def _ordered(v: tuple[float, float]) -> tuple[float, float]:
    if not v[0] <= v[1]:
        raise ValueError(f"a range is (low, high) with low <= high, got {v}")
    return v


Range = Annotated[tuple[float, float], AfterValidator(_ordered)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Triple = tuple[Positive, Positive, Positive]


# what each range of an Augmentation may span
BOUNDS: dict[str, tuple[float, float]] = {
    "brightness": (0.01, 100), "contrast": (0.01, 100), "gamma": (0.05, 20),
    "saturation": (0, 10), "haze": (0, 1), "blur": (0, 16), "noise": (0, 64),
    "cloud_cover": (0, 1), "cloud_thickness": (0, 1), "sun_elevation_deg": (1, 90),
    "sun_azimuth_deg": (-720, 720), "cloud_height_m": (0, 20000),
}  # fmt: skip


def check_range(name: str, v: tuple[float, float]) -> tuple[float, float]:
    """``v``, or a ValueError where it leaves what ``name`` may span (``BOUNDS``)."""
    low, high = BOUNDS[name]
    if not low <= v[0] <= v[1] <= high:
        raise ValueError(f"give a range within {low:g} to {high:g}")
    return v


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class Augmentation(_Model):
    """What a generator draws each training sample's look from (the defaults: the generator's
    settings, ``augment_*`` and ``clouds_*``). ``photometric`` False draws none of the first
    group; ``cloud_probability`` 0 draws no clouds."""

    photometric: bool = True
    probability: float = Field(
        1.0,
        ge=0,
        le=1,
        description="a sample's chance of a photometric look (the others keep the scene's "
        "light and colours; clouds are drawn apart)",
    )
    brightness: Range = Field((0.75, 1.3), description="gain, all channels (then spread)")
    contrast: Range = Field((0.75, 1.3), description="about the crop's mean (then spread)")
    gamma: Range = Field((0.8, 1.25), description="exponent on 0-1 values (then spread)")
    channel_spread: float = Field(
        0.08,
        ge=0,
        le=0.5,
        description="each channel's gain, contrast and gamma: the drawn value times a factor "
        "in 1 +- this, drawn per channel (a colour cast)",
    )
    gamma_probability: float = Field(
        0.1, ge=0, le=1, description="a sample's chance of a gamma other than 1 (a table pass)"
    )
    saturation: Range = Field((0.6, 1.4), description="1: unchanged, 0: grey")
    haze: Range = Field((0.0, 0.3), description="an additive grey veil, fraction of the pixel")
    blur: Range = Field((0.3, 1.0), description="Gaussian sigma, output pixels")
    blur_probability: float = Field(0.1, ge=0, le=1, description="a sample's chance of blur")
    noise: Range = Field((1.0, 4.0), description="sensor noise sd, 8-bit levels (whole levels)")
    noise_probability: float = Field(0.5, ge=0, le=1, description="a sample's chance of noise")
    transfer: float = Field(
        0.5,
        ge=0,
        le=1,
        description="probability of taking another training date's colours at the same "
        "place (per-channel mean and sd matched); needs two training dates",
    )
    cloud_probability: float = Field(0.0, ge=0, le=1, description="a sample's chance of clouds")
    cloud_cover: Range = Field((0.0, 0.3), description="fraction of the crop under cloud")
    cloud_thickness: Range = Field((0.6, 1.0), description="the thickest cloud's opacity")
    sun_azimuth_deg: Range = Field((0.0, 360.0), description="clockwise from grid north")
    sun_elevation_deg: Range = Field((25.0, 65.0), description="degrees above the horizon")
    cloud_height_m: Range = Field((500.0, 2500.0), description="above ground (the shadow's offset)")

    @model_validator(mode="after")
    def _within(self) -> Augmentation:
        for name in BOUNDS:
            check_range(name, getattr(self, name))
        return self

    @model_serializer(mode="wrap")
    def _no_default_probability(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        out: dict[str, Any] = handler(self)  # a protocol-5 reader made before it has no such key
        if self.probability == 1.0:
            out.pop("probability", None)
        return out

    @property
    def drawn(self) -> bool:
        """Whether any sample gets a look at all."""
        return (self.photometric and self.probability > 0) or self.cloud_probability > 0


class CloudLayer(_Model):
    """One sample's clouds: the field itself comes from the sample's seed."""

    cover: float = Field(ge=0, le=1, description="fraction of the crop under cloud")
    thickness: float = Field(ge=0, le=1, description="the thickest cloud's opacity")
    sun_azimuth_deg: float
    sun_elevation_deg: float = Field(gt=0, le=90)
    height_m: float = Field(ge=0, description="above ground")


class Look(_Model):
    """One sample's draw: identity values where a group is off."""

    gain: Triple = (1.0, 1.0, 1.0)
    contrast: Triple = (1.0, 1.0, 1.0)
    gamma: Triple = (1.0, 1.0, 1.0)
    saturation: float = Field(1.0, ge=0)
    haze: float = Field(0.0, ge=0, le=1)
    veil: float = Field(200.0, ge=0, le=255, description="the haze's grey level")
    blur: float = Field(0.0, ge=0, le=16)
    noise: int = Field(0, ge=0, le=64, description="sd, whole 8-bit levels")
    transfer: str | None = Field(
        None, max_length=500, description="the training date (scene id) whose colours it took"
    )
    clouds: CloudLayer | None = None

    @property
    def plain(self) -> bool:
        """Whether it changes no pixel."""
        return self == PLAIN


PLAIN = Look()
