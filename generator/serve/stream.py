"""ZeroMQ: the PUSH stream of training batches and the request/reply renderer.

The stream renders batches from the training scenes and sends them as batch
frames (``protocols.frames``) on a PUSH socket with a bounded high-water mark:
when the trainer is slow, ``send`` blocks and the generator stops rendering, so
memory stays bounded. The socket connects (the default: many replicas feed one
trainer that binds) or binds. Images are sent without copying: each batch is
rendered into a pool buffer that is reused only once ZeroMQ reports it sent.

The render server answers ``RenderRequest`` frames on a REP socket: explicit
poses on one scene, or a seeded evaluation set drawn from the test scenes; and
``OverviewRequest`` frames with a scene's thumbnail, so that a trainer-side plot
draws footprints without opening the region itself.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections import Counter, OrderedDict
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt
import zmq
from zmq.utils.monitor import recv_monitor_message

from generator.errors import GeneratorError, UnknownSceneError
from generator.render.context import RenderContext
from generator.render.looks import only_clouds
from generator.render.renderer import Renderer, overview
from generator.scenes.regions import Region
from generator.serve.batches import BatchMaker, batch_seeds, eval_seeds, make_header
from protocols import (
    Camera,
    FrameError,
    OverviewHeader,
    OverviewRequest,
    RenderRequest,
    SampleInfo,
    Split,
    decode_request,
    encode_batch,
    encode_error,
    encode_overview,
    poses_array,
)
from protocols.curve import CurveKeys, secure
from protocols.frames import MAX_HEADER_BYTES
from protocols.throttle import Throttle

log = logging.getLogger("hinted.stream")
UNDELIVERED_S = 30.0
"""A replica that has delivered no batch this long after starting says so (then every 300 s)."""
MAX_CAMERAS = 8
"""Batch makers the render server keeps (one per distinct split and camera; LRU)."""
MAX_REPLY_BYTES = 512 * 2**20
"""The largest reply the render server renders by default (a 4,096-crop evaluation set at
224 x 224 is 588 MiB: ask for it in chunks, as ``request_eval_set`` does)."""


@dataclass
class StreamStats:
    """Counters shared by the stream, the log and ``/health``; updated from one thread."""

    started: float = field(default_factory=time.monotonic)
    batches: int = 0
    crops: int = 0
    blocked_s: float = 0.0
    render_s: float = 0.0
    requests: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    stopped: dict[str, str] = field(default_factory=dict)  # serving thread -> why it stopped
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def failed(self, name: str, why: str) -> None:
        """A serving thread stopped on an error: /health says so (503) from now on."""
        with self._lock:
            self.stopped[name] = why

    def add_batch(self, crops: int, render_s: float, blocked_s: float) -> None:
        with self._lock:
            self.batches += 1
            self.crops += crops
            self.render_s += render_s
            self.blocked_s += blocked_s

    def reject(self, reason: str) -> None:
        with self._lock:
            self.rejected[reason] += 1

    def snapshot(self) -> dict[str, object]:
        with self._lock:
            up = time.monotonic() - self.started
            return {
                "uptime_s": round(up, 1),
                "batches_sent": self.batches,
                "crops_sent": self.crops,
                "crops_per_s": round(self.crops / up, 1) if up > 0 else 0.0,
                "render_s": round(self.render_s, 2),
                "blocked_s": round(self.blocked_s, 2),
                "requests_served": self.requests,
                "rejected": dict(self.rejected),
                "stopped": dict(self.stopped),
            }


@dataclass(frozen=True)
class SocketOptions:
    address: str
    bind: bool = False
    hwm: int = 4  # batches queued before send blocks
    sndbuf: int = 0  # kernel buffer bytes; 0 keeps the OS default
    linger_ms: int = 0
    # CURVE keys; a bound socket is the server and needs the context's authenticator
    curve: CurveKeys | None = None
    # inbound messages larger than this drop their connection before they are allocated
    max_message_bytes: int = -1


HANDSHAKE_FAILURES: dict[int, str] = {
    zmq.EVENT_HANDSHAKE_FAILED_AUTH: "refused this generator's key (not in the trainer's peers folder)",
    zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL: "failed the handshake (a wrong server key, or CURVE on one side only)",
    zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL: "failed the handshake (a wrong server key, or CURVE on one side only)",
}


def _open(ctx: zmq.Context[zmq.Socket[bytes]], kind: int, opts: SocketOptions) -> zmq.Socket[bytes]:
    sock = ctx.socket(kind)
    sock.setsockopt(zmq.LINGER, opts.linger_ms)
    if opts.max_message_bytes > 0:
        sock.setsockopt(zmq.MAXMSGSIZE, opts.max_message_bytes)
    if kind == zmq.PUSH:
        sock.setsockopt(zmq.SNDHWM, opts.hwm)
        # Queue batches only on connections whose handshake has completed. Without this, a
        # batch queued to a peer that then refuses the handshake is dropped and its buffer
        # freed, which a zero-copy tracker cannot tell from a delivery.
        sock.setsockopt(zmq.IMMEDIATE, 1)
        if opts.sndbuf:
            sock.setsockopt(zmq.SNDBUF, opts.sndbuf)
    if opts.curve is not None:
        secure(sock, opts.curve, server=opts.bind)
    try:
        if opts.bind:
            sock.bind(opts.address)
        else:
            sock.connect(opts.address)
    except zmq.ZMQError as e:
        sock.close(0)
        verb = "bind" if opts.bind else "connect"
        raise GeneratorError(
            f"cannot {verb} {opts.address!r}: {e}; check the address and port"
        ) from e
    return sock


class SampleStream:
    """Renders training batches and pushes them until stopped (or ``max_batches`` are sent)."""

    def __init__(
        self,
        maker: BatchMaker,
        socket_opts: SocketOptions,
        *,
        batch_size: int = 64,
        stream_seed: int = 0,
        replica: str,
        max_batches: int | None = None,
        log_interval_s: float = 10.0,
        flush_ms: int = 30_000,
        stats: StreamStats | None = None,
        context: zmq.Context[zmq.Socket[bytes]] | None = None,
    ) -> None:
        self.maker = maker
        self.flush_ms = flush_ms
        self.opts = socket_opts
        self.batch_size = batch_size
        self.stream_seed = stream_seed
        self.replica = replica
        self.max_batches = max_batches
        self.log_interval_s = log_interval_s
        self.stats = stats or StreamStats()
        self.ctx = context or zmq.Context.instance()
        cam = maker.camera
        # hwm batches may sit in the queue and one more in flight: that many buffers plus two
        self._pool = [
            np.empty((batch_size, cam.height, cam.width, 3), np.uint8)
            for _ in range(socket_opts.hwm + 2)
        ]
        self._trackers: list[zmq.MessageTracker | None] = [None] * len(self._pool)
        self.refused = 0  # handshakes the trainer refused, as logged (at most one a minute)
        self._refused_logged = -math.inf
        self._started, self._delivered, self._undelivered_warned = time.monotonic(), False, 0.0

    def _buffer(self, i: int, stop: threading.Event) -> npt.NDArray[np.uint8] | None:
        k = i % len(self._pool)
        tracker = self._trackers[k]
        while tracker is not None and not tracker.done:
            if stop.is_set():
                return None
            self._check_delivery()
            with contextlib.suppress(zmq.NotDone):
                tracker.wait(0.1)
        return self._pool[k]

    def run(self, stop: threading.Event | None = None) -> int:
        """Send batches; returns how many were sent."""
        stop = stop or threading.Event()
        sock = _open(self.ctx, zmq.PUSH, self.opts)
        # The connection's events matter with CURVE (a refused key). Without it there is no
        # monitor: a monitored PUSH socket that lingers to flush zero-copy batches crashed
        # libzmq 4.3.5 ("Bad address", tcp.cpp:227) in benchmarks/service_bench.py.
        monitor = (
            sock.get_monitor_socket(
                zmq.EVENT_HANDSHAKE_SUCCEEDED | zmq.EVENT_DISCONNECTED | sum(HANDSHAKE_FAILURES)
            )
            if self.opts.curve is not None
            else None
        )
        sent, last_log = 0, time.monotonic()
        self._started, self._delivered, self._undelivered_warned = time.monotonic(), False, 0.0
        log.info(
            "stream %s: replica %s, seed %d, %s %s, batches of %d",
            self.maker.region.name,
            self.replica,
            self.stream_seed,
            "bound to" if self.opts.bind else "connected to",
            self.opts.address,
            self.batch_size,
        )
        try:
            while not stop.is_set() and (self.max_batches is None or sent < self.max_batches):
                buf = self._buffer(sent, stop)
                if buf is None:
                    break
                t0 = time.perf_counter()
                seeds = batch_seeds(self.stream_seed, self.replica, sent, self.batch_size)
                header, poses = self.maker.batch(
                    seeds, buf, replica=self.replica, sequence=sent, stream_seed=self.stream_seed
                )
                t1 = time.perf_counter()
                parts = encode_batch(header, buf, poses)
                # Wait for room in the queue: this is the back-pressure, timed and interruptible.
                # The send never blocks: a peer can go away between the poll and the send.
                tracker = None
                while tracker is None and not stop.is_set():
                    self._events(monitor)
                    self._check_delivery()
                    if not sock.poll(100, zmq.POLLOUT):
                        continue
                    frame = zmq.Frame(parts[1], copy=False, track=True)
                    with contextlib.suppress(zmq.Again):
                        sock.send_multipart(
                            [parts[0], frame, parts[2]], copy=False, flags=zmq.NOBLOCK
                        )
                        tracker = frame.tracker
                if tracker is None:
                    break
                t2 = time.perf_counter()
                self._trackers[sent % len(self._pool)] = tracker
                sent += 1
                self.stats.add_batch(self.batch_size, t1 - t0, t2 - t1)
                now = time.monotonic()
                if now - last_log >= self.log_interval_s:
                    s = self.stats.snapshot()
                    log.info(
                        "sent %d batches, %.0f crops/s, blocked %.1f s on back-pressure",
                        s["batches_sent"],
                        s["crops_per_s"],
                        s["blocked_s"],
                    )
                    last_log = now
        finally:
            # A finished stream lingers to deliver what is queued; a stopped one drops it.
            # The buffers are lent to ZeroMQ without copying: terminate the context before
            # the process exits (the CLI does), so that no send outlives them.
            if monitor is not None:
                with contextlib.suppress(zmq.ZMQError):  # a context terminated under us
                    sock.disable_monitor()
                monitor.close(0)
            sock.close(self.flush_ms if not stop.is_set() else self.opts.linger_ms)
        return sent

    def _check_delivery(self) -> None:
        """Say so when no batch has left this process since it started: a trainer that is
        not there, or one that refuses the handshake (CURVE on its side only) without a word,
        since the peer that refuses is the only one told."""
        if self._delivered:
            return
        self._delivered = any(t is not None and t.done for t in self._trackers)
        now = time.monotonic()
        if self._delivered or now - self._started < UNDELIVERED_S:
            return
        if now - self._undelivered_warned >= 10 * UNDELIVERED_S:
            self._undelivered_warned = now
            log.warning(
                "no batch has reached a trainer at %s in %.0f s: is one running there? If it "
                "uses CURVE (hinted-farm keys), this replica needs HINTED_CURVE_KEYS too",
                self.opts.address,
                now - self._started,
            )

    def _events(self, monitor: zmq.Socket[bytes] | None) -> None:
        """Log the connection's life: the trainer reached, lost, or refusing this replica."""
        while monitor is not None and monitor.poll(0):
            ev = recv_monitor_message(monitor)
            kind, now = ev["event"], time.monotonic()
            if kind == zmq.EVENT_HANDSHAKE_SUCCEEDED:
                log.info("connected to the trainer at %s", self.opts.address)
            elif kind == zmq.EVENT_DISCONNECTED:
                log.info("the trainer at %s went away; reconnecting", self.opts.address)
            elif kind in HANDSHAKE_FAILURES and now - self._refused_logged > 60:
                self.refused += 1
                self._refused_logged = now
                log.error(
                    "the trainer at %s %s; check HINTED_CURVE_KEYS (hinted-farm keys)",
                    self.opts.address,
                    HANDSHAKE_FAILURES[kind],
                )


class RenderServer:
    """Answers render requests on a REP socket until stopped."""

    def __init__(
        self,
        region: Region,
        render: RenderContext,
        socket_opts: SocketOptions,
        *,
        max_count: int = 4096,
        max_reply_bytes: int = MAX_REPLY_BYTES,
        stats: StreamStats | None = None,
        context: zmq.Context[zmq.Socket[bytes]] | None = None,
    ) -> None:
        self.max_reply_bytes = max_reply_bytes
        self.throttle = Throttle(log)
        self.region = region
        self.render = render
        self.camera = render.camera  # the default; a request may name its own
        self.opts = socket_opts
        self.max_count = max_count
        self.stats = stats or StreamStats()
        self.ctx = context or zmq.Context.instance()
        self._makers: OrderedDict[tuple[Split, Camera, tuple[float, float] | None], BatchMaker] = (
            OrderedDict()
        )
        self.endpoint = socket_opts.address
        self._sock: zmq.Socket[bytes] | None = None

    def _maker(
        self, split: Split, camera: Camera, clouds: tuple[float, float] | None = None
    ) -> BatchMaker:
        """The batch maker of a (split, camera, clouds), from a small LRU cache: every
        distinct camera a client asks for costs a sampler, and clients may ask for many. An
        evaluation set takes none of the training looks, only the clouds it asks for."""
        key = (split, camera, clouds)
        maker = self._makers.pop(key, None)
        if maker is None:
            looks = only_clouds(clouds, self.render.augmentation) if clouds is not None else None
            ctx = replace(self.render, camera=camera, augmentation=looks)
            maker = BatchMaker(self.region, ctx, split=split)
        self._makers[key] = maker  # most recent last
        while len(self._makers) > MAX_CAMERAS:
            self._makers.pop(next(iter(self._makers)))
        return maker

    def _refuse(self, reason: str, message: str, request_id: str = "") -> list[bytes | memoryview]:
        self.stats.reject(reason)
        self.throttle.warn(reason, "refused a render request (%s): %s", reason, message)
        return list(encode_error(reason, message, request_id))

    def handle(self, parts: list[zmq.Frame]) -> list[bytes | memoryview]:
        """One request's reply frames: a batch, or an error naming what was wrong. Never
        raises: whatever one request causes is counted and answered, and the next is served."""
        try:
            req = decode_request(parts)
        except FrameError as e:
            return self._refuse(e.reason, str(e))
        except Exception as e:  # a decode failure FrameError does not cover: still one request
            log.exception("decoding a render request failed")
            return self._refuse("internal", f"{type(e).__name__}: {str(e)[:200]}")
        try:
            self._check_size(req)
            if isinstance(req, OverviewRequest):
                return self._overview(req)
            return self._render(req)
        except UnknownSceneError as e:
            return self._refuse("unknown-scene", str(e), req.request_id)
        except MemoryError:
            return self._refuse(
                "too-large", "not enough memory for this reply; ask for fewer or smaller crops",
                req.request_id,
            )  # fmt: skip
        except (GeneratorError, ValueError) as e:
            return self._refuse("bad-request", str(e), req.request_id)
        except Exception as e:
            log.exception("render request %r failed", req.request_id)
            return self._refuse("internal", f"{type(e).__name__}: {str(e)[:200]}", req.request_id)

    def _check_size(self, req: RenderRequest | OverviewRequest) -> None:
        """Refuse a reply larger than ``max_reply_bytes`` before rendering any of it."""
        if isinstance(req, OverviewRequest):
            n, (w, h) = 1, (req.max_side, req.max_side)
        else:
            camera = req.camera or self.camera
            n = len(req.poses) if req.poses is not None else (req.count or 0)
            w, h = camera.width, camera.height
            if n > self.max_count:
                raise ValueError(
                    f"{n} crops is above this server's limit of {self.max_count} per request"
                )
        size = n * w * h * 3
        if size > self.max_reply_bytes:
            raise ValueError(
                f"the reply would be {size / 2**20:.0f} MiB ({n} x {w} x {h} x 3), above this "
                f"server's limit of {self.max_reply_bytes / 2**20:.0f} MiB; ask for fewer or "
                "smaller crops in each request"
            )

    def _overview(self, req: OverviewRequest) -> list[bytes | memoryview]:
        scene = self.region.scene(req.scene_id)
        img = overview(scene, req.max_side)
        header = OverviewHeader(
            request_id=req.request_id, scene=scene.descriptor, image_shape=img.shape
        )
        return encode_overview(header, img)

    def _render(self, req: RenderRequest) -> list[bytes | memoryview]:
        camera = req.camera or self.camera
        if req.poses is not None and req.scene_id is not None:
            images = Renderer(
                self.region.scene(req.scene_id), self.render.with_camera(camera)
            ).render_batch(req.poses, max_invalid=self.render.max_invalid)
            samples = [SampleInfo(scene_id=req.scene_id, seed=0) for _ in req.poses]
            header = make_header(
                self.region.name,
                samples,
                camera,
                "render-server",
                0,
                request_id=req.request_id,
                crs=self.region.grid.crs,
            )
            return encode_batch(header, images, poses_array(req.poses))
        assert req.seed is not None and req.count is not None
        maker = self._maker(req.split, camera, req.clouds)
        out = np.empty((req.count, camera.height, camera.width, 3), np.uint8)
        header, poses = maker.batch(
            eval_seeds(req.seed, req.count),
            out,
            replica="render-server",
            sequence=0,
            stream_seed=req.seed,
            request_id=req.request_id,
            even=True,  # an evaluation set covers every test scene equally
        )
        return encode_batch(header, out, poses)

    def open(self) -> None:
        """Bind the reply socket now, in the caller's thread: a service starts its server this
        way so that an address it cannot bind fails the start (``GeneratorError``) rather
        than a thread that dies behind a healthy process. ``run`` then serves on it (a socket
        moves to the serving thread once, as ZeroMQ allows)."""
        if self._sock is not None:
            return
        opts = self.opts
        if opts.max_message_bytes <= 0:  # a request is one JSON part
            opts = replace(opts, max_message_bytes=MAX_HEADER_BYTES + 65536)
        self._sock = _open(self.ctx, zmq.REP, opts)
        # the bound address, with the port filled in when the address asked for "*"
        self.endpoint = (
            self._sock.getsockopt_string(zmq.LAST_ENDPOINT) if self.opts.bind else self.opts.address
        )
        log.info("render server on %s", self.endpoint)

    def close(self) -> None:
        """Close a socket ``open`` bound that ``run`` never took (a start that failed later)."""
        if self._sock is not None:
            self._sock.close(0)
            self._sock = None

    def run(
        self, stop: threading.Event | None = None, ready: threading.Event | None = None
    ) -> None:
        stop = stop or threading.Event()
        try:
            self.open()
        except Exception as e:  # unbindable, and not opened first: /health must say so
            self.stats.failed("render-server", f"{type(e).__name__}: {e}")
            raise
        sock = self._sock
        assert sock is not None
        if ready is not None:
            ready.set()
        try:
            while not stop.is_set():
                if not sock.poll(100, zmq.POLLIN):
                    continue
                parts = sock.recv_multipart(copy=False)
                reply = self.handle(parts)
                sock.send_multipart(reply, copy=False)
                with self.stats._lock:
                    self.stats.requests += 1
        except Exception as e:  # the socket itself failed: /health must say so
            log.exception("the render server stopped")
            self.stats.failed("render-server", f"{type(e).__name__}: {e}")
            raise
        finally:
            sock.close(self.opts.linger_ms)
            self._sock = None
