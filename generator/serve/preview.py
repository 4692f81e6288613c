"""The REST preview (FastAPI): scenes, crops for any pose, and footprints on an overview.

Only this module knows HTTP: library errors map to status codes in one table, and the
OpenAPI document tells the truth (response models built on ``protocols.SceneDescriptor``,
every error status and body, the ``X-Pose-*`` headers; the tests run schemathesis on it).
Scene ids are looked up among the loaded scenes; none reaches the file system.
"""

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import cv2
import numpy as np
import numpy.typing as npt
from fastapi import APIRouter, Depends, FastAPI, Query, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field
from starlette.datastructures import QueryParams
from starlette.exceptions import HTTPException as StarletteHTTPException

from generator.errors import (
    FootprintOutsideSceneError,
    FootprintTooLargeError,
    GeneratorError,
    NoValidPoseError,
    PoseError,
    RunDataError,
    UnknownRunError,
    UnknownSceneError,
)
from generator.render.camera import PoseSampler, half_extent, max_altitude
from generator.render.context import RenderContext
from generator.render.looks import LookPainter, draw_clouds, draw_look, look_rng
from generator.render.renderer import Renderer
from generator.render.renderer import overview as overview_image
from generator.render.rungs import limit_rungs
from generator.scenes.cache import PreparedScene
from generator.scenes.regions import Region
from generator.serve.viewer import add_viewer
from protocols import Augmentation, Bounds, Camera, Look, Pose, SceneDescriptor, footprint_corners
from protocols.serving import (
    ASGIApp,
    Receive,
    RequestLimits,
    Scope,
    Send,
    ServerLimits,
    document_limits,
)

log = logging.getLogger("hinted.api")

DEFAULT_STATUS_CODES: dict[type[Exception], int] = {
    UnknownSceneError: 404,
    UnknownRunError: 404,
    RunDataError: 409,  # the run's file is damaged: its state, not a server fault
    FootprintOutsideSceneError: 422,
    FootprintTooLargeError: 422,
    NoValidPoseError: 422,
    PoseError: 422,
    ValueError: 422,
    GeneratorError: 500,
}
PNG = "image/png"
MIN_ALTITUDE = 1.0  # metres: the lowest altitude a preview or footprint is drawn from


class ErrorBody(BaseModel):
    """A refused request (404) or a server error (500)."""

    detail: str
    error: str = Field(description="the error's kind, e.g. UnknownSceneError")


class ValidationItem(BaseModel):
    loc: list[str | int]
    msg: str
    type: str


class ValidationBody(BaseModel):
    """Why a request's values cannot be served (422): FastAPI's own shape, for every 422."""

    detail: list[ValidationItem]


class ValidPoses(BaseModel):
    altitude: tuple[float, float] = Field(description="metres above ground, min and max")
    max_altitude: float = Field(description="the highest altitude whose footprint fits")
    x_any_yaw: tuple[float, float] = Field(description="easting range valid at any yaw")
    y_any_yaw: tuple[float, float] = Field(description="northing range valid at any yaw")
    yaw: tuple[float, float]
    note: str


class SceneInfo(SceneDescriptor):
    """A scene's descriptor and the poses it can be viewed from."""

    valid_poses: ValidPoses


class Health(BaseModel):
    model_config = ConfigDict(extra="allow")  # the stream's live figures, where it runs

    status: str = Field(description="ok, or stopped (with 503) once a serving thread stopped")
    region: str
    scenes: int


POSE_HEADERS: dict[str, Any] = {
    "X-Scene": {"description": "the scene id", "schema": {"type": "string"}},
    **{
        f"X-Pose-{k}": {"description": d, "schema": {"type": "string"}}
        for k, d in (
            ("X", "easting of the nadir point, metres, scene CRS"),
            ("Y", "northing of the nadir point, metres, scene CRS"),
            ("Altitude", "metres above ground"),
            ("Yaw", "heading, radians, clockwise from grid north"),
            ("Yaw-Deg", "heading, degrees"),
        )
    },
}
# the crops' own: what look was drawn, where one was asked for (augment, clouds)
CROP_HEADERS: dict[str, Any] = {
    **POSE_HEADERS,
    "X-Look": {
        "description": "the look drawn for the crop (JSON: protocols.looks.Look, its "
        "non-default fields), where augment or clouds asked for one",
        "schema": {"type": "string"},
    },
}
ERRORS: dict[int | str, dict[str, object]] = {
    404: {"model": ErrorBody, "description": "no such scene"},
    422: {"model": ValidationBody, "description": "values that cannot be served"},
    500: {"model": ErrorBody, "description": "a server error (logged with its traceback)"},
}


def _png_response(headers: dict[str, Any] | None = None) -> dict[int | str, dict[str, object]]:
    ok: dict[str, object] = {"content": {PNG: {}}, "description": "a PNG"}
    if headers:
        ok["headers"] = headers
    return {200: ok, **ERRORS}


# zlib's fastest level, and every row filtered with SUB (each byte less the pixel to its
# left) rather than a filter chosen row by row: the encoding is most of a preview request's
# own time, and this is the fastest choice that keeps the file about as small
# (benchmarks/preview_bench.py; an OpenCV without the filter setting chooses its own)
_PNG_FLAGS = [cv2.IMWRITE_PNG_COMPRESSION, 1]
if hasattr(cv2, "IMWRITE_PNG_FILTER"):
    _PNG_FLAGS += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]


def _png(rgb: npt.NDArray[np.uint8]) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), _PNG_FLAGS)
    if not ok:
        raise GeneratorError("PNG encoding failed")
    return bytes(buf)


def _pose_headers(scene: str, pose: Pose) -> dict[str, str]:
    return {
        "X-Scene": scene,
        "X-Pose-X": f"{pose.x:.3f}",
        "X-Pose-Y": f"{pose.y:.3f}",
        "X-Pose-Altitude": f"{pose.altitude:.3f}",
        "X-Pose-Yaw": f"{pose.yaw:.6f}",
        "X-Pose-Yaw-Deg": f"{math.degrees(pose.yaw):.3f}",
    }


def add_error_handlers(app: FastAPI) -> None:
    """Library errors to status codes (``DEFAULT_STATUS_CODES``), every 422 in FastAPI's shape,
    Starlette's own refusals and anything unforeseen in the app's error body."""
    for exc, code in DEFAULT_STATUS_CODES.items():

        def handler(request: Request, e: Exception, code: int = code) -> JSONResponse:
            if code == 422:  # one shape for every 422, FastAPI's
                item = {"loc": ["query"], "msg": str(e), "type": type(e).__name__}
                return JSONResponse(status_code=code, content={"detail": [item]})
            if code >= 500:
                log.error("%s %s failed", request.method, request.url.path, exc_info=e)
            return JSONResponse(
                status_code=code, content={"detail": str(e), "error": type(e).__name__}
            )

        app.add_exception_handler(exc, handler)

    @app.exception_handler(StarletteHTTPException)
    def http_error(request: Request, e: StarletteHTTPException) -> JSONResponse:
        """Starlette's own refusals (no such route, a wrong method) in the app's error shape."""
        kind = {404: "NotFound", 405: "MethodNotAllowed"}.get(e.status_code, "HTTPException")
        return JSONResponse(
            status_code=e.status_code,
            content={"detail": str(e.detail), "error": kind},
            headers=getattr(e, "headers", None),
        )

    @app.exception_handler(Exception)
    def server_error(request: Request, e: Exception) -> JSONResponse:
        log.error("%s %s failed", request.method, request.url.path, exc_info=e)
        return JSONResponse(
            status_code=500, content={"detail": "internal server error", "error": type(e).__name__}
        )


class SeededPreview:
    """``/preview?seed=N``, the older spelling of ``/preview/random?seed=N``, as a pure ASGI
    middleware: Starlette's ``BaseHTTPMiddleware`` (``app.middleware("http")``) passes every
    response of every route through a task and a memory stream, a cost on each request that
    benchmarks/preview_bench.py (``--baseline``) measured."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["path"] == "/preview":
            q = QueryParams(scope.get("query_string", b""))
            if "seed" in q:
                if any(k in q for k in ("x", "y", "altitude")):
                    item = {"loc": ["query", "seed"], "msg": "give either x, y and altitude (and "
                            "yaw), or a seed (GET /preview/random)", "type": "value_error"}  # fmt: skip
                    await JSONResponse(status_code=422, content={"detail": [item]})(
                        scope, receive, send
                    )
                    return
                scope = {**scope, "path": "/preview/random"}
        await self.app(scope, receive, send)


# below a metre a crop is one scene pixel blown up (and 5e-324 m is no altitude at all)
Altitude = Annotated[float, Query(ge=MIN_ALTITUDE, description="metres above ground")]
Fov = Annotated[float, Query(ge=1, le=170, description="degrees")]


@dataclass(frozen=True)
class LookQuery:
    """What a preview crop is made to look like: what training sees (``augment``) and the
    synthetic clouds of a cover (``clouds``), drawn from ``look_seed``."""

    augment: bool = False
    clouds: float | None = None
    look_seed: int = 0

    def look(self, aug: Augmentation, others: list[str]) -> Look | None:
        """The look, from the service's augmentation ranges (``aug``); None: the scene as is."""
        if not self.augment and self.clouds is None:
            return None
        drawn = aug.model_copy(update={"photometric": self.augment, "cloud_probability": 0.0})
        look = draw_look(drawn, self.look_seed, others) or Look()
        if self.clouds is not None:
            layer = draw_clouds(aug, look_rng(self.look_seed, 2).random(5).tolist())
            look = look.model_copy(
                update={"clouds": layer.model_copy(update={"cover": self.clouds})}
            )
        return look


def look_query(
    augment: Annotated[
        bool,
        Query(
            description="photometric augmentation as the training stream draws it (the "
            "generator's augment_* ranges)"
        ),
    ] = False,
    clouds: Annotated[
        float | None,
        Query(ge=0, le=1, description="synthetic clouds over this fraction of the crop"),
    ] = None,
    look_seed: Annotated[
        int, Query(ge=0, le=2**63 - 1, description="draws the look and the clouds")
    ] = 0,
) -> LookQuery:
    """A look from its query parameters (a FastAPI dependency); X-Look says what was drawn."""
    return LookQuery(augment=augment, clouds=clouds, look_seed=look_seed)  # fmt: skip


def pose_query(
    x: Annotated[float, Query(description="easting, metres, scene CRS")],
    y: Annotated[float, Query(description="northing, metres, scene CRS")],
    altitude: Altitude,
    yaw: Annotated[float, Query(description="radians, clockwise from grid north")] = 0.0,
) -> Pose:
    """A pose from its query parameters (a FastAPI dependency)."""
    return Pose(x=x, y=y, altitude=altitude, yaw=yaw)


@dataclass(frozen=True)
class FootprintQuery:
    """An overview's footprint: any of x, y and altitude given draws one; the others default
    to the scene's centre and the middle of the altitude range."""

    x: float | None
    y: float | None
    altitude: float | None
    yaw: float

    def pose(self, bounds: Bounds, altitude_range: tuple[float, float]) -> Pose | None:
        if self.x is None and self.y is None and self.altitude is None:
            return None
        return Pose(
            x=(bounds.left + bounds.right) / 2 if self.x is None else self.x,
            y=(bounds.bottom + bounds.top) / 2 if self.y is None else self.y,
            altitude=sum(altitude_range) / 2 if self.altitude is None else self.altitude,
            yaw=self.yaw,
        )


def footprint_query(
    x: Annotated[
        float | None, Query(description="footprint: easting (default: the scene's centre)")
    ] = None,
    y: Annotated[
        float | None, Query(description="footprint: northing (default: the centre)")
    ] = None,
    altitude: Annotated[
        float | None, Query(ge=MIN_ALTITUDE, description="footprint: metres (default: mid-range)")
    ] = None,
    yaw: Annotated[float, Query(description="footprint: radians, clockwise from grid north")] = 0.0,
) -> FootprintQuery:
    """An overview's optional footprint pose from its query parameters (a FastAPI dependency)."""
    return FootprintQuery(x=x, y=y, altitude=altitude, yaw=yaw)


def camera_query(camera: Camera, max_size: int) -> Callable[..., Camera]:
    """A dependency that reads a camera from ``width``, ``height`` and ``hfov_deg``, each
    defaulting to ``camera``'s, sides up to ``max_size``."""
    Size = Annotated[int, Query(ge=8, le=max_size, description=f"pixels, at most {max_size}")]

    def query(
        width: Size = camera.width, height: Size = camera.height, hfov_deg: Fov = camera.hfov_deg
    ) -> Camera:
        return Camera(width=width, height=height, hfov_deg=hfov_deg)

    return query


@dataclass
class Preview:
    """What every route of the preview reads: the region, its scenes by id, what it renders
    with and the largest side it draws."""

    region: Region
    render: RenderContext
    max_size: int

    def __post_init__(self) -> None:
        self.scenes = {s.id: s for s in self.region.scenes}

    def scene(self, scene_id: str) -> PreparedScene:
        scene = self.scenes.get(scene_id)
        if scene is None:
            raise UnknownSceneError(f"no scene {scene_id!r}; see GET /scenes for the ids")
        return scene

    def scene_info(self, scene_id: str) -> SceneInfo:
        scene = self.scene(scene_id)
        d, camera = scene.descriptor, self.render.camera
        low, high = self.render.altitude_range
        top = min(high, max_altitude(camera, scene.grid))
        ex, ey = half_extent(camera, top, math.pi / 4)  # the widest rotated footprint
        return SceneInfo(
            **d.model_dump(),
            valid_poses=ValidPoses(
                altitude=(low, top),
                max_altitude=max_altitude(camera, scene.grid),
                x_any_yaw=(d.bounds.left + ex, d.bounds.right - ex),
                y_any_yaw=(d.bounds.bottom + ey, d.bounds.top - ey),
                yaw=(-math.pi, math.pi),
                note="x and y ranges hold for any yaw at the top altitude; no-data pixels may narrow them",
            ),
        )

    def crop(
        self, scene_id: str, pose: Pose, cam: Camera, looks: LookQuery | None = None
    ) -> Response:
        scene = self.scene(scene_id)
        img = Renderer(scene, self.render.with_camera(cam)).render(
            pose, max_invalid=self.render.max_invalid
        )
        headers = _pose_headers(scene_id, pose)
        if looks is not None:
            # another date of the scene's split may lend its colours, as in training
            others = [s.id for s in self.region.scenes if s.id != scene_id and
                      s.descriptor.split == scene.descriptor.split]  # fmt: skip
            look = looks.look(self.render.augmentation or Augmentation(), others)
            if look is not None:
                LookPainter(self.scenes, cam).apply(img, look, pose, scene_id, looks.look_seed)
                headers["X-Look"] = look.model_dump_json(exclude_defaults=True)
        return Response(_png(img), media_type=PNG, headers=headers)


def health_routes(
    view: Preview, health: Callable[[], dict[str, object]] | None = None
) -> APIRouter:
    """``/health``, with the live figures ``health`` gives (the stream's)."""
    router = APIRouter()

    @router.get(
        "/health",
        response_model=Health,
        responses={503: {"model": Health, "description": "a serving thread has stopped"}},
    )
    def get_health() -> JSONResponse:
        live = health() if health else {}
        stopped = live.get("stopped") or {}
        body = {
            "status": "stopped" if stopped else "ok",
            "region": view.region.name,
            "scenes": len(view.scenes),
            **live,
        }
        # the compose healthcheck sees a dead thread, not a process that merely still runs
        return JSONResponse(body, status_code=503 if stopped else 200)

    return router


def scene_routes(view: Preview) -> APIRouter:
    """The scenes, and each scene's overview with a pose's footprint drawn."""
    router = APIRouter()

    @router.get("/scenes", response_model=list[SceneInfo])
    def get_scenes() -> list[SceneInfo]:
        return [view.scene_info(s) for s in view.scenes]

    @router.get("/scenes/{scene_id}", response_model=SceneInfo, responses={404: ERRORS[404]})
    def get_scene(scene_id: str) -> SceneInfo:
        return view.scene_info(scene_id)

    @router.get(
        "/scenes/{scene_id}/overview",
        responses=_png_response(POSE_HEADERS),
        response_class=Response,
    )
    def overview(
        scene_id: str,
        footprint: Annotated[FootprintQuery, Depends(footprint_query)],
        size: Annotated[int, Query(ge=64, le=view.max_size)] = 512,
    ) -> Response:
        """The scene, with the footprint of a pose drawn (its heading edge yellow) when any of
        x, y and altitude is given (the others default to the scene's centre and the middle of
        the altitude range; the X-Pose-* headers then say the pose)."""
        scene = view.scene(scene_id)
        d = scene.descriptor
        img = overview_image(scene, size)
        headers = {"X-Scene": scene_id}
        pose = footprint.pose(d.bounds, view.render.altitude_range)
        if pose is not None:
            img = _draw_footprint(img, d, footprint_corners(pose, view.render.camera))
            headers.update(_pose_headers(scene_id, pose))
        return Response(_png(img), media_type=PNG, headers=headers)

    return router


def _draw_footprint(
    img: npt.NDArray[np.uint8], d: SceneDescriptor, corners: npt.NDArray[np.float64]
) -> npt.NDArray[np.uint8]:
    """The footprint's outline on an overview of the scene, its top (heading) edge yellow."""
    px = (corners[:, 0] - d.bounds.left) / d.pixel_size * img.shape[1] / d.width
    py = (d.bounds.top - corners[:, 1]) / d.pixel_size * img.shape[0] / d.height
    # far-off poses draw off the image; clip before OpenCV's fixed-point conversion
    pts = np.round(np.clip(np.stack([px, py], axis=1), -1e5, 1e5) * 16).astype(np.int32)
    img = np.ascontiguousarray(img)
    cv2.polylines(img, [pts], True, (255, 40, 40), 2, cv2.LINE_AA, shift=4)
    cv2.line(img, tuple(pts[0]), tuple(pts[1]), (255, 230, 0), 2, cv2.LINE_AA, shift=4)
    return img


def crop_routes(view: Preview) -> APIRouter:
    """Crops: at a given pose, or at a valid pose drawn from a seed."""
    router = APIRouter()
    region, render = view.region, view.render
    LensQuery = Annotated[Camera, Depends(camera_query(render.camera, view.max_size))]
    PoseQuery = Annotated[Pose, Depends(pose_query)]
    Looks = Annotated[LookQuery, Depends(look_query)]

    @router.get("/preview", responses=_png_response(CROP_HEADERS), response_class=Response)
    def preview(
        scene: Annotated[str, Query(description="scene id (GET /scenes)")],
        pose: PoseQuery,
        cam: LensQuery,
        looks: Looks,
    ) -> Response:
        """The crop a camera at this pose sees; with ``augment`` or ``clouds``, made to look
        as a training crop may (X-Look says how)."""
        return view.crop(scene, pose, cam, looks)

    @router.get("/preview/random", responses=_png_response(CROP_HEADERS), response_class=Response)
    def preview_random(
        seed: Annotated[int, Query(ge=0, le=2**63 - 1, description="draws a valid pose")],
        cam: LensQuery,
        looks: Looks,
        scene: Annotated[
            str | None, Query(description="scene id (default: drawn from the seed)")
        ] = None,
    ) -> Response:
        """The crop at a valid pose drawn from ``seed`` (the same seed, the same crop): at an
        altitude of the generator's range, or, for a lens too wide for the region there, at
        one where every heading's footprint fits (X-Pose-Altitude says which)."""
        rng = np.random.default_rng(seed)
        ids = list(view.scenes)
        scene_id = scene or ids[int(rng.integers(len(ids)))]
        # a footprint that fits at yaw 0 or 90 degrees up to max_altitude fits at any yaw up
        # to 1/sqrt(2) of it (a square's diagonal), with room to spare
        cap = 0.7 * max_altitude(cam, region.grid)
        lo, hi = render.altitude_range
        sampler = PoseSampler(
            cam, region.grid, region.validity, (min(lo, cap), min(hi, cap)), render.max_invalid,
            name=region.name,
        )  # fmt: skip
        return view.crop(scene_id, sampler.sample(rng), cam, looks)

    return router


def create_app(
    region: Region,
    render: RenderContext,
    *,
    max_size: int = 1024,
    runs: Path | None = None,
    localize_url: str | None = None,
    health: Callable[[], dict[str, object]] | None = None,
    limits: ServerLimits | None = None,
) -> FastAPI:
    """The preview app over one region; ``health`` adds live figures (the stream's) to /health;
    ``limits`` bounds the requests in progress and their bodies (protocols/serving.py)."""
    app = FastAPI(
        title="Hinted Networks generator preview",
        description="Rendered camera frames of the loaded region for any pose. Output sides are "
        f"limited to {max_size} pixels.",
        version="2",
    )
    for s in region.scenes:  # the ladder's rungs: the stream's altitudes' only, built on first use
        limit_rungs(s, render)
    add_error_handlers(app)
    app.add_middleware(SeededPreview)
    # added last, so outermost: a request refused or cut (a stalled body's 408 closes the
    # socket) never reaches the app
    app.add_middleware(RequestLimits, limits=limits or ServerLimits())
    document_limits(app, limits or ServerLimits())  # its 408, 413, 429 and 503, in OpenAPI
    view = Preview(region, render, max_size)
    for router in (health_routes(view, health), scene_routes(view), crop_routes(view)):
        app.include_router(router)
    add_viewer(
        app,
        region,
        render.camera,
        render.altitude_range,
        max_invalid=render.max_invalid,
        runs=runs,
        localize_url=localize_url,
        errors=ERRORS,
    )
    return app
