"""``POST /localize``: the HTTP face of ``hinted-locate`` (``hinted-locate serve``).

Its own module so that ``hinted-locate`` runs without FastAPI where no one serves: this
one imports FastAPI at the top, as FastAPI needs to resolve the endpoint's annotations.
"""

import asyncio
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, HTTPException, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.middleware.cors import CORSMiddleware

from generator.serving import RequestLimits, ServerLimits
from orchestration.answers import answer
from trainer.errors import ImageError, ImageTooLargeError, NotAnImageError
from trainer.locate import Locator, decode_frame


def serve_limits(per_client: int = 4) -> ServerLimits:
    """``hinted-locate serve``'s bounds: frames of up to ``MAX_IMAGE_BYTES`` (two held at
    once), 8 requests processed at once (inference runs one frame at a time anyway) and
    ``per_client`` per client address, a minute for a body (64 MiB at about 1 MiB/s) which
    must keep 8 KiB/s after its first 5 s, 10 s for headers."""
    from trainer.locate import MAX_IMAGE_BYTES  # read when called: tests lower it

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
    locator: Locator, crs: str | None = None, limits: ServerLimits | None = None
) -> FastAPI:
    """``POST /localize``: the body is the image file itself (any content type); query
    parameters ``hfov_deg`` (the lens's field of view) and ``name``. ``limits`` bound the
    requests and their bodies (``serve_limits()`` by default).

    Frames are decoded one at a time, on one thread: the pixels decoded at once are one
    frame's, at most ``MAX_IMAGE_PIXELS`` (256 MB), whatever the number of uploads. (On
    threads of their own, each decoding thread's malloc arena kept its frame's memory: six
    8,000 x 8,000 uploads at once peaked 1.3 GB above the idle server, one thread 250 MB.)
    Inference is one frame at a time anyway (``Locator``'s lock)."""
    limits = limits or serve_limits()
    decoder = ThreadPoolExecutor(1, thread_name_prefix="decode")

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
    # the viewer (the generator's preview, another origin) posts frames here from the browser;
    # the answer is only a pose, so any origin may ask
    app.add_middleware(
        CORSMiddleware, allow_origins=["*"], allow_methods=["GET", "POST"], allow_headers=["*"]
    )
    status = {NotAnImageError: 415, ImageTooLargeError: 413, ImageError: 400}

    @app.get("/health")
    def health() -> dict[str, object]:
        return {
            "status": "ok",
            "model": locator.kind,
            "step": locator.step,
            "camera": locator.camera.model_dump(),
            "crs": crs,
        }

    @app.post("/localize")
    async def localize(
        request: Request,
        hfov_deg: float | None = Query(None, ge=1.0, le=170.0),
        name: str = Query("upload", max_length=200),
    ) -> dict[str, Any]:
        body = await request.body()  # read whole, within the limits, by RequestLimits
        try:
            image, shape = await asyncio.get_running_loop().run_in_executor(
                decoder, decode_frame, body, name, locator.camera
            )
            del body
            loc = await run_in_threadpool(locator.locate, image, name, hfov_deg, shape)
        except ImageError as e:
            code = next(c for t, c in status.items() if isinstance(e, t))
            raise HTTPException(code, str(e)) from e
        return answer(loc, crs)

    return app
