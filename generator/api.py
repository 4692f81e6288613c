"""The REST preview (FastAPI): scenes, crops for any pose, and footprints on an overview.

Only this module knows HTTP: library errors map to status codes in one table.
Scene ids are looked up among the loaded scenes; none reaches the file system.
"""

import math
from collections.abc import Callable
from typing import Annotated

import cv2
import numpy as np
import numpy.typing as npt
from fastapi import FastAPI, Query, Request
from fastapi.responses import JSONResponse, Response

from generator.camera import PoseSampler, half_extent, max_altitude
from generator.errors import (
    FootprintOutsideSceneError,
    FootprintTooLargeError,
    GeneratorError,
    NoValidPoseError,
    PoseError,
    UnknownSceneError,
)
from generator.regions import Region
from generator.render import Renderer
from generator.render import overview as overview_image
from protocols import Camera, Pose, footprint_corners

DEFAULT_STATUS_CODES: dict[type[Exception], int] = {
    UnknownSceneError: 404,
    FootprintOutsideSceneError: 422,
    FootprintTooLargeError: 422,
    NoValidPoseError: 422,
    PoseError: 422,
    ValueError: 422,
    GeneratorError: 500,
}
PNG = "image/png"


def _png(rgb: npt.NDArray[np.uint8]) -> bytes:
    ok, buf = cv2.imencode(
        ".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1]
    )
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


def create_app(
    region: Region,
    camera: Camera,
    altitude_range: tuple[float, float],
    *,
    max_size: int = 1024,
    max_invalid: float = 0.0,
    health: Callable[[], dict[str, object]] | None = None,
) -> FastAPI:
    """The preview app over one region; ``health`` adds live figures (the stream's) to /health."""
    app = FastAPI(
        title="Hinted Networks generator preview",
        description="Rendered camera frames of the loaded region for any pose. Output sides are "
        f"limited to {max_size} pixels.",
        version="1",
    )
    scenes = {s.id: s for s in region.scenes}

    for exc, code in DEFAULT_STATUS_CODES.items():

        def handler(request: Request, e: Exception, code: int = code) -> JSONResponse:
            return JSONResponse(
                status_code=code, content={"detail": str(e), "error": type(e).__name__}
            )

        app.add_exception_handler(exc, handler)

    def scene_info(scene_id: str) -> dict[str, object]:
        scene = scenes.get(scene_id)
        if scene is None:
            raise UnknownSceneError(f"no scene {scene_id!r}; see GET /scenes for the ids")
        d = scene.descriptor
        top = min(altitude_range[1], max_altitude(camera, scene.grid))
        ex, ey = half_extent(camera, top, math.pi / 4)  # the widest rotated footprint
        return {
            **d.model_dump(mode="json"),
            "valid_poses": {
                "altitude": [altitude_range[0], top],
                "max_altitude": max_altitude(camera, scene.grid),
                "x_any_yaw": [d.bounds.left + ex, d.bounds.right - ex],
                "y_any_yaw": [d.bounds.bottom + ey, d.bounds.top - ey],
                "yaw": [-math.pi, math.pi],
                "note": "x and y ranges hold for any yaw at the top altitude; no-data pixels may narrow them",
            },
        }

    @app.get(
        "/health",
        responses={503: {"description": "a serving thread (stream, render server) has stopped"}},
    )
    def get_health() -> JSONResponse:
        live = health() if health else {}
        stopped = live.get("stopped") or {}
        body = {
            "status": "stopped" if stopped else "ok",
            "region": region.name,
            "scenes": len(scenes),
            **live,
        }
        # the compose healthcheck sees a dead thread, not a process that merely still runs
        return JSONResponse(body, status_code=503 if stopped else 200)

    @app.get("/scenes")
    def get_scenes() -> list[dict[str, object]]:
        return [scene_info(s) for s in scenes]

    @app.get("/scenes/{scene_id}")
    def get_scene(scene_id: str) -> dict[str, object]:
        return scene_info(scene_id)

    Size = Annotated[int, Query(ge=8, le=max_size, description=f"pixels, at most {max_size}")]

    @app.get("/preview", responses={200: {"content": {PNG: {}}}}, response_class=Response)
    def preview(
        scene: Annotated[
            str | None, Query(description="scene id (default: drawn from the seed)")
        ] = None,
        x: float | None = None,
        y: float | None = None,
        altitude: Annotated[float | None, Query(gt=0, description="metres above ground")] = None,
        yaw: Annotated[float, Query(description="radians, clockwise from grid north")] = 0.0,
        seed: Annotated[int | None, Query(ge=0, description="draw a random valid pose")] = None,
        width: Size = camera.width,
        height: Size = camera.height,
        hfov_deg: Annotated[float, Query(gt=0, lt=180)] = camera.hfov_deg,
    ) -> Response:
        cam = Camera(width=width, height=height, hfov_deg=hfov_deg)
        explicit = x is not None or y is not None or altitude is not None
        if explicit == (seed is not None):
            raise ValueError("give either x, y and altitude (and yaw), or a seed")
        if seed is not None:
            rng = np.random.default_rng(seed)
            ids = list(scenes)
            scene_id = scene or ids[int(rng.integers(len(ids)))]
            sampler = PoseSampler(
                cam, region.grid, region.validity, altitude_range, max_invalid, name=region.name
            )
            pose = sampler.sample(rng)
        else:
            if x is None or y is None or altitude is None:
                raise ValueError("an explicit pose needs x, y and altitude")
            if scene is None:
                raise ValueError("an explicit pose needs a scene id")
            scene_id, pose = scene, Pose(x=x, y=y, altitude=altitude, yaw=yaw)
        if scene_id not in scenes:
            raise UnknownSceneError(f"no scene {scene_id!r}; see GET /scenes for the ids")
        crop = Renderer(scenes[scene_id], cam).render(pose, max_invalid=max_invalid)
        return Response(_png(crop), media_type=PNG, headers=_pose_headers(scene_id, pose))

    @app.get(
        "/scenes/{scene_id}/overview",
        responses={200: {"content": {PNG: {}}}},
        response_class=Response,
    )
    def overview(
        scene_id: str,
        x: float | None = None,
        y: float | None = None,
        altitude: Annotated[float | None, Query(gt=0)] = None,
        yaw: float = 0.0,
        size: Annotated[int, Query(ge=64, le=max_size)] = 512,
    ) -> Response:
        scene = scenes.get(scene_id)
        if scene is None:
            raise UnknownSceneError(f"no scene {scene_id!r}; see GET /scenes for the ids")
        d = scene.descriptor
        img = overview_image(scene, size)
        headers = {"X-Scene": scene_id}
        if x is not None and y is not None and altitude is not None:
            pose = Pose(x=x, y=y, altitude=altitude, yaw=yaw)
            corners = footprint_corners(pose, camera)
            px = (corners[:, 0] - d.bounds.left) / d.pixel_size * img.shape[1] / d.width
            py = (d.bounds.top - corners[:, 1]) / d.pixel_size * img.shape[0] / d.height
            pts = np.round(np.stack([px, py], axis=1) * 16).astype(np.int32)  # 4 fractional bits
            img = np.ascontiguousarray(img)
            cv2.polylines(img, [pts], True, (255, 40, 40), 2, cv2.LINE_AA, shift=4)
            # the top edge (the heading side) in yellow
            cv2.line(img, tuple(pts[0]), tuple(pts[1]), (255, 230, 0), 2, cv2.LINE_AA, shift=4)
            headers.update(_pose_headers(scene_id, pose))
        elif any(v is not None for v in (x, y, altitude)):
            raise ValueError("a footprint needs x, y and altitude (and yaw)")
        return Response(_png(img), media_type=PNG, headers=headers)

    return app
