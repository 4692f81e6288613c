"""``POST /localize``: the HTTP face of ``hinted-locate`` (``hinted-locate serve``).

Its own module so that ``hinted-locate`` runs without FastAPI where no one serves: this
one imports FastAPI at the top, as FastAPI needs to resolve the endpoint's annotations.
"""

import asyncio
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from typing import Any, Literal

from fastapi import FastAPI, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field

from orchestration.answers import answer, projected
from protocols.serving import Refusal, RequestLimits, ServerLimits, document_limits
from trainer.errors import FixError, ImageError, ImageTooLargeError, NotAnImageError
from trainer.infer.locate import Fix, Locator, decode_frame


class LocatedPose(BaseModel):
    model_config = ConfigDict(extra="allow")

    x: float = Field(description="easting, metres, in crs")
    y: float = Field(description="northing, metres, in crs")
    altitude: float = Field(description="metres above ground")
    heading_deg: float = Field(description="degrees clockwise from grid north")
    crs: str | None
    lon: float | None = Field(None, description="where the CRS is known")
    lat: float | None = None


class Hypothesis(BaseModel):
    model_config = ConfigDict(extra="allow")

    x: float
    y: float
    altitude: float
    heading_deg: float
    support: float = Field(description="the fraction of the hints that ended here")
    iterations: float = Field(description="mean refinement iterations of those hints")
    distance_m: float | None = Field(None, description="from the fix, where one was given")
    weight: float | None = Field(
        None, description="with a fix: support times the fix's likelihood, normalised"
    )


class FixEcho(BaseModel):
    model_config = ConfigDict(extra="allow")

    x: float
    y: float
    sigma_m: float
    distance_m: float = Field(description="from the fix to the answer")


class Answer(BaseModel):
    """Where the frame was taken (``orchestration/answers.py``)."""

    model_config = ConfigDict(extra="allow")

    image: str
    input_shape: list[int] = Field(description="the upload's height and width, pixels")
    pose: LocatedPose
    hypotheses: list[Hypothesis] = Field(description="a hinted model's; empty for PoseNet2")
    footprint: dict[str, Any] = Field(description="the ground footprint, a GeoJSON Feature")
    lonlat: bool = Field(description="whether the footprint is in longitude and latitude")
    fix: FixEcho | None = Field(None, description="the fix the hints were drawn around")


def serve_limits(per_client: int = 8) -> ServerLimits:
    """``hinted-locate serve``'s bounds: frames of up to ``MAX_IMAGE_BYTES`` (two held at
    once), 8 requests processed at once (inference runs one frame at a time anyway) and
    ``per_client`` per client address, a minute for a body (64 MiB at about 1 MiB/s) which
    must keep 8 KiB/s after its first 5 s, 10 s for headers."""
    from trainer.infer.locate import MAX_IMAGE_BYTES  # read when called: tests lower it

    cap = MAX_IMAGE_BYTES
    return ServerLimits(
        header_timeout_s=10.0,
        body_timeout_s=60.0,
        body_grace_s=5.0,
        min_body_rate=8192,
        max_connections=256,
        max_requests=8,
        max_requests_per_client=per_client,
        max_body_bytes=cap,
        max_body_total_bytes=2 * cap,
    )


def create_app(
    locator: Locator,
    crs: str | None = None,
    limits: ServerLimits | None = None,
    check: Any = None,
) -> FastAPI:
    """``POST /localize``: the body is the image file itself (any content type); query
    parameters ``hfov_deg`` (the lens's field of view), ``name``, and a position fix
    (``fix_x`` and ``fix_y`` in the CRS's metres, or ``fix_lon`` and ``fix_lat``, with
    ``fix_sigma_m``). ``limits`` bound the
    requests and their bodies (``serve_limits()`` by default). With ``check`` (an
    ``orchestration.mapcheck.MapCheck``: ``hinted-locate serve --tiles --region``), each
    answer is checked against the map by default (``method=verify``; ``network``: the
    network alone; ``match``: the NCC matcher) and carries a ``check`` member.

    Frames are decoded one at a time, on one thread: the pixels decoded at once are one
    frame's, at most ``MAX_IMAGE_PIXELS`` (256 MB), whatever the number of uploads. (On
    threads of their own, each decoding thread's malloc arena kept its frame's memory: six
    8,000 x 8,000 uploads at once peaked 1.3 GB above the idle server, one thread 250 MB.)
    Inference is one frame at a time anyway (``Locator``'s lock)."""
    limits = limits or serve_limits()
    decoder = ThreadPoolExecutor(1, thread_name_prefix="decode")
    check_lock = asyncio.Lock()  # one renderer: one check at a time, the loop never blocked

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        yield
        decoder.shutdown(cancel_futures=True)

    app = FastAPI(
        title="Hinted Networks localization",
        description="Where was this frame taken? POST the image file as the request body.",
        lifespan=lifespan,
    )
    # added first, so inside the CORS layer: a browser reads the 413 and 503 it gets
    app.add_middleware(RequestLimits, limits=limits)
    document_limits(app, limits)  # its 408, 413, 429 and 503, in OpenAPI (413 refined below)
    # the viewer (the generator's preview, another origin) posts frames here from the browser;
    # the answer is only a pose, so any origin may ask
    app.add_middleware(
        CORSMiddleware, allow_origins=["*"], allow_methods=["GET", "POST"], allow_headers=["*"]
    )
    status = {NotAnImageError: 415, ImageTooLargeError: 413, ImageError: 400, FixError: 422}
    cap = limits.max_body_bytes
    frame = {"type": "string", "format": "binary", "maxLength": cap}
    responses: dict[int | str, dict[str, Any]] = {
        200: {"model": Answer, "description": "the pose, the hypotheses and the footprint"},
        400: {"model": Refusal, "description": "an image that cannot be localized (ImageError)"},
        413: {
            "model": Refusal,
            "description": f"a body above {cap:,} bytes (RequestTooLarge), or an image above "
            "the pixels a frame may decode to (ImageTooLargeError)",
        },
        415: {"model": Refusal, "description": "not an image OpenCV decodes (NotAnImageError)"},
        422: {
            "description": "a bad query parameter, or a fix that cannot be used (FixError: "
            "outside the region the model learned, half given, no uncertainty)"
        },
    }

    @app.get("/health")
    def health() -> dict[str, object]:
        return {
            "status": "ok",
            "model": locator.kind,
            "step": locator.step,
            "camera": locator.camera.model_dump(),
            "crs": crs,
        }

    @app.post(
        "/localize",
        response_model=None,
        responses=responses,
        openapi_extra={
            "requestBody": {
                "required": True,
                "description": f"the frame: the image file itself, at most {cap:,} bytes, in "
                "any format OpenCV decodes (PNG, JPEG, TIFF, WebP, BMP...); the content type "
                "is not read",
                "content": {
                    t: {"schema": frame}
                    for t in ("application/octet-stream", "image/png", "image/jpeg", "image/tiff")
                },
            }
        },
    )
    async def localize(
        request: Request,
        hfov_deg: float | None = Query(None, ge=1.0, le=170.0),
        name: str = Query("upload", max_length=200),
        fix_x: float | None = Query(None, description="a position fix: easting, metres, crs"),
        fix_y: float | None = Query(None, description="a position fix: northing, metres, crs"),
        fix_lon: float | None = Query(None, ge=-180, le=180, description="a fix: longitude"),
        fix_lat: float | None = Query(None, ge=-90, le=90, description="a fix: latitude"),
        fix_sigma_m: float | None = Query(
            None, gt=0, le=1e7, description="how far off the fix may be (one sd, metres)"
        ),
        method: Literal["network", "verify", "match"] | None = Query(
            None,
            description="with a map (serve --tiles --region): verify (the default: every "
            "hypothesis rendered and compared, the best refined), network, or match (the NCC "
            "matcher, seconds a frame); without one, network only",
        ),
    ) -> Any:
        body = await request.body()  # read whole, within the limits, by RequestLimits
        try:
            fix = _fix(fix_x, fix_y, fix_lon, fix_lat, fix_sigma_m)
            if fix is not None:
                locator.check_fix(fix)  # before any pixel is decoded
        except FixError as e:
            return JSONResponse({"detail": str(e), "error": type(e).__name__}, 422)
        try:
            image, shape = await asyncio.get_running_loop().run_in_executor(
                decoder, decode_frame, body, name, locator.camera
            )
            del body
            loc = await run_in_threadpool(locator.locate, image, name, hfov_deg, shape, fix)
        except (ImageError, FixError) as e:
            code = next(c for t, c in status.items() if isinstance(e, t))
            return JSONResponse({"detail": str(e), "error": type(e).__name__}, code)
        chosen = method or ("verify" if check is not None else "network")
        if chosen == "network":
            return answer(loc, crs)
        if check is None:
            detail = f"method={chosen} checks against the map; serve with --tiles and --region"
            return JSONResponse({"detail": detail, "error": "NoMapError"}, 422)
        from orchestration.mapcheck import checked_answer

        async with check_lock:
            return await run_in_threadpool(
                checked_answer, check, locator, image, loc, crs, chosen, hfov_deg
            )

    def _fix(
        x: float | None, y: float | None, lon: float | None, lat: float | None,
        sigma: float | None,
    ) -> Fix | None:  # fmt: skip
        metres, degrees = (x, y) != (None, None), (lon, lat) != (None, None)
        if not metres and not degrees:
            if sigma is not None:
                raise FixError(
                    "fix_sigma_m without a fix: give fix_x and fix_y, or fix_lon and fix_lat"
                )
            return None
        if metres and degrees:
            raise FixError("give the fix once: fix_x and fix_y, or fix_lon and fix_lat")
        if sigma is None:
            raise FixError("a fix needs fix_sigma_m: how far off it may be, in metres")
        if metres:
            if x is None or y is None:
                raise FixError("a fix in metres needs both fix_x and fix_y")
            return Fix(x, y, sigma)
        if lon is None or lat is None:
            raise FixError("a fix in degrees needs both fix_lon and fix_lat")
        return Fix(*projected(crs, lon, lat, "the fix"), sigma)

    return app
