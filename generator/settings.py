"""The generator's settings: defaults < config file (YAML or JSON) < HINTED_* environment < flags.

Every field is an environment variable with the ``HINTED_`` prefix
(``HINTED_BATCH_SIZE=32``, ``HINTED_ALTITUDE=high`` or ``HINTED_ALTITUDE=[1000,2000]``),
so ``docker-compose.yml`` can list them all, and a ``--flag`` of the same name.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import Field, ValidationInfo, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from generator.render.context import Filter, RenderContext
from generator.scenes.convert import Conversion
from generator.scenes.tiles import Season, Setup
from protocols import Camera
from protocols.defaults import ALTITUDE_RANGE, HFOV_DEG, PREVIEW_PORT, REPLY_ADDRESS, STREAM_ADDRESS
from protocols.looks import BOUNDS, Augmentation, Range, check_range
from protocols.settings import listish, load

if TYPE_CHECKING:
    from protocols.serving import ServerLimits

# The paper's altitude ranges, metres.
ALTITUDE_PRESETS: dict[str, tuple[float, float]] = {
    "default": ALTITUDE_RANGE,
    "low": (1000.0, 2000.0),
    "high": (3000.0, 5000.0),
    "wide": (1000.0, 5000.0),
}
ENV_PREFIX = "HINTED_"


# a place on the region's side, 0 (the top or left edge) to 1
Fraction = Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)]
Pair = Annotated[Range, NoDecode]

# the looks' settings by their Augmentation names: augment_brightness is brightness, ...
LOOK_NAMES = {
    "augment_brightness": "brightness", "augment_contrast": "contrast",
    "augment_gamma": "gamma", "augment_gamma_probability": "gamma_probability",
    "augment_channel_spread": "channel_spread", "augment_saturation": "saturation",
    "augment_haze": "haze", "augment_blur": "blur", "augment_blur_probability": "blur_probability",
    "augment_noise": "noise", "augment_noise_probability": "noise_probability",
    "augment_transfer": "transfer", "augment_probability": "probability",
    "clouds": "cloud_probability", "clouds_cover": "cloud_cover",
    "clouds_thickness": "cloud_thickness", "clouds_sun_azimuth_deg": "sun_azimuth_deg",
    "clouds_sun_elevation_deg": "sun_elevation_deg", "clouds_height_m": "cloud_height_m",
}  # fmt: skip


def _look(name: str) -> Any:
    """A look setting's field: the default, description and bounds of its Augmentation field."""
    f = Augmentation.model_fields[LOOK_NAMES[name]]
    bounds = {k: getattr(m, k) for m in f.metadata for k in ("ge", "le") if hasattr(m, k)}
    return Field(f.default, description=f.description, **bounds)


class GeneratorSettings(BaseSettings):
    # empty variables count as unset, so docker-compose.yml can list every one as ${HINTED_X:-}
    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX, extra="forbid", validate_default=True, env_ignore_empty=True
    )

    # where the scenes come from
    tiles: Path | None = Field(
        None, description="tiles folder; unset: the built-in synthetic region"
    )
    region: str = Field("synthetic", description="region (a sub-folder of the tiles folder)")
    cache_dir: Path | None = Field(
        None, description="scene cache (default ~/.cache/hinted-networks)"
    )
    synthetic_size: int = Field(4096, ge=256, description="synthetic region side, pixels")
    synthetic_lookalikes: int = Field(
        3,
        ge=0,
        le=64,
        description="synthetic region: look-alike patches (a source and its "
        "copies, terrain and all; under 2: none)",
    )
    synthetic_lookalike_px: int | None = Field(
        None,
        ge=16,
        description="synthetic region: each look-alike patch's side, pixels (unset: "
        "768 at the default size, scaled with it)",
    )
    synthetic_lookalike_at: Annotated[tuple[tuple[Fraction, Fraction], ...] | None, NoDecode] = (
        Field(
            None,
            description="synthetic region: where the look-alike patches lie, each centre as "
            "east,south fractions of the side from the top-left corner, the first the source "
            "(e.g. '0.25,0.25 0.75,0.25'; unset: random cells, synthetic_lookalikes of them)",
        )
    )
    synthetic_fields: Literal["lattice", "voronoi"] = Field(
        "lattice",
        description="synthetic region: its fields as a lattice of rectangles (unchanged by a "
        "half turn) or as irregular Voronoi cells of the same mean size",
    )
    repeat: Annotated[tuple[int, int] | None, NoDecode] = Field(
        None,
        description="a tiles region repeated rows,cols times on a grid that many times larger, "
        "a many-valued truth known by construction (e.g. '2,2'; unset: the manifest's repeat, "
        "if any)",
    )
    repeat_dates: bool | None = Field(
        None,
        description="with repeat: each copy one date of the same split (copy k its date k, "
        "in every scene of it), alike without being equal (unset: the manifest's; false: exact "
        "copies)",
    )
    # 16 to 8 bits
    stretch: Literal["range", "percentile"] = "range"
    reflectance_low: float = 0.0
    reflectance_high: float = 0.3
    gamma: float = Field(1.0, gt=0)
    percentiles: Annotated[tuple[float, float], NoDecode] = (2.0, 98.0)
    # camera and sampling
    width: int = Field(224, ge=8, le=2048)
    height: int = Field(224, ge=8, le=2048)
    hfov_deg: float = HFOV_DEG
    altitude: Annotated[tuple[float, float], NoDecode] = Field(
        ALTITUDE_PRESETS["default"], description="min and max metres, or default/low/high/wide"
    )
    max_invalid: float = Field(
        0.0, ge=0, le=1, description="allowed fraction of no-data pixels per crop"
    )
    filter: Filter = Field(
        "ladder",
        description="render prefilter: ladder (the default: one tap from prefiltered rungs "
        "between the octaves, nearly exact at one warp a crop; its rungs cached beside the "
        "scene), exact (the reference: a box over each pixel's footprint, no moire, 16 taps a "
        "pixel) or fast (one bilinear warp per octave, aliases within an octave); rates and "
        "memory: benchmarks/render_bench.py",
    )
    # the training samples' looks (generator/render/looks.py, clouds.py): off by default
    augment: bool = Field(
        False,
        description="photometric augmentation of the training stream's crops, each sample's "
        "drawn from its seed from the augment_* ranges (evaluation sets never)",
    )
    augment_probability: float = _look("augment_probability")
    augment_brightness: Pair = _look("augment_brightness")
    augment_contrast: Pair = _look("augment_contrast")
    augment_gamma: Pair = _look("augment_gamma")
    augment_gamma_probability: float = _look("augment_gamma_probability")
    augment_channel_spread: float = _look("augment_channel_spread")
    augment_saturation: Pair = _look("augment_saturation")
    augment_haze: Pair = _look("augment_haze")
    augment_blur: Pair = _look("augment_blur")
    augment_blur_probability: float = _look("augment_blur_probability")
    augment_noise: Pair = _look("augment_noise")
    augment_noise_probability: float = _look("augment_noise_probability")
    augment_transfer: float = _look("augment_transfer")
    clouds: float = Field(
        0.0,
        ge=0,
        le=1,
        description="the chance a training sample is under synthetic clouds (0: none)",
    )
    clouds_cover: Pair = _look("clouds_cover")
    clouds_thickness: Pair = _look("clouds_thickness")
    clouds_sun_azimuth_deg: Pair = _look("clouds_sun_azimuth_deg")
    clouds_sun_elevation_deg: Pair = _look("clouds_sun_elevation_deg")
    clouds_height_m: Pair = _look("clouds_height_m")
    # which scenes train and test (the paper's setups)
    train_seasons: Annotated[tuple[Season, ...] | None, NoDecode] = None
    test_seasons: Annotated[tuple[Season, ...] | None, NoDecode] = None
    max_cloud_cover: float | None = Field(None, ge=0, le=100)
    split_seed: int | None = None
    # the stream
    seed: int = Field(0, ge=0, description="global seed; each replica derives its own stream")
    replica_id: str | None = Field(None, description="unset: host name, pid and a random nonce")
    batch_size: int = Field(64, ge=1, le=4096)
    stream_address: str = STREAM_ADDRESS
    stream_bind: bool = Field(False, description="bind instead of connecting (one generator)")
    send_hwm: int = Field(4, ge=1, description="batches queued before back-pressure blocks")
    sndbuf: int = Field(0, ge=0, description="kernel send buffer bytes; 0: OS default")
    max_batches: int | None = Field(
        None, ge=1, description="stop after this many (tests, benchmarks)"
    )
    log_interval_s: float = Field(10.0, gt=0)
    curve_keys: Path | None = Field(
        None,
        description="CURVE key folder (hinted-farm keys DIR: DIR/generator); unset: no encryption",
    )
    # the request/reply renderer
    reply_address: str | None = Field(
        REPLY_ADDRESS,
        description="bound; unset: off (below the stream port: ranks add 1 each)",
    )
    max_eval_count: int = Field(4096, ge=1, description="crops per render request, at most")
    max_reply_mib: int = Field(
        512, ge=1, description="largest render reply, MiB; a larger request gets an error reply"
    )
    # the REST preview
    serve_preview: bool = Field(
        False, description="with `run`: also serve the preview, /health shows the stream"
    )
    preview_host: str = "127.0.0.1"
    preview_port: int = Field(PREVIEW_PORT, ge=0, le=65535)
    preview_max_size: int = Field(1024, ge=8, le=4096, description="largest preview side, pixels")
    runs: Path | None = Field(
        None, description="viewer: a folder of runs whose predictions /viewer can draw"
    )
    localize_url: str | None = Field(
        None,
        max_length=2000,
        description="viewer: where hinted-locate serve answers (e.g. http://127.0.0.1:8001)",
    )
    preview_max_connections: int = Field(
        256,
        ge=1,
        description="open preview sockets, at most; at the limit a new one closes the "
        "longest-idle socket (idle sockets cannot deny anyone)",
    )
    preview_max_requests: int = Field(
        16, ge=1, description="preview requests in progress, at most (503 past it; /health aside)"
    )
    preview_max_per_client: int = Field(
        8,
        ge=1,
        description="preview requests at once from one client address (429 past it; raise it "
        "behind a reverse proxy, where every request has the proxy's address)",
    )
    preview_timeout_s: float = Field(
        10.0,
        gt=0,
        le=3600,
        description="a preview request's headers (and body) must arrive within this; idle "
        "keep-alive sockets close after 5 s",
    )

    @field_validator("altitude", mode="before")
    @classmethod
    def _preset(cls, v: Any) -> Any:
        if isinstance(v, str) and v.strip().lower() in ALTITUDE_PRESETS:
            return ALTITUDE_PRESETS[v.strip().lower()]
        if isinstance(v, list | tuple) and len(v) == 1 and str(v[0]).lower() in ALTITUDE_PRESETS:
            return ALTITUDE_PRESETS[str(v[0]).lower()]
        return listish(v)

    @field_validator(
        "percentiles", "train_seasons", "test_seasons", "repeat",
        *(n for n in LOOK_NAMES if LOOK_NAMES[n] in BOUNDS),
        mode="before",
    )  # fmt: skip
    @classmethod
    def _lists(cls, v: Any) -> Any:
        return listish(v)

    @field_validator("synthetic_lookalike_at", mode="before")
    @classmethod
    def _places(cls, v: Any) -> Any:
        # 'x,y x,y' (or ';' between the pairs) from the environment; JSON and lists pass
        if isinstance(v, str) and not v.strip().startswith("["):
            v = v.replace(";", " ").split()
        v = listish(v)
        if not isinstance(v, list | tuple):
            return v
        pairs = [listish(pair) for pair in v]  # flags give one 'x,y' (or '[x, y]') a pair
        for given, pair in zip(v, pairs, strict=True):
            if not isinstance(pair, list | tuple) or len(pair) != 2:
                raise ValueError(
                    f"each place is two numbers, east,south (e.g. 0.25,0.75), got {given!r}"
                )
        return pairs

    @field_validator("altitude")
    @classmethod
    def _ordered(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not 0 < v[0] <= v[1]:
            raise ValueError(f"altitude must be min and max metres with 0 < min <= max, got {v}")
        return v

    @property
    def augmentation(self) -> Augmentation | None:
        """The training samples' looks, from the augment_* and clouds_* settings (a bad range
        is named by its setting); None where both are off."""
        if not self.augment and self.clouds == 0:
            return None
        values = {a: getattr(self, n) for n, a in LOOK_NAMES.items()}
        return Augmentation(photometric=self.augment, **values)

    @field_validator(*(n for n in LOOK_NAMES if LOOK_NAMES[n] in BOUNDS))
    @classmethod
    def _within(cls, v: tuple[float, float], info: ValidationInfo) -> tuple[float, float]:
        return check_range(LOOK_NAMES[str(info.field_name)], v)

    @property
    def preview_limits(self) -> ServerLimits:
        """The preview server's bounds (protocols/serving.py)."""
        from protocols.serving import ServerLimits

        return ServerLimits(
            header_timeout_s=self.preview_timeout_s,
            body_timeout_s=self.preview_timeout_s,
            max_connections=self.preview_max_connections,
            max_requests=self.preview_max_requests,
            max_requests_per_client=self.preview_max_per_client,
            body_grace_s=min(5.0, self.preview_timeout_s),
        )

    @property
    def render(self) -> RenderContext:
        """What every part of the service renders with (one object, generator/render/context.py)."""
        return RenderContext(
            self.camera, self.altitude, self.max_invalid, self.filter, self.augmentation
        )

    @property
    def camera(self) -> Camera:
        return Camera(width=self.width, height=self.height, hfov_deg=self.hfov_deg)

    @property
    def conversion(self) -> Conversion:
        return Conversion(
            method=self.stretch,
            low=self.reflectance_low,
            high=self.reflectance_high,
            gamma=self.gamma,
            percentiles=self.percentiles,
        )

    @property
    def setup(self) -> Setup:
        return Setup(self.train_seasons, self.test_seasons, self.max_cloud_cover, self.split_seed)


# Which settings each command reads (its --help lists these only).
SOURCE_FIELDS = (
    "tiles", "region", "cache_dir", "synthetic_size", "synthetic_lookalikes",
    "synthetic_lookalike_px", "synthetic_lookalike_at", "synthetic_fields", "repeat",
    "repeat_dates", "stretch",
    "reflectance_low", "reflectance_high", "gamma", "percentiles", "train_seasons", "test_seasons",
    "max_cloud_cover", "split_seed",
)  # fmt: skip
CAMERA_FIELDS = ("width", "height", "hfov_deg", "altitude", "max_invalid", "filter")
LOOK_FIELDS = ("augment", *LOOK_NAMES)
STREAM_FIELDS = (
    "seed", "replica_id", "batch_size", "stream_address", "stream_bind", "send_hwm", "sndbuf",
    "max_batches", "log_interval_s", "curve_keys",
)  # fmt: skip
REPLY_FIELDS = ("reply_address", "max_eval_count", "max_reply_mib")
PREVIEW_FIELDS = (
    "serve_preview", "preview_host", "preview_port", "preview_max_size", "preview_max_connections",
    "preview_max_requests", "preview_max_per_client", "preview_timeout_s", "runs", "localize_url",
)  # fmt: skip
# what `hinted-generator run` (and `serve`) read: every part of the service
RUN_FIELDS = (
    *SOURCE_FIELDS, *CAMERA_FIELDS, *LOOK_FIELDS, *STREAM_FIELDS, *REPLY_FIELDS, *PREVIEW_FIELDS
)  # fmt: skip


def load_settings(config_file: Path | None = None, **flags: Any) -> GeneratorSettings:
    """Settings from the defaults, then ``config_file``, then the environment, then ``flags``;
    a bad value raises ``SettingsError`` (one line naming the setting)."""
    return load(GeneratorSettings, config_file, **flags)
