"""The stream end to end on 127.0.0.1 random ports, and the request/reply renderer.

Every receive has a timeout; every socket closes with linger 0.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zmq

from generator.render.context import RenderContext
from generator.render.renderer import Renderer
from generator.scenes.regions import Region
from generator.serve.batches import BatchMaker
from generator.serve.stream import RenderServer, SampleStream, SocketOptions, StreamStats
from protocols import (
    Batch,
    Camera,
    Pose,
    RemoteError,
    RenderRequest,
    Split,
    decode_batch,
    decode_reply,
    encode_request,
    poses_from_array,
)
from tests.conftest import small_region
from trainer.errors import NoDataError

CAM = Camera(width=64, height=48)
ALT = (300.0, 400.0)
TIMEOUT_MS = 20_000


@pytest.fixture(scope="module")
def region(tmp_path_factory: pytest.TempPathFactory) -> Region:
    return small_region(tmp_path_factory, n_dates=3)


def pull(
    ctx: zmq.Context[zmq.Socket[bytes]], hwm: int = 1000, rcvbuf: int = 0
) -> tuple[zmq.Socket[bytes], str]:
    sock = ctx.socket(zmq.PULL)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVHWM, hwm)
    if rcvbuf:
        sock.setsockopt(zmq.RCVBUF, rcvbuf)
    port = sock.bind_to_random_port("tcp://127.0.0.1")
    return sock, f"tcp://127.0.0.1:{port}"


def receive(sock: zmq.Socket[bytes], n: int) -> list[Batch]:
    out = []
    for _ in range(n):
        assert sock.poll(TIMEOUT_MS), "no batch within the timeout"
        out.append(decode_batch(sock.recv_multipart(copy=False)))
    return out


def start(stream: SampleStream) -> tuple[threading.Thread, threading.Event]:
    stop = threading.Event()
    t = threading.Thread(target=stream.run, args=(stop,), daemon=True)
    t.start()
    return t, stop


def stream_of(
    region: Region, address: str, ctx: zmq.Context[zmq.Socket[bytes]], replica: str, **kw: object
) -> SampleStream:
    maker = BatchMaker(region, RenderContext(CAM, ALT), split=Split.train)
    opts = SocketOptions(address, hwm=int(kw.pop("hwm", 4)), sndbuf=int(kw.pop("sndbuf", 0)))  # type: ignore[call-overload]
    return SampleStream(
        maker, opts, batch_size=int(kw.pop("batch_size", 5)), replica=replica, context=ctx, **kw
    )  # type: ignore[arg-type]


def test_stream_delivers_batches_from_training_scenes(region: Region, ctx) -> None:  # type: ignore[no-untyped-def]
    sock, addr = pull(ctx)
    stream = stream_of(region, addr, ctx, "replica-a", max_batches=4, stream_seed=1)
    t, _ = start(stream)
    batches = receive(sock, 4)
    t.join(10)
    train_ids = {s.id for s in region.split(Split.train)}
    for i, b in enumerate(batches):
        h = b.header
        assert (h.sequence, h.replica, h.stream_seed, h.region) == (i, "replica-a", 1, region.name)
        assert b.images.shape == (5, 48, 64, 3) and b.poses.shape == (5, 4)
        assert {s.scene_id for s in h.samples} <= train_ids
        assert h.camera == CAM  # the footprint's size travels with the frame
        for k, (s, pose) in enumerate(zip(h.samples, poses_from_array(b.poses), strict=True)):
            assert ALT[0] <= pose.altitude <= ALT[1]
            # the pixels are the renderer's for that scene and the pose of the pose array
            expected = Renderer(region.scene(s.scene_id), RenderContext(CAM)).render(pose)
            assert np.array_equal(b.images[k], expected)
    assert stream.stats.batches == 4 and stream.stats.crops == 20


def test_two_replicas_never_send_the_same_samples_and_a_seed_replays(region: Region, ctx) -> None:  # type: ignore[no-untyped-def]
    sock, addr = pull(ctx)
    for rid in ("host-1-aaaa", "host-2-bbbb"):
        start(stream_of(region, addr, ctx, rid, max_batches=3))
    batches = receive(sock, 6)
    seeds = [s.seed for b in batches for s in b.header.samples]
    poses = {tuple(p) for b in batches for p in b.poses}
    assert len(set(seeds)) == len(seeds) == 30 and len(poses) == 30
    assert {b.header.replica for b in batches} == {"host-1-aaaa", "host-2-bbbb"}
    # the same identity and seed reproduce the same batches, pixel for pixel
    sock2, addr2 = pull(ctx)
    start(stream_of(region, addr2, ctx, "host-1-aaaa", max_batches=3))
    again = receive(sock2, 3)
    first = sorted(
        (b for b in batches if b.header.replica == "host-1-aaaa"), key=lambda b: b.header.sequence
    )
    for a, b in zip(first, again, strict=True):
        assert a.header == b.header and np.array_equal(a.images, b.images)


def test_stalled_receiver_makes_the_sender_block(region: Region, ctx) -> None:  # type: ignore[no-untyped-def]
    # Small kernel buffers, so that only ZeroMQ's high-water marks hold batches (each ~9 kB
    # per image, 20 images: 184 kB per batch, larger than both socket buffers).
    sock, addr = pull(ctx, hwm=2, rcvbuf=16384)
    stream = stream_of(region, addr, ctx, "slow", hwm=2, sndbuf=16384, batch_size=20)
    t, stop = start(stream)
    assert sock.poll(TIMEOUT_MS)
    # wait until the count stops moving: the sender is blocked, not dropping or buffering
    last, stable_since = -1, time.monotonic()
    deadline = time.monotonic() + 60
    while time.monotonic() - stable_since < 2.0:
        assert time.monotonic() < deadline, "the sender never blocked"
        n = stream.stats.batches
        if n != last:
            last, stable_since = n, time.monotonic()
        time.sleep(0.05)
    assert stream.stats.batches <= 2 + 2 + 1  # send HWM + receive HWM (+ the one in the pipe)
    assert t.is_alive()
    # reading resumes the stream
    receive(sock, stream.stats.batches + 2)
    stop.set()
    t.join(10)
    assert not t.is_alive() and stream.stats.blocked_s > 1.0


@pytest.fixture
def server(region: Region, ctx) -> Iterator[tuple[zmq.Socket[bytes], RenderServer]]:  # type: ignore[no-untyped-def]
    opts = SocketOptions("tcp://127.0.0.1:*", bind=True)  # a random free port
    srv = RenderServer(region, RenderContext(CAM, ALT), opts, stats=StreamStats(), context=ctx)
    stop, ready = threading.Event(), threading.Event()
    t = threading.Thread(target=srv.run, args=(stop, ready), daemon=True)
    t.start()
    assert ready.wait(10)
    req = ctx.socket(zmq.REQ)
    req.setsockopt(zmq.LINGER, 0)
    req.setsockopt(zmq.RCVTIMEO, TIMEOUT_MS)
    req.connect(srv.endpoint)
    yield req, srv
    stop.set()
    t.join(10)
    req.close(0)


def ask(req: zmq.Socket[bytes], request: RenderRequest | list[bytes]) -> Batch:
    req.send_multipart(encode_request(request) if isinstance(request, RenderRequest) else request)
    return decode_reply(req.recv_multipart(copy=False))


def test_render_server_renders_explicit_poses(region: Region, server) -> None:  # type: ignore[no-untyped-def]
    req, _ = server
    scene = region.scenes[1]
    x0, y0 = scene.descriptor.bounds.left + 2000, scene.descriptor.bounds.top - 2000
    poses = (
        Pose(x=x0, y=y0, altitude=350, yaw=0.3),
        Pose(x=x0 + 500, y=y0 - 300, altitude=320, yaw=-2.0),
    )
    b = ask(req, RenderRequest(scene_id=scene.id, poses=poses, request_id="r1"))
    assert b.header.request_id == "r1" and b.images.shape == (2, 48, 64, 3)
    assert np.array_equal(b.images, Renderer(scene, RenderContext(CAM)).render_batch(poses))


def test_render_server_draws_a_fixed_evaluation_set_from_test_scenes(
    region: Region, server
) -> None:  # type: ignore[no-untyped-def]
    req, _ = server
    a = ask(req, RenderRequest(seed=5, count=12))
    b = ask(req, RenderRequest(seed=5, count=12))
    c = ask(req, RenderRequest(seed=6, count=12))
    assert a.header.samples == b.header.samples and np.array_equal(a.images, b.images)
    assert a.header.samples != c.header.samples
    test_ids = {s.id for s in region.split(Split.test)}
    assert {s.scene_id for s in a.header.samples} <= test_ids
    # spread evenly over the test scenes
    counts = [sum(s.scene_id == t for s in a.header.samples) for t in test_ids]
    assert len(test_ids) == 2 and max(counts) - min(counts) <= 1
    big = ask(req, RenderRequest(seed=5, count=3, camera=Camera(width=32, height=32)))
    assert big.images.shape == (3, 32, 32, 3)


def test_render_server_sends_a_scene_overview_spanning_its_bounds(region: Region, server) -> None:  # type: ignore[no-untyped-def]
    from generator.render.renderer import overview
    from trainer.data.stream import request_overview

    _, srv = server
    scene = region.scenes[1]
    got = request_overview(srv.endpoint, scene.id, max_side=96, timeout_s=20)
    assert got.header.scene == scene.descriptor  # the bounds: where the image's corners lie
    assert max(got.image.shape[:2]) == 96 and got.image.shape[2] == 3
    assert np.array_equal(got.image, overview(scene, 96))
    with pytest.raises(NoDataError, match=r"unknown-scene.*no scene 'nope'"):
        request_overview(srv.endpoint, "nope", timeout_s=20)


def test_render_server_answers_bad_requests_with_reasons(region: Region, server) -> None:  # type: ignore[no-untyped-def]
    req, srv = server
    with pytest.raises(RemoteError, match=r"unknown-scene.*no scene 'nope'"):
        ask(req, RenderRequest(scene_id="nope", poses=(Pose(x=0, y=0, altitude=300),)))
    scene = region.scenes[0]
    outside = Pose(x=scene.descriptor.bounds.left, y=scene.descriptor.bounds.top, altitude=300)
    with pytest.raises(RemoteError, match="footprint leaves scene"):
        ask(req, RenderRequest(scene_id=scene.id, poses=(outside,)))
    with pytest.raises(RemoteError, match="wrong-version"):
        ask(req, [b'{"version": 7, "kind": "render"}'])
    with pytest.raises(RemoteError, match="bad-json"):
        ask(req, [b"\xff garbage"])
    assert srv.stats.rejected["wrong-version"] == 1 and srv.stats.rejected["bad-json"] == 1
    # and it still serves
    assert ask(req, RenderRequest(seed=1, count=2)).images.shape[0] == 2
