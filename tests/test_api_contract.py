"""The preview's OpenAPI document as a contract: schemathesis generates requests from it (a
bounded number per operation) and every answer must be one the document promises: no server
error, a documented status, the documented body and headers.

Driven through schemathesis' Python API and Hypothesis directly (not its pytest plugin), so the
app is built from a fixture and the run's size is fixed here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from generator.render.context import RenderContext
from generator.scenes.cache import SceneCache
from generator.scenes.regions import build_region
from generator.scenes.sources import SceneSource
from generator.serve.preview import create_app
from protocols import Camera

EXAMPLES = 30  # per operation
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
]


def _exercise(schema: Any) -> tuple[dict[str, int], dict[int, int]]:
    """Every operation of ``schema``, EXAMPLES generated requests each, every answer held to
    CHECKS; the requests made per operation and the statuses answered."""
    calls: dict[str, int] = {}
    codes: dict[int, int] = {}

    def exercise(operation: Any) -> None:

        @settings(
            max_examples=EXAMPLES,
            deadline=None,
            suppress_health_check=list(HealthCheck),
            database=None,
        )
        @given(data=st.data())
        def run(data: st.DataObject) -> None:
            case = data.draw(operation.as_strategy())
            response = case.call_and_validate(checks=CHECKS)
            codes[response.status_code] = codes.get(response.status_code, 0) + 1
            calls[case.operation.label] = calls.get(case.operation.label, 0) + 1

        run()

    for result in schema.get_all_operations():
        exercise(result.ok())
    return calls, codes


def test_every_answer_is_one_the_openapi_document_promises(fake_tile: Path, tmp_path: Path) -> None:
    region = build_region(
        "fake", [SceneSource(fake_tile, scene_id="fake")], cache=SceneCache(tmp_path / "c")
    )
    from tests.test_viewer import write_run
    from tests.test_viewer_6dof import write_6dof_run

    write_run(tmp_path / "runs" / "one")  # the viewer's run endpoints have a run to serve
    write_6dof_run(tmp_path / "runs" / "six")  # and its 6-DoF ones
    app = create_app(
        region,
        RenderContext(Camera(width=32, height=32), (120.0, 200.0)),
        max_size=128,
        runs=tmp_path / "runs",
    )
    # the serving bounds' answers are documented on every operation but /health (issue 41)
    for path, operations in app.openapi()["paths"].items():
        for operation in operations.values():
            bounds = {"408", "413", "429"} & set(operation["responses"])  # 503 /health's own
            assert bounds == (set() if path == "/health" else {"408", "413", "429"}), path
            assert "503" in operation["responses"], path
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    calls, _ = _exercise(schema)
    # every operation was exercised: /health, /scenes, /scenes/{id}, the previews, the
    # overview, and the viewer's config, poses, runs, a run's predictions and a sample's path,
    # a 6-DoF run's rows and thumbnails
    assert len(calls) == 13, calls
    assert sum(calls.values()) >= 13 * 10
    print(f"schemathesis: {sum(calls.values())} requests over {len(calls)} operations: {calls}")


def test_what_the_document_allows_is_served_and_what_it_cannot_serve_it_states(
    fake_tile: Path, tmp_path: Path
) -> None:
    """The two requests schemathesis found answered 422 though the document allowed them: a
    lens too wide for the region at the altitude range (now drawn lower, where it fits), and a
    footprint given in part (the rest now defaults); and the altitude the document states as
    the least (1 m), below which the preview answered a one-pixel PNG."""
    from fastapi.testclient import TestClient

    region = build_region(
        "fake", [SceneSource(fake_tile, scene_id="fake")], cache=SceneCache(tmp_path / "c")
    )
    app = create_app(
        region, RenderContext(Camera(width=32, height=32), (120.0, 200.0)), max_size=128
    )
    client = TestClient(app)
    r = client.get("/preview/random?seed=3&scene=fake&width=32&height=32&hfov_deg=169")
    assert r.status_code == 200 and r.content[:4] == b"\x89PNG"
    assert float(r.headers["X-Pose-Altitude"]) < 120.0  # below the range, where it fits
    r = client.get("/scenes/fake/overview?x=0&altitude=150")  # y and yaw default
    assert r.status_code == 200 and float(r.headers["X-Pose-X"]) == 0.0
    doc = app.openapi()
    for path, name in (("/preview", "altitude"), ("/scenes/{scene_id}/overview", "altitude")):
        (p,) = [p for p in doc["paths"][path]["get"]["parameters"] if p["name"] == name]
        schema = p["schema"] if "minimum" in p["schema"] else p["schema"]["anyOf"][0]
        assert schema["minimum"] == 1.0, (path, p)
    for url in (
        "/scenes/fake/overview?x=0&altitude=5e-324",
        "/preview?scene=fake&x=600500&y=4999500&altitude=5e-324",
    ):
        r = client.get(url)
        assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "altitude", url


def _frames() -> st.SearchStrategy[bytes]:
    """Bodies for /localize: a real image file (PNG, JPEG or TIFF of random pixels, 1 to 96
    px a side, grey, RGB or RGBA) or random bytes."""
    import cv2
    import numpy as np

    @st.composite
    def image(draw: st.DrawFn) -> bytes:
        h, w = draw(st.integers(1, 96)), draw(st.integers(1, 96))
        channels = draw(st.sampled_from([1, 3, 4]))
        seed = draw(st.integers(0, 2**32 - 1))
        pixels = np.random.default_rng(seed).integers(0, 256, (h, w, channels), np.uint8)
        ext = draw(st.sampled_from([".png", ".jpg", ".tif"]))
        if ext == ".jpg" and channels == 4:
            pixels = pixels[..., :3]
        ok, buf = cv2.imencode(ext, pixels)
        assert ok
        return bytes(buf.tobytes())

    return st.one_of(image(), st.binary(max_size=2048))


def test_every_localize_answer_is_one_its_openapi_document_promises(
    tiny_checkpoint: Path,
) -> None:
    """The same contract for ``hinted-locate serve``'s API: its document declares the body
    (the content types, the size limit) and every status it answers (issue 41: schemathesis
    found an undocumented 415, and no request body at all)."""
    from orchestration.locate_api import create_app as locate_app
    from orchestration.locate_api import serve_limits
    from trainer.infer.locate import Locator

    limits = serve_limits()
    app = locate_app(Locator(tiny_checkpoint, device="cpu"), "EPSG:32632", limits)
    doc = app.openapi()
    post = doc["paths"]["/localize"]["post"]
    body = post["requestBody"]
    assert body["required"] and {"application/octet-stream", "image/png"} <= set(body["content"])
    assert body["content"]["image/png"]["schema"]["maxLength"] == limits.max_body_bytes
    assert {"200", "400", "408", "413", "415", "422", "429", "503"} <= set(post["responses"])
    for media in body["content"]:
        schemathesis.openapi.media_type(media, _frames())
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    calls, codes = _exercise(schema)
    assert set(calls) == {"GET /health", "POST /localize"}, calls
    # the generated frames were localized, refused as not images and refused as bad values
    assert codes.get(200, 0) > 0 and codes.get(415, 0) > 0, codes
    print(f"schemathesis on /localize: {sum(calls.values())} requests, statuses {codes}")
