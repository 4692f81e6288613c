"""``POST /localize``: the HTTP face of ``hinted-locate`` (``hinted-locate serve``).

Its own module so that ``hinted-locate`` runs without FastAPI where no one serves: this
one imports FastAPI at the top, as FastAPI needs to resolve the endpoint's annotations.
"""

from typing import Any

from fastapi import FastAPI, HTTPException, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.middleware.cors import CORSMiddleware

from orchestration.locate import answer
from trainer.errors import ImageError, ImageTooLargeError, NotAnImageError
from trainer.locate import Locator, decode_image


def create_app(locator: Locator, crs: str | None = None, max_connections: int = 16) -> FastAPI:
    """``POST /localize``: the body is the image file itself (any content type); query
    parameters ``hfov_deg`` (the lens's field of view) and ``name``."""
    from trainer.locate import MAX_IMAGE_BYTES  # read at creation: tests lower it

    app = FastAPI(
        title="Hinted Networks localization",
        description="Where was this frame taken? POST the image file as the request body.",
    )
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
        declared = request.headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > MAX_IMAGE_BYTES:
            raise HTTPException(413, f"{name}: above the limit of {MAX_IMAGE_BYTES >> 20} MiB")
        body = bytearray()
        async for chunk in request.stream():
            body += chunk
            if len(body) > MAX_IMAGE_BYTES:
                raise HTTPException(413, f"{name}: above the limit of {MAX_IMAGE_BYTES >> 20} MiB")
        try:
            image = await run_in_threadpool(decode_image, bytes(body), name)
            loc = await run_in_threadpool(locator.locate, image, name, hfov_deg)
        except ImageError as e:
            code = next(c for t, c in status.items() if isinstance(e, t))
            raise HTTPException(code, str(e)) from e
        return answer(loc, crs)

    return app
