"""protocols/serving.py: the bounds every HTTP server of the project runs with.

A small app served by uvicorn through ``server_config`` (as the preview and ``hinted-locate
serve`` are) meets idle sockets, slowloris headers, slow bodies, oversized bodies and more
requests than it may run at once; ``/health`` answers throughout.
"""

from __future__ import annotations

import asyncio
import contextlib
import select
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
import uvicorn
from fastapi import FastAPI, Request

from protocols.serving import RequestLimits, ServerLimits, server_config

LIMITS = ServerLimits(
    header_timeout_s=1.5,
    body_timeout_s=1.5,
    keep_alive_s=1.0,
    max_connections=64,
    max_requests=2,
    max_body_bytes=10_000,
    max_body_total_bytes=15_000,
)


def _app(gate: threading.Event) -> FastAPI:
    app = FastAPI()
    app.add_middleware(RequestLimits, limits=LIMITS)

    @app.get("/health")
    def health() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/slow")
    def slow() -> dict[str, bool]:
        return {"released": gate.wait(20)}

    @app.post("/echo")
    async def echo(request: Request) -> dict[str, int]:
        return {"bytes": len(await request.body())}

    return app


@contextlib.contextmanager
def serve(app: Any, limits: ServerLimits) -> Iterator[int]:
    """``app`` served by uvicorn through ``server_config`` on a free local port, in a
    thread, stopped after; the port."""
    with socket.socket() as s:  # the OS's free port, bound by the server right after
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    srv = uvicorn.Server(server_config(app, "127.0.0.1", port, limits, log_level="warning"))
    t = threading.Thread(target=srv.run, daemon=True)
    t.start()
    deadline = time.monotonic() + 30
    while not srv.started:
        assert time.monotonic() < deadline and t.is_alive(), "the server did not start"
        time.sleep(0.05)
    try:
        yield port
    finally:
        srv.should_exit = True
        t.join(15)


@pytest.fixture
def server() -> Iterator[tuple[int, threading.Event]]:
    gate = threading.Event()
    with serve(_app(gate), LIMITS) as port:
        try:
            yield port, gate
        finally:
            gate.set()  # the slow handlers return before the server stops


def _connect(port: int, data: bytes = b"") -> socket.socket:
    c = socket.create_connection(("127.0.0.1", port), timeout=5)
    if data:
        c.sendall(data)
    return c


def _closed(c: socket.socket) -> bool:
    """Whether the server closed ``c`` (whatever it said first). poll, not select: with a
    few hundred sockets beside what a long test run holds open, descriptors pass select()'s
    limit of 1024 ("filedescriptor out of range", as CI met it)."""
    if c.fileno() < 0:
        return True
    poller = select.poll()
    poller.register(c, select.POLLIN)
    try:
        while poller.poll(0):
            if not c.recv(65536):
                return True
    except OSError:
        return True
    return False


def _wait_closed(socks: list[socket.socket], seconds: float) -> float:
    """Seconds until the server closed every socket of ``socks``; fails past ``seconds``."""
    t0 = time.monotonic()
    left = list(socks)
    while left:
        left = [c for c in left if not _closed(c)]
        assert time.monotonic() - t0 < seconds, f"{len(left)} of {len(socks)} sockets still open"
        time.sleep(0.05)
    return time.monotonic() - t0


def _reply(c: socket.socket) -> bytes:
    data = b""
    c.settimeout(10)
    try:
        while chunk := c.recv(65536):
            data += chunk
    except TimeoutError:
        pass
    return data


def test_300_idle_sockets_leave_health_answering_and_are_closed_in_time(
    server: tuple[int, threading.Event],
) -> None:
    port, _ = server
    url = f"http://127.0.0.1:{port}/health"
    held = [_connect(port) for _ in range(100)]  # connected, silent
    held += [_connect(port, b"GET /health HTTP/1.1\r\nHost: x\r\n") for _ in range(200)]  # half
    try:
        t = time.monotonic()
        assert httpx.get(url, timeout=5).status_code == 200  # past 64: an idle one made room
        assert time.monotonic() - t < 1.0
        with httpx.Client(timeout=5) as client:  # and a keep-alive client keeps being served
            assert [client.get(url).status_code for _ in range(5)] == [200] * 5
        # at the limit, the longest-idle sockets were closed as others came; the rest at the
        # header timeout (1.5 s), none later
        assert _wait_closed(held, LIMITS.header_timeout_s + 2.0) < LIMITS.header_timeout_s + 2.0
    finally:
        for c in held:
            c.close()


def test_a_slowloris_is_closed_at_the_header_deadline_however_it_drips(
    server: tuple[int, threading.Event],
) -> None:
    port, _ = server
    c = _connect(port)
    t0 = time.monotonic()
    try:
        for byte in b"GET /health HTTP/1.1\r\nHost: x\r\nX-a: " + b"b" * 100:  # a byte at a time
            try:
                c.sendall(bytes([byte]))
            except OSError:
                break
            if _closed(c):
                break
            time.sleep(0.1)
        assert _closed(c) or _wait_closed([c], 2.0) >= 0
        assert time.monotonic() - t0 < LIMITS.header_timeout_s + 1.0
        # and the same after a keep-alive response: the next request's headers are timed too
        k = _connect(port, b"GET /health HTTP/1.1\r\nHost: x\r\n\r\n")
        time.sleep(0.3)
        assert b"200 OK" in k.recv(65536)
        k.sendall(b"GET /health HTTP/1.1\r\n")
        t1 = time.monotonic()
        for _ in range(30):
            if _closed(k):
                break
            try:
                k.sendall(b"X")
            except OSError:
                break
            time.sleep(0.1)
        assert _wait_closed([k], 2.0) >= 0 and time.monotonic() - t1 < LIMITS.header_timeout_s + 1
    finally:
        c.close()


def test_a_slow_body_gets_408_and_frees_its_slot(server: tuple[int, threading.Event]) -> None:
    port, _ = server
    c = _connect(port, b"POST /echo HTTP/1.1\r\nHost: x\r\nContent-Length: 5000\r\n\r\n")
    t0 = time.monotonic()
    try:
        for _ in range(40):  # 10 bytes every 0.1 s: 5000 bytes would take 50 s
            try:
                c.sendall(b"0123456789")
            except OSError:
                break
            if _closed(c):
                break
            time.sleep(0.1)
        assert time.monotonic() - t0 < LIMITS.body_timeout_s + 1.0
    finally:
        c.close()
    # a whole body in time is read, to the byte; the slow one's slot is free again
    r = httpx.post(f"http://127.0.0.1:{port}/echo", content=b"x" * 9000, timeout=5)
    assert r.status_code == 200 and r.json() == {"bytes": 9000}


def test_408_is_what_a_timed_out_client_reads(server: tuple[int, threading.Event]) -> None:
    port, _ = server
    c = _connect(port, b"POST /echo HTTP/1.1\r\nHost: x\r\nContent-Length: 50\r\n\r\nabc")
    try:
        reply = _reply(c)
        assert reply.startswith(b"HTTP/1.1 408") and b"did not arrive within 1.5 s" in reply
    finally:
        c.close()


def test_bodies_past_the_cap_are_refused_with_413(server: tuple[int, threading.Event]) -> None:
    port, _ = server
    url = f"http://127.0.0.1:{port}/echo"
    r = httpx.post(url, content=b"x" * 20_000, timeout=5)  # declared: refused before reading
    assert r.status_code == 413 and "above the limit of 10,000 bytes" in r.json()["detail"]

    def chunks() -> Iterator[bytes]:  # no Content-Length: counted as it arrives
        for _ in range(30):
            yield b"y" * 1000

    r = httpx.post(url, content=chunks(), timeout=5)
    assert r.status_code == 413 and r.json()["error"] == "RequestTooLarge"
    assert httpx.post(url, content=b"z" * 10_000, timeout=5).json() == {"bytes": 10_000}


def test_requests_past_the_limit_get_503_at_once_and_health_still_answers(
    server: tuple[int, threading.Event],
) -> None:
    port, gate = server
    base = f"http://127.0.0.1:{port}"
    results: list[Any] = []
    busy = [
        threading.Thread(target=lambda: results.append(httpx.get(f"{base}/slow", timeout=30)))
        for _ in range(LIMITS.max_requests)
    ]
    for t in busy:
        t.start()
    time.sleep(1.0)  # both are in the app, waiting on the gate
    try:
        t0 = time.monotonic()
        r = httpx.get(f"{base}/slow", timeout=5)
        assert r.status_code == 503 and r.headers["retry-after"] == "1"
        assert "2 requests in progress, the limit" in r.json()["detail"]
        assert time.monotonic() - t0 < 1.0
        assert httpx.get(f"{base}/health", timeout=5).status_code == 200  # never counted
    finally:
        gate.set()
        for t in busy:
            t.join(30)
    assert [r.status_code for r in results] == [200, 200]
    assert httpx.get(f"{base}/slow", timeout=5).status_code == 200  # the slots came back


def test_bodies_held_at_once_are_bounded() -> None:
    """Two bodies of 8,000 bytes each fit the per-request cap, not the 15,000 held at once."""
    arrived = asyncio.Event()

    async def app(scope: Any, receive: Any, send: Any) -> None:
        await receive()
        arrived.set()
        await asyncio.sleep(0.5)
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})

    mw = RequestLimits(app, LIMITS)

    async def one(n: int) -> int:
        messages = [{"type": "http.request", "body": b"a" * n, "more_body": False}]
        status: list[int] = []

        async def receive() -> Any:
            return messages.pop(0) if messages else {"type": "http.disconnect"}

        async def send(m: Any) -> None:
            if m["type"] == "http.response.start":
                status.append(m["status"])

        scope = {"type": "http", "path": "/echo", "headers": []}
        await mw(scope, receive, send)
        return status[0]

    async def both() -> list[int]:
        first = asyncio.create_task(one(8000))
        await arrived.wait()
        return [await one(8000), await first]

    assert asyncio.run(both()) == [503, 200]
    assert mw.held == 0 and mw.active == 0  # nothing stays counted


def test_limits_refuse_nonsense() -> None:
    with pytest.raises(ValueError, match="header_timeout_s"):
        ServerLimits(header_timeout_s=0)
    with pytest.raises(ValueError, match="max_body_total_bytes"):
        ServerLimits(max_body_bytes=10, max_body_total_bytes=5)
