"""Wire frames between generators and trainers: headers and zero-copy encode/decode.

A batch frame is a ZeroMQ multipart message of three parts:

1. a JSON header (``BatchHeader``): protocol version, region, the sending
   replica's identity and sequence number, the camera, image shape and dtype,
   and per sample its scene id and seed;
2. one contiguous uint8 buffer of shape (N, H, W, 3), sent without copying;
3. the poses as a little-endian float64 array of shape (N, 4): x, y,
   altitude, yaw (the conventions of ``protocols.pose``). The pose travels
   here only: this array is the truth.

A render request (``RenderRequest``) is a single JSON part; its reply is a batch
frame, or an ``ErrorReply`` JSON part. An overview request (``OverviewRequest``)
asks for a scene's thumbnail; its reply is an ``OverviewHeader`` JSON part and
one uint8 (H, W, 3) buffer, whose corners are the scene's bounds. Nothing here touches a socket, and
nothing that crosses a socket is pickled. Decoding never trusts the sender:
every inconsistency raises ``FrameError`` with a reason a receiver can count.

Versions. Every frame says its protocol version, and that version is the lowest that can
carry what the frame holds: a batch whose samples carry a look or whose header carries an
augmentation (``protocols.looks``), and a render request for clouds, are version 5; a
batch whose samples carry modes (``SampleInfo.modes``) and nothing of 5 is version 4;
every other frame version 3. So:

- a reader accepts every version from ``OLDEST_VERSION`` (3) to its own
  (``PROTOCOL_VERSION``, 5): a newer reader reads an older sender's frames;
- a frame of a newer version than the reader's is refused as ``wrong-version`` in one
  line saying that the sender is newer (upgrade the reader); one older than
  ``OLDEST_VERSION``, that the sender is older (upgrade the sender). A reader of version
  3 (before 4 existed) refuses anything but 3 in its own line, "frame has protocol version
  4, this side speaks 3": a newer generator still feeds it one-valued batches, and a
  many-valued batch is refused by version, not as an unknown key;
- a frame that holds what its version cannot carry (modes in a version-3 batch, a look in
  a version-4 one) is refused as ``bad-header``.

``tests/test_frames.py`` holds both directions, the old reader taken from git history.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import numpy as np
import numpy.typing as npt
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    TypeAdapter,
    ValidationError,
    model_serializer,
    model_validator,
)

from protocols.looks import Augmentation, Look
from protocols.pose import (
    POSE_FIELDS,
    PROTOCOL_VERSION,
    Bounds,
    Camera,
    Pose,
    SceneDescriptor,
    Split,
)

OLDEST_VERSION: Literal[3] = 3
"""The oldest protocol version a reader of this release accepts."""
Version = Literal[3, 4, 5]
MODES_VERSION: Literal[4] = 4
"""The version a batch needs once a sample carries modes."""
LOOKS_VERSION: Literal[5] = 5
"""The version a frame needs once it carries a look, an augmentation or clouds."""
POSE_DTYPE = np.dtype("<f8")
Buffer = bytes | bytearray | memoryview | Any  # anything with the buffer protocol (zmq.Frame too)


class FrameError(ValueError):
    """A frame that cannot be accepted. ``reason`` is a short, countable category."""

    def __init__(self, reason: str, detail: str) -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}")


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class SampleInfo(_Model):
    """Where a sample came from; its pose is the matching row of the pose array."""

    scene_id: str
    seed: int = Field(ge=0, description="reproduces this sample: scene choice and pose")
    modes: tuple[tuple[float, float], ...] = Field(
        (),
        description="(x, y) of every pose that gives this image (a look-alike place's copies, "
        "its own among them); empty: only its own",
    )
    look: Look | None = Field(
        None, description="how the crop was made to look (augmentation, clouds); unset: as is"
    )

    @model_serializer(mode="wrap")
    def _no_empty_fields(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        """A one-valued, unaugmented sample's header entry stays {scene_id, seed}: what
        readers from before modes and looks existed accept (their SampleInfo forbids unknown
        keys)."""
        out: dict[str, Any] = handler(self)
        if not self.modes:
            out.pop("modes", None)
        if self.look is None:
            out.pop("look", None)
        return out


class BatchHeader(_Model):
    version: Version = Field(
        OLDEST_VERSION,
        description="the lowest that carries the header: 5 where it has an augmentation or a "
        "sample a look, 4 where a sample has modes, else 3 (set from the samples when not "
        "given)",
    )
    kind: Literal["batch"] = "batch"
    region: str
    replica: str = Field(description="the sending stream's identity: unique per replica start")
    stream_seed: int = Field(
        0, ge=0, description="the global seed the replica's stream derives from"
    )
    sequence: int = Field(ge=0, description="batch number within this replica's stream")
    batch_size: int = Field(ge=1)
    camera: Camera = Field(description="the camera that took every image: footprints follow")
    crs: str | None = Field(
        None, max_length=2000, description="the CRS of the poses' x and y (the region's)"
    )
    image_shape: tuple[int, int, int, int]
    image_dtype: Literal["uint8"] = "uint8"
    pose_fields: tuple[str, str, str, str] = POSE_FIELDS
    samples: tuple[SampleInfo, ...]
    request_id: str | None = Field(None, description="set on the reply to a render request")
    augmentation: Augmentation | None = Field(
        None, description="what the sending replica draws its samples' looks from; unset: none"
    )

    @model_validator(mode="before")
    @classmethod
    def _lowest_version(cls, data: Any) -> Any:
        """A header built without a version gets the lowest that carries it."""
        if isinstance(data, dict) and "version" not in data:
            samples = data.get("samples") or ()
            many = any(_field_of(s, "modes") for s in samples)
            looks = data.get("augmentation") is not None or any(
                _field_of(s, "look") for s in samples
            )
            version = LOOKS_VERSION if looks else MODES_VERSION if many else OLDEST_VERSION
            data = {**data, "version": version}
        return data

    @model_serializer(mode="wrap")
    def _no_empty_augmentation(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        out: dict[str, Any] = handler(self)  # an older reader's header has no such key
        if self.augmentation is None:
            out.pop("augmentation", None)
        return out

    @model_validator(mode="after")
    def _consistent(self) -> BatchHeader:
        if self.version < MODES_VERSION and any(s.modes for s in self.samples):
            raise ValueError(
                f"samples carry modes in a version {self.version} header; modes need protocol "
                f"version {MODES_VERSION}"
            )
        if self.version < LOOKS_VERSION and (
            self.augmentation is not None or any(s.look for s in self.samples)
        ):
            raise ValueError(
                f"a version {self.version} header carries looks or an augmentation; they need "
                f"protocol version {LOOKS_VERSION}"
            )
        n, h, w, c = self.image_shape
        if n != self.batch_size or len(self.samples) != self.batch_size:
            raise ValueError(
                f"batch_size {self.batch_size}, image_shape {self.image_shape} and "
                f"{len(self.samples)} samples disagree"
            )
        if c != 3 or h < 1 or w < 1:
            raise ValueError(f"image_shape must be (N, H, W, 3), got {self.image_shape}")
        if (h, w) != (self.camera.height, self.camera.width):
            raise ValueError(
                f"image_shape {self.image_shape} is not the camera's "
                f"{self.camera.height} x {self.camera.width}"
            )
        if self.pose_fields != POSE_FIELDS:
            raise ValueError(f"pose_fields must be {POSE_FIELDS}, got {self.pose_fields}")
        return self


class RenderRequest(_Model):
    """Render explicit poses on one scene, or ``count`` poses drawn from ``seed`` on a split."""

    version: Version = OLDEST_VERSION  # the lowest that carries it (the module's docstring)
    kind: Literal["render"] = "render"
    request_id: str = ""
    scene_id: str | None = None
    poses: tuple[Pose, ...] | None = None
    seed: int | None = Field(None, ge=0)
    count: int | None = Field(None, ge=1, le=4096)
    split: Split = Split.test
    camera: Camera | None = None
    clouds: tuple[float, float] | None = Field(
        None,
        description="every crop under clouds of a cover drawn from this range (fractions, "
        "e.g. (0, 0.1)); unset: as the scenes are",
    )

    @model_validator(mode="before")
    @classmethod
    def _lowest_version(cls, data: Any) -> Any:
        if isinstance(data, dict) and "version" not in data and data.get("clouds") is not None:
            data = {**data, "version": LOOKS_VERSION}
        return data

    @model_serializer(mode="wrap")
    def _no_empty_clouds(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        out: dict[str, Any] = handler(self)
        if self.clouds is None:
            out.pop("clouds", None)
        return out

    @model_validator(mode="after")
    def _one_way(self) -> RenderRequest:
        if self.clouds is not None:
            low, high = self.clouds
            if not 0 <= low <= high <= 1:
                raise ValueError(
                    f"clouds must be a cover range 0 <= low <= high <= 1, got {self.clouds}"
                )
            if self.poses is not None:
                raise ValueError("clouds are for a drawn set (seed and count), not explicit poses")
            if self.version < LOOKS_VERSION:
                raise ValueError(
                    f"clouds need protocol version {LOOKS_VERSION}, got {self.version}"
                )
        explicit = self.poses is not None
        drawn = self.seed is not None or self.count is not None
        if explicit == drawn:
            raise ValueError("give either scene_id and poses, or seed and count")
        if explicit and (self.scene_id is None or not self.poses):
            raise ValueError("explicit poses need a scene_id and at least one pose")
        if drawn and (self.seed is None or self.count is None):
            raise ValueError("a drawn evaluation set needs both seed and count")
        return self


class OverviewRequest(_Model):
    """A scene's thumbnail (the largest side ``max_side`` pixels), to draw footprints on."""

    version: Version = OLDEST_VERSION
    kind: Literal["overview"] = "overview"
    request_id: str = ""
    scene_id: str = Field(min_length=1)
    max_side: int = Field(512, ge=8, le=4096)


class OverviewHeader(_Model):
    """The reply to an ``OverviewRequest``: the image's corners are the scene's bounds."""

    version: Version = OLDEST_VERSION
    kind: Literal["overview-reply"] = "overview-reply"
    request_id: str = ""
    scene: SceneDescriptor
    image_shape: tuple[int, int, int]

    @model_validator(mode="after")
    def _rgb(self) -> OverviewHeader:
        h, w, c = self.image_shape
        if c != 3 or h < 1 or w < 1:
            raise ValueError(f"image_shape must be (H, W, 3), got {self.image_shape}")
        return self

    @property
    def bounds(self) -> Bounds:
        return self.scene.bounds


class ErrorReply(_Model):
    version: Version = OLDEST_VERSION
    kind: Literal["error"] = "error"
    request_id: str = ""
    reason: str
    message: str


def _field_of(sample: Any, name: str) -> Any:
    """A sample's field, whether it is a SampleInfo or the dict it is built from."""
    if isinstance(sample, SampleInfo):
        return getattr(sample, name)
    return sample.get(name) if isinstance(sample, dict) else None


Request = RenderRequest | OverviewRequest
_HEADER = TypeAdapter(BatchHeader)
_REQUEST: TypeAdapter[Request] = TypeAdapter(
    Annotated[RenderRequest | OverviewRequest, Field(discriminator="kind")]
)
_OVERVIEW = TypeAdapter(OverviewHeader)
_ERROR = TypeAdapter(ErrorReply)


@dataclass(frozen=True)
class Batch:
    """A decoded batch: ``images`` and ``poses`` are views of the received buffers, not copies."""

    header: BatchHeader
    images: npt.NDArray[np.uint8]  # (N, H, W, 3)
    poses: npt.NDArray[np.float64]  # (N, 4): x, y, altitude, yaw


@dataclass(frozen=True)
class Overview:
    """A decoded overview: ``image`` (H, W, 3) spans ``header.scene.bounds``."""

    header: OverviewHeader
    image: npt.NDArray[np.uint8]


def encode_batch(
    header: BatchHeader, images: npt.NDArray[np.uint8], poses: npt.NDArray[np.float64]
) -> list[bytes | memoryview]:
    """The three parts of a batch frame; the image part is a view of ``images``, not a copy."""
    if images.dtype != np.uint8 or images.shape != header.image_shape:
        raise ValueError(
            f"images must be uint8 {header.image_shape}, got {images.dtype} {images.shape}"
        )
    if not images.flags.c_contiguous:
        raise ValueError(
            "images must be one C-contiguous buffer (render into a preallocated batch)"
        )
    poses = np.ascontiguousarray(poses, dtype=POSE_DTYPE)
    if poses.shape != (header.batch_size, 4):
        raise ValueError(f"poses must have shape ({header.batch_size}, 4), got {poses.shape}")
    return [
        header.model_dump_json().encode(),
        images.data.cast("B"),
        poses.data.cast("B"),
    ]


MAX_HEADER_BYTES = 4 * 1024 * 1024
"""A header larger than this is refused before it is parsed (4,096 samples need ~200 KiB)."""


def _version_of(raw: bytes) -> tuple[object, object]:
    if len(raw) > MAX_HEADER_BYTES:
        raise FrameError("bad-header", f"header of {len(raw)} bytes, above {MAX_HEADER_BYTES}")
    try:
        doc = json.loads(raw)
    except (ValueError, RecursionError) as e:
        # ValueError: not UTF-8, not JSON, or an integer of more digits than Python converts;
        # RecursionError: nesting deeper than the parser's stack
        raise FrameError(
            "bad-json", f"header is not JSON ({type(e).__name__}: {str(e)[:200]})"
        ) from None
    if not isinstance(doc, dict):
        raise FrameError("bad-header", "header is not a JSON object")
    return doc.get("version"), doc.get("kind")


def _checked_kind(raw: bytes) -> object:
    """The frame's kind, once its protocol version is known to be ours."""
    version, kind = _version_of(raw)
    if isinstance(version, int) and not isinstance(version, bool):
        if version > PROTOCOL_VERSION:
            raise FrameError(
                "wrong-version",
                f"frame has protocol version {version}, newer than this side's (it reads "
                f"{OLDEST_VERSION} to {PROTOCOL_VERSION}): the sender runs a newer release; "
                "upgrade this side to it",
            )
        if version >= OLDEST_VERSION:
            return kind
        raise FrameError(
            "wrong-version",
            f"frame has protocol version {version}, older than this side reads ({OLDEST_VERSION}"
            f" to {PROTOCOL_VERSION}): the sender runs an older release; upgrade it",
        )
    raise FrameError(
        "wrong-version",
        f"frame has protocol version {version!r}, not a version number; this side reads "
        f"{OLDEST_VERSION} to {PROTOCOL_VERSION}",
    )


def decode_batch(parts: Sequence[Buffer]) -> Batch:
    """Check and decode a batch frame; arrays are read-only views of the parts' buffers."""
    if len(parts) != 3:
        raise FrameError("bad-parts", f"a batch frame has 3 parts, got {len(parts)}")
    raw = bytes(memoryview(parts[0]))
    kind = _checked_kind(raw)
    if kind == "error":
        raise FrameError("not-a-batch", "got an error reply where a batch was expected")
    try:
        header = _HEADER.validate_json(raw)
    except (ValidationError, ValueError, RecursionError) as e:
        raise FrameError("bad-header", _short(e)) from None
    n, h, w, c = header.image_shape
    img_buf, pose_buf = memoryview(parts[1]), memoryview(parts[2])
    if img_buf.nbytes != n * h * w * c:
        raise FrameError(
            "bad-size", f"image part has {img_buf.nbytes} bytes, header says {n}x{h}x{w}x{c}"
        )
    if pose_buf.nbytes != n * 4 * POSE_DTYPE.itemsize:
        raise FrameError(
            "bad-size", f"pose part has {pose_buf.nbytes} bytes, expected {n} x 4 float64"
        )
    images = np.frombuffer(img_buf, dtype=np.uint8).reshape(n, h, w, c)
    poses = np.frombuffer(pose_buf, dtype=POSE_DTYPE).reshape(n, 4)
    if not np.isfinite(poses).all():
        raise FrameError("bad-poses", "pose array holds NaN or infinity")
    if not (poses[:, 2] > 0).all():
        raise FrameError("bad-poses", "pose array holds an altitude that is not above ground")
    return Batch(header, images, poses)


def encode_request(request: Request) -> list[bytes]:
    return [request.model_dump_json().encode()]


def decode_request(parts: Sequence[Buffer]) -> Request:
    if len(parts) != 1:
        raise FrameError("bad-parts", f"a render request has 1 part, got {len(parts)}")
    raw = bytes(memoryview(parts[0]))
    _checked_kind(raw)
    try:
        return _REQUEST.validate_json(raw)
    except (ValidationError, ValueError, RecursionError) as e:
        raise FrameError("bad-request", _short(e)) from None


def encode_overview(
    header: OverviewHeader, image: npt.NDArray[np.uint8]
) -> list[bytes | memoryview]:
    """The two parts of an overview reply; the image part is a view, not a copy."""
    image = np.ascontiguousarray(image)
    if image.dtype != np.uint8 or image.shape != header.image_shape:
        raise ValueError(
            f"image must be uint8 {header.image_shape}, got {image.dtype} {image.shape}"
        )
    return [header.model_dump_json().encode(), image.data.cast("B")]


def decode_overview(parts: Sequence[Buffer]) -> Overview:
    """An overview reply: the thumbnail, or ``RemoteError`` carrying the server's message."""
    if len(parts) == 1:
        _raise_remote(bytes(memoryview(parts[0])))
    if len(parts) != 2:
        raise FrameError("bad-parts", f"an overview reply has 2 parts, got {len(parts)}")
    raw = bytes(memoryview(parts[0]))
    _checked_kind(raw)
    try:
        header = _OVERVIEW.validate_json(raw)
    except (ValidationError, ValueError, RecursionError) as e:
        raise FrameError("bad-header", _short(e)) from None
    h, w, c = header.image_shape
    buf = memoryview(parts[1])
    if buf.nbytes != h * w * c:
        raise FrameError("bad-size", f"image part has {buf.nbytes} bytes, header says {h}x{w}x{c}")
    return Overview(header, np.frombuffer(buf, dtype=np.uint8).reshape(h, w, c))


def encode_error(reason: str, message: str, request_id: str = "") -> list[bytes]:
    return [
        ErrorReply(reason=reason, message=message, request_id=request_id).model_dump_json().encode()
    ]


class RemoteError(RuntimeError):
    """The other side answered a request with an error."""

    def __init__(self, reply: ErrorReply) -> None:
        self.reply = reply
        super().__init__(f"{reply.reason}: {reply.message}")


def _raise_remote(raw: bytes) -> None:
    if _checked_kind(raw) == "error":
        try:
            reply = _ERROR.validate_json(raw)
        except (ValidationError, ValueError, RecursionError) as e:
            raise FrameError("bad-header", _short(e)) from None
        raise RemoteError(reply)


def decode_reply(parts: Sequence[Buffer]) -> Batch:
    """A render reply: the batch, or ``RemoteError`` carrying the server's message."""
    if len(parts) == 1:
        _raise_remote(bytes(memoryview(parts[0])))
    return decode_batch(parts)


def first_error(e: ValidationError, whole: str = "frame") -> str:
    """A validation error in one line: where the first problem is, what it is, how many more
    (``whole`` names the place when the problem is the document itself)."""
    errs = e.errors()
    first = errs[0]
    where = ".".join(str(p) for p in first.get("loc", ())) or whole
    more = f" (and {len(errs) - 1} more)" if len(errs) > 1 else ""
    return f"{where}: {first.get('msg')}{more}"


def _short(e: Exception) -> str:
    if not isinstance(e, ValidationError):
        return f"{type(e).__name__}: {str(e)[:200]}"
    return first_error(e)
