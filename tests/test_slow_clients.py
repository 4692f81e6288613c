"""Stalled uploads hold no service's slots (issue 41): the preview and ``hinted-locate serve``,
each served as it runs (its own app, its own default limits, uvicorn through
``server_config``), meet 50 bodies that declare a megabyte and send three bytes, all from one
client address (127.0.0.2). Meanwhile a valid request from another address (127.0.0.1) is
answered within 2 s and ``/health`` never answers 503; the stalled bodies past the per-client
limit get 429 at once, the rest 408 once they fall below the minimum rate (seconds, not the
body's whole deadline). The memory held meanwhile is measured: the bytes the limits hold and
the process's resident growth.

Before the fix, eight such bodies held all of /localize's eight slots for its 60 s body
deadline, so every valid POST got 503.
"""

from __future__ import annotations

import logging
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import psutil
import pytest
from fastapi import FastAPI, Request

from generator.render.context import RenderContext
from generator.scenes.cache import SceneCache
from generator.scenes.regions import Region, build_region
from generator.scenes.sources import SceneSource
from generator.serve.preview import create_app as preview_app
from generator.settings import GeneratorSettings
from orchestration.locate_api import create_app as locate_app
from orchestration.locate_api import serve_limits
from protocols import Camera
from protocols.serving import RequestLimits, ServerLimits
from tests.test_serving import serve
from trainer.infer.locate import Locator

CAM = Camera(width=32, height=32)
ALT = (120.0, 200.0)
STALLED = 50
DECLARED = 1_000_000  # bytes each stalled body declares; 3 arrive


def _region(tile: Path, tmp: Path) -> Region:
    return build_region("fake", [SceneSource(tile, scene_id="fake")], cache=SceneCache(tmp / "c"))


def _limits_of(app: FastAPI) -> RequestLimits:
    """The app's RequestLimits instance (its middleware stack, built on the first request)."""
    layer: Any = app.middleware_stack
    while layer is not None and not isinstance(layer, RequestLimits):
        layer = getattr(layer, "app", None)
    assert layer is not None, "no RequestLimits in the app's middleware"
    return layer


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def _stall(port: int, request_line: str) -> socket.socket:
    """One stalled upload from 127.0.0.2: headers complete, 3 bytes of a declared megabyte."""
    c = socket.create_connection(("127.0.0.1", port), timeout=20, source_address=("127.0.0.2", 0))
    c.sendall(
        f"{request_line} HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\n"
        f"Content-Length: {DECLARED}\r\n\r\nabc".encode()
    )
    return c


def _answer(c: socket.socket, until: float) -> tuple[int | None, float]:
    """The status the server sent on ``c`` (None if it closed without one) and when."""
    c.settimeout(max(0.1, until - time.monotonic()))
    data = b""
    try:
        while b"\r\n" not in data:
            got = c.recv(4096)
            if not got:
                break
            data += got
    except (TimeoutError, ConnectionResetError):
        pass
    when = time.monotonic()
    c.close()
    return (int(data.split()[1]) if data.startswith(b"HTTP/1.1 ") else None), when


def _hold_and_probe(
    port: int, app: FastAPI, stall_line: str, valid: Callable[[httpx.Client], httpx.Response]
) -> dict[str, Any]:
    base = f"http://127.0.0.1:{port}"
    with httpx.Client(base_url=base, timeout=10) as client:
        assert valid(client).status_code == 200  # warm: the first request builds the stack
        limits = _limits_of(app)
        proc = psutil.Process()
        rss0 = proc.memory_info().rss
        began = time.monotonic()
        stalled = [_stall(port, stall_line) for _ in range(STALLED)]
        time.sleep(0.3)  # every stalled request reached the app
        held_peak, rss_peak, health, slowest = limits.held, proc.memory_info().rss, [], 0.0
        for _ in range(8):  # while the stalled bodies are held
            t0 = time.monotonic()
            r = valid(client)
            slowest = max(slowest, time.monotonic() - t0)
            assert r.status_code == 200, (r.status_code, r.text)
            health.append(client.get("/health").status_code)
            held_peak = max(held_peak, limits.held)
            rss_peak = max(rss_peak, proc.memory_info().rss)
            time.sleep(0.2)
        answers = [_answer(c, began + 15) for c in stalled]
        health.append(client.get("/health").status_code)
        assert valid(client).status_code == 200  # and after
    return {
        "codes": sorted(code for code, _ in answers if code is not None),
        "closed": [when - began for code, when in answers if code == 408],
        "health": health,
        "slowest": slowest,
        "held": held_peak,
        "rss": rss_peak - rss0,
        "per_client": limits.limits.max_requests_per_client,
    }


def _check(got: dict[str, Any], grace: float) -> None:
    n = got["per_client"]
    assert got["health"] and set(got["health"]) == {200}, got["health"]
    assert got["slowest"] < 2.0, got["slowest"]
    # past the per-client limit at once, the rest cut once below the rate: all 50 answered
    assert got["codes"] == [408] * n + [429] * (STALLED - n), got["codes"]
    assert all(grace - 0.5 < t < grace + 4 for t in got["closed"]), got["closed"]
    assert got["held"] <= 3 * n  # only the bytes that arrived, never the declared megabyte
    assert got["rss"] < 64 * 2**20, got["rss"] >> 20
    print(
        f"held {got['held']} body bytes, resident +{got['rss'] / 2**20:.1f} MiB; slowest valid "
        f"answer {got['slowest'] * 1000:.0f} ms; 408 after {min(got['closed']):.1f}-"
        f"{max(got['closed']):.1f} s"
    )


def test_the_preview_serves_others_while_one_address_stalls_50_bodies(
    fake_tile: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    settings = GeneratorSettings()
    limits = settings.preview_limits  # the service's own defaults
    app = preview_app(
        _region(fake_tile, tmp_path), RenderContext(CAM, ALT), max_size=128, limits=limits
    )
    with serve(app, limits) as port:
        got = _hold_and_probe(port, app, "GET /scenes", lambda c: c.get("/scenes"))
    _check(got, limits.body_grace_s)
    _quiet(caplog)


def test_localize_serves_others_while_one_address_stalls_50_bodies(
    tiny_checkpoint: Path, caplog: pytest.LogCaptureFixture
) -> None:
    limits = serve_limits()  # hinted-locate serve's own
    app = locate_app(Locator(tiny_checkpoint, device="cpu"), "EPSG:32632", limits)
    frame = _png(np.full((CAM.height, CAM.width, 3), 120, np.uint8))
    with serve(app, limits) as port:
        got = _hold_and_probe(
            port, app, "POST /localize", lambda c: c.post("/localize", content=frame)
        )
    _check(got, limits.body_grace_s)
    _quiet(caplog)


def _quiet(caplog: pytest.LogCaptureFixture) -> None:
    """A cut or refused body is the client's doing: no error, no traceback in the log."""
    loud = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR or r.exc_info]
    assert not loud, loud


def test_a_body_below_the_minimum_rate_is_cut_before_its_deadline() -> None:
    """A body that trickles (a byte every 0.2 s, so never idle) is cut at its rate, not at
    the body deadline; one that keeps the rate arrives whole past the grace."""
    limits = ServerLimits(
        header_timeout_s=5, body_timeout_s=20, body_grace_s=1.0, min_body_rate=1000,
        max_body_bytes=100_000, max_body_total_bytes=200_000,
    )  # fmt: skip
    app = FastAPI()
    app.add_middleware(RequestLimits, limits=limits)

    @app.post("/echo")
    async def echo(request: Request) -> dict[str, int]:
        return {"bytes": len(await request.body())}

    with serve(app, limits) as port:
        slow = socket.create_connection(("127.0.0.1", port), timeout=10)
        slow.sendall(b"POST /echo HTTP/1.1\r\nHost: x\r\nContent-Length: 100\r\n\r\n")
        began, status = time.monotonic(), b""
        for _ in range(60):
            try:
                slow.sendall(b"x")
            except OSError:
                break
            slow.settimeout(0.2)
            try:
                status = slow.recv(4096)
            except TimeoutError:
                continue
            break
        took = time.monotonic() - began
        slow.close()
        assert status.startswith(b"HTTP/1.1 408"), status
        assert b"bytes/s" in status  # the rate named, not the deadline
        assert 0.9 < took < 3.0, took

        fast = socket.create_connection(("127.0.0.1", port), timeout=10)
        n = 6000  # 2,000 bytes/s for 3 s: above the rate, past the grace
        fast.sendall(f"POST /echo HTTP/1.1\r\nHost: x\r\nContent-Length: {n}\r\n\r\n".encode())
        for _ in range(30):
            fast.sendall(b"y" * 200)
            time.sleep(0.1)
        reply = fast.recv(4096)
        fast.close()
        assert reply.startswith(b"HTTP/1.1 200") and b'"bytes":6000' in reply, reply
