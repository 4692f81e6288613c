"""CURVE keys and authentication, and the trainer following its replicas, on 127.0.0.1."""

from __future__ import annotations

import contextlib
import logging
import shutil
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zmq

from generator.render.context import RenderContext
from generator.scenes.regions import Region
from generator.serve.batches import BatchMaker
from generator.serve.stream import RenderServer, SampleStream, SocketOptions
from orchestration.farm import main as farm_main
from protocols import Camera, Split
from protocols.curve import CurveError, create_keys, load_keys, start_authenticator
from tests.conftest import small_region
from trainer.data.stream import StreamSource, request_eval_set
from trainer.errors import NoDataError

CAMERA = Camera(width=32, height=32)


def wait_for(cond: Callable[[], bool], what: str, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.05)


@pytest.fixture(scope="module")
def region(tmp_path_factory: pytest.TempPathFactory) -> Region:
    return small_region(tmp_path_factory, n_dates=2)


def start_stream(
    region: Region, ctx: zmq.Context[zmq.Socket[bytes]], opts: SocketOptions, replica: str
) -> tuple[SampleStream, threading.Event, threading.Thread]:
    maker = BatchMaker(region, RenderContext(CAMERA, (300.0, 400.0)), split=Split.train)
    stream = SampleStream(maker, opts, batch_size=4, replica=replica, context=ctx)
    stop = threading.Event()
    t = threading.Thread(target=stream.run, args=(stop,), daemon=True)
    t.start()
    return stream, stop, t


def test_keys_command_lays_out_each_side_and_never_overwrites(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert farm_main(["keys", str(tmp_path / "k")]) == 0
    trainer, generator = load_keys(tmp_path / "k" / "trainer"), load_keys(tmp_path / "k/generator")
    assert trainer.server_key == generator.public and generator.server_key == trainer.public
    assert (tmp_path / "k/trainer/trainer.key_secret").stat().st_mode & 0o077 == 0
    assert not list((tmp_path / "k/generator").rglob("trainer.key_secret"))  # no peer secrets
    out = capsys.readouterr().out
    assert "hinted-train --curve-keys" in out and trainer.secret.decode() not in out
    assert trainer.secret.decode() not in repr(trainer)
    assert farm_main(["keys", str(tmp_path / "k")]) == 1
    assert "never overwritten" in capsys.readouterr().err


def test_key_folder_errors_name_the_folder(tmp_path: Path) -> None:
    with pytest.raises(CurveError, match=r"does not exist; create keys with: hinted-farm keys"):
        load_keys(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CurveError, match=r"empty holds 0 \*.key_secret files"):
        load_keys(tmp_path / "empty")
    sides = create_keys(tmp_path / "k")
    shutil.rmtree(sides["trainer"] / "peers")
    with pytest.raises(CurveError, match=r"peers holds no public key"):
        load_keys(sides["trainer"])
    (sides["generator"] / "generator.key_secret").write_text("garbage")
    with pytest.raises(CurveError, match=r"cannot read the CURVE keys in .*generator"):
        load_keys(sides["generator"])


def test_curve_stream_accepts_the_farm_key_and_refuses_another(
    tmp_path: Path,
    region: Region,
    ctx: zmq.Context[zmq.Socket[bytes]],
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO)
    good, other = create_keys(tmp_path / "farm"), create_keys(tmp_path / "other")
    # an intruder that knows the trainer's public key but holds a key pair of its own
    intruder = tmp_path / "intruder"
    shutil.copytree(other["generator"], intruder)
    shutil.copy(good["generator"] / "peers/trainer.key", intruder / "peers/trainer.key")
    src = StreamSource(
        "tcp://127.0.0.1:*", timeout_s=30, curve=load_keys(good["trainer"]), context=ctx
    )
    streams = []
    try:
        bad = start_stream(
            region,
            ctx,
            SocketOptions(src.endpoint, curve=load_keys(intruder)),
            "intruder",
        )
        streams.append(bad)
        wait_for(lambda: src.refused >= 1 and bad[0].refused >= 1, "the refused handshake")
        assert src.received == 0
        assert "refused this generator's key" in caplog.text
        assert "its key is not in the trainer's peers folder" in caplog.text
        # a generator without CURVE at all does not get in either
        plain = start_stream(region, ctx, SocketOptions(src.endpoint), "plain")
        streams.append(plain)
        wait_for(lambda: src.refused >= 2, "the plain generator's refused handshake")
        ok = start_stream(
            region, ctx, SocketOptions(src.endpoint, curve=load_keys(good["generator"])), "ok"
        )
        streams.append(ok)
        got = [src.next() for _ in range(3)]
        assert all(b.images.shape == (4, 32, 32, 3) for b in got)
        assert set(src.last_seen) == {"ok"}  # only the authorized replica's batches arrived
    finally:
        for _, stop, _t in streams:
            stop.set()
        for _, _stop, t in streams:
            t.join(10)
        src.close()


def test_curve_render_server_serves_the_trainer_key_only(
    tmp_path: Path,
    region: Region,
    ctx: zmq.Context[zmq.Socket[bytes]],
    caplog: pytest.LogCaptureFixture,
) -> None:
    sides = create_keys(tmp_path / "farm")
    gen_keys = load_keys(sides["generator"])
    auth = start_authenticator(ctx, gen_keys)
    server = RenderServer(
        region,
        RenderContext(CAMERA, (300.0, 400.0)),
        SocketOptions("tcp://127.0.0.1:*", bind=True, curve=gen_keys),
        context=ctx,
    )
    stop, ready = threading.Event(), threading.Event()
    t = threading.Thread(target=server.run, args=(stop, ready), daemon=True)
    t.start()
    try:
        assert ready.wait(10)
        with caplog.at_level("INFO", logger="hinted.data"):
            b = request_eval_set(
                server.endpoint, 7, 6, timeout_s=20, curve=load_keys(sides["trainer"]), chunk=4
            )
        assert b.images.shape == (6, 32, 32, 3)
        # progress, one line per chunk: a large set is not a silent minute
        assert "evaluation set: 4 of 6 crops" in caplog.text
        assert "evaluation set: 6 of 6 crops" in caplog.text
        with pytest.raises(NoDataError, match="did not answer the evaluation set within 2 s"):
            request_eval_set(server.endpoint, 7, 6, timeout_s=2)  # no CURVE: no answer
    finally:
        stop.set()
        t.join(10)
        auth.stop()


def test_source_follows_replicas_leaving_and_joining(
    region: Region, ctx: zmq.Context[zmq.Socket[bytes]], caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO)
    src = StreamSource("tcp://127.0.0.1:*", timeout_s=30, replica_timeout_s=1.0, context=ctx)
    a = b = None
    try:
        a = start_stream(region, ctx, SocketOptions(src.endpoint), "replica-a")
        b = start_stream(region, ctx, SocketOptions(src.endpoint), "replica-b")

        def drain_until(cond: Callable[[], bool], what: str) -> None:
            deadline = time.monotonic() + 60
            while not cond():
                src.next()
                assert time.monotonic() < deadline, f"timed out waiting for {what}"

        drain_until(lambda: set(src.live()) == {"replica-a", "replica-b"}, "both replicas")
        a[1].set()
        a[2].join(10)
        drain_until(lambda: src.silent == {"replica-a"}, "replica-a to fall silent")
        assert "replica replica-a has sent nothing for" in caplog.text
        assert "training goes on with 1 other replica(s)" in caplog.text
        n = src.received
        drain_until(lambda: src.received >= n + 5, "replica-b to go on")  # training goes on
        a = start_stream(region, ctx, SocketOptions(src.endpoint), "replica-a")
        drain_until(lambda: not src.silent, "replica-a to come back")
        assert "replica replica-a is sending again" in caplog.text
        poses = src.next().poses.numpy()
        assert np.isfinite(poses).all()
    finally:
        for s in (a, b):
            if s is not None:
                s[1].set()
                s[2].join(10)
        src.close()


def test_replica_silence_counts_only_while_the_trainer_takes_data(
    region: Region, ctx: zmq.Context[zmq.Socket[bytes]], caplog: pytest.LogCaptureFixture
) -> None:
    """A trainer busy setting up (not taking batches) holds every replica by back-pressure:
    no replica is called silent for it; once it waits for data, a dead one is."""
    caplog.set_level(logging.WARNING)
    src = StreamSource("tcp://127.0.0.1:*", timeout_s=30, replica_timeout_s=4.0, context=ctx)
    a = None
    try:
        a = start_stream(region, ctx, SocketOptions(src.endpoint), "replica-a")
        src.next()  # joined
        time.sleep(10.0)  # the trainer is busy: the replica waits on back-pressure
        assert "has sent nothing" not in caplog.text and not src.silent
        a[1].set()
        a[2].join(10)
        deadline = time.monotonic() + 30
        while not src.silent and time.monotonic() < deadline:
            with contextlib.suppress(NoDataError):
                src.timeout_s = 2
                src.next()
        assert src.silent == {"replica-a"}
        assert "while the trainer waited for data" in caplog.text
    finally:
        if a is not None:
            a[1].set()
            a[2].join(10)
        src.close()
