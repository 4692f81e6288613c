"""What every HTTP server of the project bounds: time, sockets, requests and bodies.

The preview (and its viewer) and ``hinted-locate serve`` run on uvicorn, whose own limits
leave three holes a few idle sockets can use (issue 23): a connection that never sends
complete request headers is never closed (the keep-alive timeout starts only after a
response, and any byte cancels it), ``limit_concurrency`` counts idle sockets, so 70 of
them answer every later request, ``/health`` included, with 503, and nothing bounds how
long a body may take or how much of it is held. So:

- ``BoundedH11`` (uvicorn's h11 protocol, with deadlines): request headers must be complete
  within ``header_timeout_s`` of the connection opening or of the first byte after a
  keep-alive pause, a body within ``body_timeout_s`` of its headers (a client that sends a
  byte now and then does not reset either), and a body must keep a minimum rate: after
  ``body_grace_s`` each ``min_body_rate`` bytes buy one more second (Apache mod_reqtimeout's
  ``body=grace-timeout,MinRate=rate``), so a body that stalls is cut within seconds, not at
  its deadline; past either the client gets 408 and the socket is closed. Idle keep-alive
  sockets close after ``keep_alive_s`` (uvicorn's own).
  At ``max_connections`` open sockets, a new one closes the longest-idle socket (one with no
  request in progress) rather than being refused, so idle sockets cannot crowd out anyone.
- ``RequestLimits`` (ASGI middleware): a body is read to its end before its request takes a
  processing slot, so bodies still arriving hold none (eight stalled uploads once held all
  of ``hinted-locate serve``'s for a minute, issue 41). At most ``max_requests`` requests
  are processed at once, and past that 503 with ``Retry-After`` at once; at most
  ``max_requests_per_client`` requests (arriving or processed) per client address, and past
  that 429 with ``Retry-After``. ``/health`` is never counted nor refused, so a supervisor
  sees a busy server as alive. A body is refused with 413 past ``max_body_bytes`` (from
  ``Content-Length`` before a byte is read, or as it arrives), and bodies held at once are
  bounded by ``max_body_total_bytes`` (503). Behind a reverse proxy every request has the
  proxy's address: raise ``max_requests_per_client`` there, and let the proxy limit clients.

``limit_responses`` documents these answers for one operation's OpenAPI, and
``document_limits`` for every operation of an app but ``/health``.

Hand-written rather than another server: uvicorn is the server FastAPI documents and the
project already runs; hypercorn, which has read timeouts, would be one more dependency and
still count idle sockets against its limit.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from collections.abc import Awaitable, Callable, MutableMapping
from dataclasses import dataclass
from typing import Any

import h11
import uvicorn
from pydantic import BaseModel, Field
from uvicorn.protocols.http.h11_impl import H11Protocol

log = logging.getLogger("hinted.serving")

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]
HEALTH = frozenset({"/health"})


class Refusal(BaseModel):
    """A request the server's bounds refused (408, 413, 429, 503)."""

    detail: str
    error: str = Field(description="the refusal's kind, e.g. RequestTooLarge, TooManyRequests")


@dataclass(frozen=True)
class ServerLimits:
    """The bounds of one HTTP server (the defaults suit the preview; see each command)."""

    header_timeout_s: float = 10.0  # connection (or first byte after keep-alive) to headers
    body_timeout_s: float = 30.0  # headers to the body's last byte
    body_grace_s: float = 5.0  # a body's first seconds, free of the minimum rate
    min_body_rate: int = 8192  # bytes/s a body must average after its grace (one more s each)
    keep_alive_s: float = 5.0  # idle between requests
    max_connections: int = 256  # open sockets; at the limit the longest-idle one is closed
    max_requests: int = 16  # requests processed at once (bodies in), /health not counted
    max_requests_per_client: int = 8  # requests arriving or processed, per client address
    max_body_bytes: int = 2**20  # one request's body
    max_body_total_bytes: int = 16 * 2**20  # bodies held at once, all requests together

    def __post_init__(self) -> None:
        for name in ("header_timeout_s", "body_timeout_s", "body_grace_s", "keep_alive_s"):
            if not 0 < getattr(self, name) < math.inf:
                raise ValueError(f"{name} must be a positive number of seconds")
        for name in (
            "max_connections",
            "max_requests",
            "max_requests_per_client",
            "max_body_bytes",
            "min_body_rate",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1")
        if self.max_body_total_bytes < self.max_body_bytes:
            raise ValueError("max_body_total_bytes must be at least max_body_bytes")


def _raw_response(status: int, reason: str, text: str) -> bytes:
    body = json.dumps({"detail": text, "error": reason.replace(" ", "")}).encode()
    head = (
        f"HTTP/1.1 {status} {reason}\r\ncontent-type: application/json\r\n"
        f"content-length: {len(body)}\r\nconnection: close\r\n\r\n"
    )
    return head.encode() + body


class BoundedH11(H11Protocol):
    """uvicorn's h11 protocol with header and body deadlines and idle-first eviction; a
    subclass per server carries its ``limits`` (``bounded_protocol``)."""

    limits: ServerLimits = ServerLimits()

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._deadline: asyncio.TimerHandle | None = None
        self._phase = ""  # "headers", "body" or "" (none armed)
        self._active_since = time.monotonic()
        self._body_since = 0.0  # when the body phase began
        self._body_bytes = 0  # bytes received since then

    # -- the socket's life ---------------------------------------------------------------

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        if len(self.connections) > self.limits.max_connections:
            idle = [c for c in self.connections if isinstance(c, BoundedH11) and c._idle()]
            idle = [c for c in idle if c is not self]
            if idle:  # the longest-idle socket makes room: idle sockets cannot deny anyone
                victim = min(idle, key=lambda c: c._active_since)
                log.info(
                    "%d connections open, the limit: closed the longest-idle one (%s, idle "
                    "%.1f s)", len(self.connections), victim.client,
                    time.monotonic() - victim._active_since,
                )  # fmt: skip
                victim._close()
            else:  # every socket has a request in progress: this one waits its turn elsewhere
                transport.write(
                    _raw_response(
                        503,
                        "Service Unavailable",
                        f"{len(self.connections) - 1} connections busy, the limit; retry shortly",
                    )
                )
                self._close()
                return
        self._arm("headers", self.limits.header_timeout_s)

    def data_received(self, data: bytes) -> None:
        self._active_since = time.monotonic()
        if self._phase == "body":
            self._body_bytes += len(data)
        super().data_received(data)
        self._follow(len(data))

    def on_response_complete(self) -> None:
        self._active_since = time.monotonic()
        super().on_response_complete()  # arms uvicorn's keep-alive timer
        if self.conn.their_state is h11.IDLE and self._phase != "headers":
            self._disarm()  # idle between requests: the keep-alive timer's, until a byte comes
        self._follow()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    # -- deadlines -----------------------------------------------------------------------

    def _idle(self) -> bool:
        """No request in progress (between requests, or headers not yet complete)."""
        return self.cycle is None or self.cycle.response_complete

    def _follow(self, arrived: int = 0) -> None:
        """The deadline for what the client owes now: headers, a body, or nothing."""
        if self.transport is None or self.transport.is_closing():
            return
        state = self.conn.their_state
        if state is h11.SEND_BODY:
            if self._phase != "body":  # the bytes that completed the headers may hold body too
                self._body_since, self._body_bytes = time.monotonic(), arrived
                first = min(self.limits.body_grace_s, self.limits.body_timeout_s)
                self._arm("body", first)
        elif state is h11.IDLE:
            # bytes of the next request's headers arrived (after the keep-alive timer, which
            # any byte cancels): they must be complete in time, however slowly they come
            if self._phase != "headers" and self.conn.trailing_data[0]:
                self._arm("headers", self.limits.header_timeout_s)
        else:  # the request is in: the app's time is not the client's
            self._disarm()

    def _arm(self, phase: str, seconds: float) -> None:
        self._disarm()
        self._phase = phase
        self._deadline = self.loop.call_later(seconds, self._expire, phase, seconds)

    def _disarm(self) -> None:
        if self._deadline is not None:
            self._deadline.cancel()
        self._deadline, self._phase = None, ""

    def _expire(self, phase: str, seconds: float) -> None:
        self._deadline, self._phase = None, ""
        if self.transport is None or self.transport.is_closing():
            return
        if phase == "body":
            lim = self.limits
            now, since = time.monotonic(), self._body_since
            earned = since + lim.body_grace_s + self._body_bytes / lim.min_body_rate
            allowed = min(earned, since + lim.body_timeout_s)
            if now < allowed:  # the body kept its rate so far: check again when it is due
                self._phase = "body"
                self._deadline = self.loop.call_later(allowed - now, self._expire, phase, seconds)
                return
            if earned < since + lim.body_timeout_s:
                why = (
                    f"the request's body arrived at under {lim.min_body_rate:,} bytes/s "
                    f"({self._body_bytes:,} bytes in {now - since:.1f} s)"
                )
            else:
                why = f"the request's body did not arrive within {lim.body_timeout_s:g} s"
        else:
            why = f"the request's headers did not arrive within {seconds:g} s"
        log.info("closed a connection from %s: %s", self.client, why)
        if self.cycle is None or not self.cycle.response_started:
            self.transport.write(_raw_response(408, "Request Timeout", why))
        self._close()

    def _close(self) -> None:
        self._disarm()
        if self.cycle is not None and not self.cycle.response_complete:
            self.cycle.keep_alive = False
        self.transport.close()


def bounded_protocol(limits: ServerLimits) -> type[BoundedH11]:
    """A ``BoundedH11`` subclass holding ``limits`` (uvicorn builds one protocol per socket
    from a class it is given)."""
    return type("BoundedH11", (BoundedH11,), {"limits": limits})


class RequestLimits:
    """ASGI middleware: requests per client, requests processed and the bodies they hold,
    bounded; a body is read whole before its request takes a processing slot."""

    def __init__(self, app: ASGIApp, limits: ServerLimits, exempt: frozenset[str] = HEALTH):
        self.app = app
        self.limits = limits
        self.exempt = exempt
        self.active = 0  # requests processed (one event loop: plain counters suffice)
        self.held = 0  # body bytes held, all requests together
        self.clients: dict[str, int] = {}  # requests arriving or processed, per address

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] in self.exempt:
            await self.app(scope, receive, send)
            return
        client = (scope.get("client") or ("?", 0))[0]
        mine = self.clients.get(client, 0)
        if mine >= self.limits.max_requests_per_client:
            await _refuse(
                send, 429, f"{mine} requests from {client} in progress, the limit per client; "
                "retry shortly",
            )  # fmt: skip
            return
        self.clients[client] = mine + 1
        held = 0
        try:
            chunks: list[bytes] = []
            declared = _content_length(scope)
            cap = self.limits.max_body_bytes
            if declared is not None and declared > cap:
                await _refuse(send, 413, _too_large(declared, cap))
                return
            while True:  # the whole body first, holding no slot: the app never waits on it
                message = await receive()
                if message["type"] == "http.disconnect":
                    return
                chunk = message.get("body", b"")
                if held + len(chunk) > cap:
                    await _refuse(send, 413, _too_large(held + len(chunk), cap))
                    return
                if self.held + len(chunk) > self.limits.max_body_total_bytes:
                    await _refuse(send, 503, "request bodies held at once are at the limit; "
                                  "retry shortly")  # fmt: skip
                    return
                chunks.append(chunk)
                held += len(chunk)
                self.held += len(chunk)
                if not message.get("more_body", False):
                    break
            body = b"".join(chunks)
            chunks.clear()
            if self.active >= self.limits.max_requests:
                await _refuse(
                    send,
                    503,
                    f"{self.active} requests in progress, the limit; retry shortly",
                    body_read=True,
                )
                return
            sent = False

            async def replay() -> Message:
                nonlocal sent
                if not sent:
                    sent = True
                    return {"type": "http.request", "body": body, "more_body": False}
                return await receive()  # a disconnect, once the response is under way

            self.active += 1
            try:
                await self.app(scope, replay, send)
            finally:
                self.active -= 1
        finally:
            self.held -= held
            left = self.clients[client] - 1
            if left:
                self.clients[client] = left
            else:
                del self.clients[client]


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", []):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None  # h11 refuses a malformed one before this
    return None


def _too_large(size: int, cap: int) -> str:
    return f"a request body of {size:,} bytes or more is above the limit of {cap:,} bytes"


async def _refuse(send: Send, status: int, detail: str, *, body_read: bool = False) -> None:
    kind = {413: "RequestTooLarge", 429: "TooManyRequests", 503: "Busy"}[status]
    body = json.dumps({"detail": detail, "error": kind}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    if status != 413:
        headers.append((b"retry-after", b"1"))
    if not body_read:  # the unread rest of the body: close rather than read it
        headers.append((b"connection", b"close"))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


def server_config(
    app: ASGIApp, host: str, port: int, limits: ServerLimits, **kwargs: Any
) -> uvicorn.Config:
    """A uvicorn config that serves ``app`` within ``limits`` (wrap the app in
    ``RequestLimits`` too, or build it with ``limit``)."""
    return uvicorn.Config(
        app,
        host=host,
        port=port,
        http=bounded_protocol(limits),
        timeout_keep_alive=max(1, math.ceil(limits.keep_alive_s)),
        **kwargs,
    )


def limit_responses(limits: ServerLimits) -> dict[int | str, dict[str, Any]]:
    """The answers ``limits`` give any request but ``/health``'s, for its OpenAPI
    ``responses`` (FastAPI's form: a model and a description per status)."""
    retry = {"Retry-After": {"description": "seconds to wait", "schema": {"type": "integer"}}}
    return {
        408: {
            "model": Refusal,
            "description": f"headers not in within {limits.header_timeout_s:g} s, or a body "
            f"below {limits.min_body_rate:,} bytes/s after its first {limits.body_grace_s:g} s "
            f"or not in within {limits.body_timeout_s:g} s (the connection is closed)",
        },
        413: {
            "model": Refusal,
            "description": f"a body above {limits.max_body_bytes:,} bytes",
        },
        429: {
            "model": Refusal,
            "description": f"{limits.max_requests_per_client} requests of this client "
            "address in progress already",
            "headers": retry,
        },
        503: {
            "model": Refusal,
            "description": f"{limits.max_requests} requests in progress already, bodies of "
            f"{limits.max_body_total_bytes:,} bytes held, or {limits.max_connections} "
            "connections open",
            "headers": retry,
        },
    }


def document_limits(app: Any, limits: ServerLimits, exempt: frozenset[str] = HEALTH) -> None:
    """Add ``limit_responses`` to every operation of ``app``'s OpenAPI document (a FastAPI
    app) but those of ``exempt`` paths, where the operation does not document the status."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return dict(app.openapi_schema)
        doc: dict[str, Any] = build()
        schemas = doc.setdefault("components", {}).setdefault("schemas", {})
        schemas.setdefault("Refusal", Refusal.model_json_schema())
        body = {"application/json": {"schema": {"$ref": "#/components/schemas/Refusal"}}}
        for path, operations in doc.get("paths", {}).items():
            if path in exempt:
                continue
            for operation in operations.values():
                for code, r in limit_responses(limits).items():
                    entry = {"description": r["description"], "content": body}
                    if "headers" in r:
                        entry["headers"] = r["headers"]
                    operation.setdefault("responses", {}).setdefault(str(code), entry)
        app.openapi_schema = doc
        return doc

    app.openapi = openapi
