"""Hostile frames, requests and signals: each is sent, then valid traffic must still be served,
the reason counted, memory bounded and no process left behind its parent."""

from __future__ import annotations

import contextlib
import copy
import csv
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import psutil
import pytest
import torch
import zmq

from generator.render.context import RenderContext
from generator.scenes.regions import Region
from generator.serve.stream import RenderServer, SocketOptions, StreamStats
from protocols import (
    Batch,
    BatchHeader,
    Camera,
    Pose,
    RemoteError,
    RenderRequest,
    SampleInfo,
    decode_reply,
    encode_batch,
    encode_request,
)
from tests.conftest import small_region
from trainer.data.stream import LocalSource, StreamSource
from trainer.errors import CheckpointError, DivergedError, NoDataError
from trainer.infer.hints import RefineConfig
from trainer.nets.checkpoint import CHECKPOINT, load_checkpoint
from trainer.nets.models import ModelConfig
from trainer.train import TrainConfig, Trainer

ROOT = Path(__file__).resolve().parents[1]
CAM = Camera(width=32, height=32)


def batch(i: int, n: int = 8, camera: Camera = CAM, x: float | None = None) -> Batch:
    rng = np.random.default_rng(i)
    poses = np.column_stack(
        [rng.uniform(0, 4000, (n, 2)), rng.uniform(300, 400, n), rng.uniform(-3, 3, n)]
    )
    if x is not None:
        poses[0, 0] = x
    header = BatchHeader(
        region="r", replica="t", sequence=i, batch_size=n, camera=camera,
        image_shape=(n, camera.height, camera.width, 3),
        samples=tuple(SampleInfo(scene_id="s", seed=k) for k in range(n)),
    )  # fmt: skip
    images = rng.integers(0, 256, (n, camera.height, camera.width, 3), dtype=np.uint8)
    return Batch(header, images, poses)


@pytest.fixture(scope="module")
def region(tmp_path_factory: pytest.TempPathFactory) -> Region:
    return small_region(tmp_path_factory, n_dates=3)


def parts(b: Batch) -> list[bytes]:
    return [bytes(p) for p in encode_batch(b.header, np.ascontiguousarray(b.images), b.poses)]


def with_header(b: Batch, raw: bytes) -> list[bytes]:
    p = parts(b)
    return [raw, p[1], p[2]]


def rss() -> int:
    return int(psutil.Process().memory_info().rss)


@contextlib.contextmanager
def _stream(linger_ms: int = 2000, **kw: Any) -> Iterator[tuple[Any, StreamSource, Any]]:
    """A stream source on a random local port and a PUSH socket connected to it (the
    context too, for more senders); everything closed after."""
    ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
    src = StreamSource("tcp://127.0.0.1:*", context=ctx, **kw)
    push = ctx.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, linger_ms)
    push.connect(src.endpoint)
    try:
        yield ctx, src, push
    finally:
        push.close(0)
        src.close()
        ctx.destroy(linger=0)


def test_the_stream_source_survives_every_hostile_frame_and_keeps_training_data(
    caplog: pytest.LogCaptureFixture,
) -> None:
    import logging

    caplog.set_level(logging.WARNING, logger="hinted.data")
    with _stream(timeout_s=20, max_message_mib=1) as (ctx, src, push):
        push.send_multipart(parts(batch(0)))  # the first valid batch sets the run's camera
        first = src.next()
        before = rss()
        good = parts(batch(1))

        hostile = [
            with_header(batch(1), b"[" * 100_000),  # nesting deeper than any parser's stack
            with_header(batch(1), b'{"version": ' + b"9" * 5000 + b"}"),  # a 5,000-digit int
            with_header(batch(1), good[0].replace(b'"sequence":1', b'"sequence":' + b"9" * 5000)),
            parts(batch(1, camera=Camera(width=1, height=1))),  # 1 x 1 images: BatchNorm
            parts(batch(1, camera=Camera(width=48, height=32))),  # not the run's shape
            parts(batch(1, camera=Camera(width=32, height=32, hfov_deg=60))),  # not its camera
            [b"\xff" * 10, b"", b""],
            [good[0], good[1]],
        ]
        for _ in range(50):
            for frame in hostile:
                push.send_multipart(frame)
        for i in range(10):
            push.send_multipart(parts(batch(100 + i)))
        got = [src.next() for _ in range(10)]  # every valid batch after the flood arrives
        assert [int(b.poses[0, 2]) for b in got] == [
            int(batch(100 + i).poses[0, 2]) for i in range(10)
        ]
        assert first.images.shape == (8, 32, 32, 3)
        assert src.rejected["bad-json"] == 200  # deep nesting, huge integers, not UTF-8
        assert src.rejected["shape"] == 50 and src.rejected["camera"] == 100
        assert src.rejected["bad-parts"] == 50
        # 400 rejections, a handful of log lines: the first few of each reason, then summaries
        assert len(caplog.records) <= 5 * 6 + 6
        # 400 rejected frames keep no memory (a 16 MiB bound on the receiving process)
        assert rss() - before < 16 * 2**20
        # a part above the limit drops the connection before it is allocated, and is counted
        # (a connection that closes before delivering a frame); a new one works
        push.close()
        over = ctx.socket(zmq.PUSH)
        over.setsockopt(zmq.LINGER, 2000)
        over.connect(src.endpoint)
        over.send_multipart([good[0], b"\0" * (2 * 2**20), good[2]])
        over.close()
        again = ctx.socket(zmq.PUSH)
        again.setsockopt(zmq.LINGER, 2000)
        again.connect(src.endpoint)
        again.send_multipart(parts(batch(7)))
        assert src.next().poses.shape == (8, 4)
        _wait(lambda: src.rejected["too-large"] == 1, "the dropped frame to be counted", 10)
        again.close()


@pytest.fixture
def render_server(region: Region) -> Any:
    ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
    srv = RenderServer(
        region, RenderContext(CAM, (300.0, 400.0)), SocketOptions("tcp://127.0.0.1:*", bind=True),
        stats=StreamStats(), context=ctx, max_count=64, max_reply_bytes=2 * 2**20,
    )  # fmt: skip
    stop, ready = threading.Event(), threading.Event()
    t = threading.Thread(target=srv.run, args=(stop, ready), daemon=True)
    t.start()
    assert ready.wait(10)
    req = ctx.socket(zmq.REQ)
    req.setsockopt(zmq.LINGER, 0)
    req.setsockopt(zmq.RCVTIMEO, 30_000)
    req.connect(srv.endpoint)

    def ask(frames: list[bytes]) -> Batch:
        req.send_multipart(frames)
        return decode_reply(req.recv_multipart())

    yield srv, ask
    stop.set()
    t.join(10)
    ctx.destroy(linger=0)


def test_the_render_server_answers_hostile_requests_and_serves_on(
    region: Region, render_server: Any
) -> None:
    srv, ask = render_server
    valid = encode_request(RenderRequest(seed=1, count=2))
    scene = region.scenes[0].descriptor
    pose = Pose(x=scene.bounds.left + 2500, y=scene.bounds.top - 2500, altitude=350)
    cases: list[tuple[list[bytes], str]] = [
        ([b"[" * 100_000], "bad-json"),
        ([b'{"version": 3, "kind": "render", "seed": ' + b"9" * 5000 + b', "count": 1}'], "bad-json"),
        (encode_request(RenderRequest(scene_id=scene.id, poses=(pose,) * 65)), "bad-request"),
        (encode_request(RenderRequest(seed=1, count=64, camera=Camera(width=512, height=512))), "bad-request"),
        ([b'{"version": 3, "kind": "render", "seed": 1, "count": 1, "camera": {"hfov_deg": 5e-324}}'], "bad-request"),
    ]  # fmt: skip
    for frames, reason in cases:
        with pytest.raises(RemoteError, match=reason):
            ask(frames)
        assert ask(valid).images.shape == (2, 32, 32, 3)  # and the next request is served
    assert srv.stats.rejected["bad-json"] == 2 and srv.stats.rejected["bad-request"] == 3
    with pytest.raises(RemoteError, match="above this server's limit of 2 MiB"):
        ask(encode_request(RenderRequest(seed=1, count=64, camera=Camera(width=128, height=128))))
    # many distinct cameras: the makers stay bounded (LRU) and so does memory
    before = rss()
    for k in range(40):
        ask(
            encode_request(
                RenderRequest(seed=1, count=1, camera=Camera(width=32, height=32, hfov_deg=60 + k))
            )
        )
    assert len(srv._makers) <= 8
    assert rss() - before < 64 * 2**20
    assert srv.stats.stopped == {}


def test_health_says_503_once_a_serving_thread_stopped(region: Region) -> None:
    from fastapi.testclient import TestClient

    from generator.serve.preview import create_app

    stats = StreamStats()
    client = TestClient(
        create_app(region, RenderContext(CAM, (300.0, 400.0)), health=stats.snapshot)
    )
    assert client.get("/health").status_code == 200
    stats.failed("render-server", "ZMQError: boom")
    r = client.get("/health")
    assert r.status_code == 503 and r.json()["stopped"] == {"render-server": "ZMQError: boom"}


def _cfg(steps: int, **kw: Any) -> TrainConfig:
    base: dict[str, Any] = dict(
        model=ModelConfig(kind="hinted_residual", backbone="small", hidden=(32,)),
        steps=steps, lr=1e-3, whitening_poses=1000, eval_every=0, checkpoint_every=1000,
        log_every=1000, refine=RefineConfig(max_iter=2),
    )  # fmt: skip
    return TrainConfig(**{**base, **kw})


def finite_checkpoint(path: Path) -> bool:
    state = load_checkpoint(path)
    return all(
        bool(torch.isfinite(t).all()) for t in state["model"].values() if t.is_floating_point()
    )


def test_poisoned_batches_are_skipped_and_counted_and_never_reach_the_weights(
    tmp_path: Path,
) -> None:
    def make(i: int) -> Batch:  # one poison pose among the whitening's, then every third batch
        return batch(i, x=1e300 if i == 10 or (i > 130 and i % 3 == 0) else None)

    t = Trainer(_cfg(12), LocalSource(make), tmp_path / "run")
    assert 1000 < float(t.model.whitening.mean[0]) < 3000  # the fit left the 1e300 out
    t.train()
    assert t.step == 12 and t.skipped["implausible"] == 3
    assert finite_checkpoint(tmp_path / "run" / CHECKPOINT)


def test_non_finite_losses_skip_the_step_and_stop_after_n_in_a_row(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    t = Trainer(_cfg(50, max_bad_steps=3), LocalSource(batch), tmp_path / "run")
    real = t.net.forward
    calls = {"n": 0}

    def poisoned(*a: object) -> Any:
        calls["n"] += 1
        loss, parts = real(*a)
        return (loss * float("nan") if calls["n"] > 5 else loss), parts

    monkeypatch.setattr(t.net, "forward", poisoned)
    with pytest.raises(DivergedError, match="3 steps in a row had a non-finite loss"):
        t.train()
    assert t.step == 5 and t.skipped["non-finite-loss"] == 3
    # the last good weights are kept: step 5, all finite
    assert load_checkpoint(tmp_path / "run" / CHECKPOINT)["step"] == 5
    assert finite_checkpoint(tmp_path / "run" / CHECKPOINT)
    # and weights that are not finite are never written
    with torch.no_grad():
        next(t.model.parameters()).fill_(float("nan"))
    with pytest.raises(CheckpointError, match="not finite"):
        t.save()
    assert finite_checkpoint(tmp_path / "run" / CHECKPOINT)


def test_a_data_timeout_after_training_steps_keeps_them(tmp_path: Path) -> None:
    def make(i: int) -> Batch:
        if i >= 125 + 7:  # the whitening's batches, then 7 training batches
            raise NoDataError("no generator sent a batch")
        return batch(i)

    with pytest.raises(NoDataError):
        Trainer(_cfg(100), LocalSource(make), tmp_path / "run").train()
    assert load_checkpoint(tmp_path / "run" / CHECKPOINT)["step"] == 7


def test_a_resume_with_other_settings_is_refused_unless_the_change_is_named(tmp_path: Path) -> None:
    Trainer(_cfg(3), LocalSource(batch), tmp_path / "run").train()
    with pytest.raises(CheckpointError, match=r"lr \(checkpoint 0.001, now 0.01\).*--change lr"):
        Trainer(_cfg(6, lr=1e-2), LocalSource(batch), tmp_path / "run")
    t = Trainer(_cfg(6, lr=1e-2), LocalSource(batch), tmp_path / "run", allow_changes=("lr",))
    assert t.step == 3 and all(g["lr"] == 1e-2 for g in t.opt.param_groups)
    t.train()
    assert load_checkpoint(tmp_path / "run" / CHECKPOINT)["config"]["lr"] == 1e-2
    # a longer budget is no change of settings
    Trainer(_cfg(9, lr=1e-2), LocalSource(batch), tmp_path / "run").train()


def test_a_checkpoint_from_a_newer_version_is_refused_by_name(tmp_path: Path) -> None:
    """A setting this version does not know (written by a newer one), or a malformed config,
    is a CheckpointError naming the checkpoint and the setting, both on resume and in
    hinted-eval's loading; an older checkpoint without a newer setting still loads."""
    from trainer.nets.checkpoint import model_from_checkpoint

    path = tmp_path / "run" / CHECKPOINT
    Trainer(_cfg(2), LocalSource(batch), tmp_path / "run").train()
    state = load_checkpoint(path)
    del state["config"]["precision"]  # older: a setting added since is absent
    torch.save(state, path)
    assert model_from_checkpoint(path)[1].precision == "auto"
    Trainer(_cfg(2), LocalSource(batch), tmp_path / "run")  # resumes, nothing changed
    for key, where in (("config", "warp"), ("model", "depth_of_field"), ("self_hints", "every")):
        bad = copy.deepcopy(state)
        (bad["config"] if key == "config" else bad["config"][key])[where] = 1
        torch.save(bad, path)
        named = where if key == "config" else f"{key}.{where}"  # the setting, with its group
        with pytest.raises(
            CheckpointError, match=rf"{CHECKPOINT}'s .*does not know: {named}; .*newer"
        ):
            model_from_checkpoint(path)
        with pytest.raises(CheckpointError, match=rf"does not know: {named}"):
            Trainer(_cfg(2), LocalSource(batch), tmp_path / "run")
    bad = copy.deepcopy(state)
    bad["config"]["hint_noise"] = {"hint_sigma": "loud"}  # not five numbers
    torch.save(bad, path)
    with pytest.raises(CheckpointError, match=r"config is malformed \(hint_noise\.hint_sigma"):
        model_from_checkpoint(path)


def _ddp_rank(rank: int, port: int, out: Path, q: Any) -> None:
    """One of two gloo ranks training from its own batches: on rank 1, training batch 2 holds
    an implausible pose (refused before the forward pass), and the loss of forward passes 4
    and 6 is not finite (refused after it)."""
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    try:
        poisoned = {125 + 2} if rank == 1 else set()  # the whitening takes the first 125
        t = Trainer(
            _cfg(6),
            LocalSource(lambda i: batch(i, x=1e300 if i in poisoned else None)),
            out / f"r{rank}",
        )
        forward, calls = t.objective.forward, []

        def poisoning(*args: Any) -> Any:
            loss, parts = forward(*args)
            calls.append(1)
            return (loss * float("nan") if rank == 1 and len(calls) in (4, 6) else loss), parts

        t.objective.forward = poisoning  # type: ignore[method-assign]
        t.train()
        params = [p.detach().numpy().copy() for p in t.model.parameters()]  # by value, not shared
        q.put((rank, t.step, dict(t.skipped), params))
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_under_ddp_a_non_finite_loss_on_one_rank_is_skipped_by_every_rank(tmp_path: Path) -> None:
    """A batch one rank refuses before the forward pass is its own affair (it trains on its
    next one); a non-finite loss after it is skipped by every rank, or the ranks' collective
    calls would pair wrongly from there on (a hang, or gradients averaged across steps)."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    port = _free_port()
    procs = [ctx.Process(target=_ddp_rank, args=(r, port, tmp_path, q)) for r in (0, 1)]
    for pr in procs:
        pr.start()
    try:
        got = dict(
            (r, (step, skipped, params))
            for r, step, skipped, params in (q.get(timeout=240) for _ in procs)
        )
    finally:
        for pr in procs:
            pr.join(10)
            if pr.is_alive():
                pr.kill()
    assert got[0][:2] == (6, {"another-rank": 2})
    assert got[1][:2] == (6, {"implausible": 1, "non-finite-loss": 2})
    assert all(np.array_equal(a, b) for a, b in zip(got[0][2], got[1][2], strict=True))


def _wait(cond: Callable[[], bool], what: str, timeout: float = 240.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.2)


def _steps(log: Path) -> int:
    if not log.is_file():
        return 0
    with log.open() as fh:
        return max((int(r["step"]) for r in csv.DictReader(fh)), default=0)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


SMALL_GENERATOR = ("--width=32", "--height=32", "--batch-size=8", "--synthetic-size=256")


@pytest.mark.slow
@pytest.mark.parametrize(
    ("command", "sig"),
    [("train", signal.SIGTERM), ("train", signal.SIGKILL), ("farm", signal.SIGTERM)],
)
def test_a_signalled_trainer_leaves_no_generator_behind(
    tmp_path: Path, command: str, sig: int
) -> None:
    """SIGTERM: a checkpoint at the current step, the children stopped, exit 128 + 15.
    SIGKILL: nothing can be saved, but the children die with their parent all the same.
    hinted-farm up, which trains in-process, behaves as hinted-train does."""
    gen = [*SMALL_GENERATOR, f"--cache-dir={tmp_path / 'cache'}", "--altitude", "300", "400"]
    if command == "train":
        out = tmp_path / "run"
        cmd = [
            sys.executable, "-m", "orchestration.train_cli", "--out", str(out), "--backbone", "small",
            "--steps", "100000", "--log-every", "2", "--checkpoint-every", "100000",
            "--whitening-poses", "1000", "--eval-count", "0", "--generators", "1",
            "--stream-address", "tcp://127.0.0.1:*", "--eval-address", "",
            *[f"--generator-arg={a}" for a in gen],
        ]  # fmt: skip
    else:
        out = tmp_path / "farm" / "hinted_residual"
        cmd = [
            sys.executable, "-m", "orchestration.farm", "up", "--generators", "1",
            "--minutes", "30", "--out", str(tmp_path / "farm"), "--size", "32",
            "--batch-size", "8", "--eval-count", "8",
            "--stream-address", f"tcp://127.0.0.1:{_free_port()}",
            "--eval-address", f"tcp://127.0.0.1:{_free_port()}",
            *[f"--generator-arg={a}" for a in gen[3:]],
        ]  # fmt: skip
    log = tmp_path / "log.txt"
    with log.open("wb") as fh:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT)
    try:
        _wait(lambda: _steps(out / "train_log.csv") >= 4 or proc.poll() is not None, "4 steps")
        assert proc.poll() is None, log.read_text()
        children = psutil.Process(proc.pid).children(recursive=True)
        assert children, "no local generator was started"
        proc.send_signal(sig)
        rc = proc.wait(60)
        _, alive = psutil.wait_procs(children, timeout=30)
        assert not alive, f"generators outlived the trainer: {[p.pid for p in alive]}"
        if sig == signal.SIGTERM:
            assert rc == 128 + signal.SIGTERM, log.read_text()
            state = load_checkpoint(out / CHECKPOINT)  # saved at the signal, not at the budget
            assert state["step"] >= 4
            assert "stopped by signal 15" in log.read_text()
            if command == "train":  # the log says the step the checkpoint holds
                assert f"holds step {state['step']}\n" in log.read_text(), log.read_text()[-3000:]
        else:
            assert rc == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()


def test_the_scene_cache_sweeps_dead_builds_and_rebuilds_a_truncated_validity(
    tmp_path: Path,
) -> None:
    import os
    import socket

    from generator.scenes.cache import SceneCache
    from generator.scenes.synthetic import DEFAULT_DATES, SyntheticConfig, synthetic_region

    cache = tmp_path / "cache"
    (cache / "scenes").mkdir(parents=True)
    dead = cache / "scenes" / f".abc123.{socket.gethostname()}-999999999.x1y2"  # no such pid
    live = cache / "scenes" / f".abc123.{socket.gethostname()}-{os.getpid()}.x1y2"
    other = cache / "scenes" / ".abc123.another-host-12.x1y2"  # another host's: too young
    for d in (dead, live, other):
        d.mkdir()
        (d / "rgb_0.npy").write_bytes(b"\0" * 1000)
    assert SceneCache(cache).sweep() == [] and not dead.exists()
    assert live.exists() and other.exists()

    cfg = SyntheticConfig(size=256, lookalike_px=64, n_towns=1, dates=DEFAULT_DATES[2:4])
    synthetic_region(cfg, cache=SceneCache(cache))
    (validity,) = (cache / "regions").glob("*/any_0.npy")
    validity.write_bytes(validity.read_bytes()[:40])  # truncated mid-header
    region = synthetic_region(cfg, cache=SceneCache(cache))  # rebuilt, not an EOF error
    assert region.validity.any[0].shape[0] > 0


def test_a_manifest_error_names_the_file_and_the_key(tmp_path: Path) -> None:
    from generator.errors import ConfigError
    from generator.scenes.tiles import load_manifest

    region = tmp_path / "tiles" / "r"
    region.mkdir(parents=True)
    (region / "a.tif").write_bytes(b"")
    manifest = region / "region.yaml"
    manifest.write_text("scenes:\n  - path: a.tif\n    offset: " + "9" * 5000 + "\n")
    with pytest.raises(ConfigError, match=r"region\.yaml: not a valid region manifest") as e:
        load_manifest(tmp_path / "tiles", "r")
    assert str(manifest) in str(e.value) and len(str(e.value)) < 600
    manifest.write_text("scenes:\n  - path: a.tif\n    date: soon\n")
    with pytest.raises(
        ConfigError, match=r"region\.yaml: not a valid region manifest: scenes\.0\.date"
    ):
        load_manifest(tmp_path / "tiles", "r")


def test_a_generator_refused_without_a_word_says_so(
    region: Region,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    """A CURVE trainer drops a plain generator's handshake and tells only itself: the
    generator must notice that nothing it sends arrives."""
    import logging

    import generator.serve.stream as gs
    from generator.serve.batches import BatchMaker
    from generator.serve.stream import SampleStream
    from protocols.curve import create_keys, load_keys

    monkeypatch.setattr(gs, "UNDELIVERED_S", 1.0)
    keys = create_keys(tmp_path / "keys")
    ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
    src = StreamSource(
        "tcp://127.0.0.1:*", timeout_s=5, context=ctx, curve=load_keys(keys["trainer"])
    )
    stop = threading.Event()
    maker = BatchMaker(region, RenderContext(CAM, (300.0, 400.0)))
    stream = SampleStream(
        maker, SocketOptions(src.endpoint), batch_size=2, replica="plain", context=ctx
    )
    t = threading.Thread(target=stream.run, args=(stop,), daemon=True)
    try:
        with caplog.at_level(logging.WARNING, logger="hinted.stream"):
            t.start()
            _wait(lambda: "no batch has reached a trainer" in caplog.text, "the warning", 30)
        assert "needs HINTED_CURVE_KEYS too" in caplog.text
        assert src.received == 0
    finally:
        stop.set()
        t.join(10)
        src.close()
        ctx.destroy(linger=0)


@pytest.mark.slow
def test_idle_clients_cannot_hold_the_preview(region: Region, tmp_path: Path) -> None:
    """300 half-sent requests against a preview limited to 64 sockets: /health answers well
    before the 5 s header timeout (the longest-idle sockets make room, nothing waits for the
    timeout), every held socket is closed by that timeout, the scenes answer after, and they
    cost little memory (each bound on its own: tests/test_serving.py). The slack is for a
    machine under load, as CI's can be."""
    import socket

    import httpx

    from generator.cli import _preview_server
    from generator.settings import load_settings
    from tests.test_serving import _closed

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    settings = load_settings(preview_port=port, preview_max_connections=64, preview_timeout_s=5)
    server = _preview_server(settings, region)
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    url = f"http://127.0.0.1:{port}/health"
    _wait(lambda: _answers(url), "the preview", 30)
    scene = region.scenes[0].id
    before = rss()
    held = []
    try:
        for _ in range(300):  # half-sent requests, never finished
            c = socket.create_connection(("127.0.0.1", port), timeout=5)
            c.sendall(b"GET /health HTTP/1.1\r\nHost: x\r\n")
            held.append(c)
        t0 = time.monotonic()
        assert httpx.get(url, timeout=10).status_code == 200
        assert time.monotonic() - t0 < 2.5  # not the 5 s timeout: idle sockets made room
        assert rss() - before < 64 * 2**20
        _wait(lambda: all(_closed(c) for c in held), "the idle sockets to be closed", 10.0)
        assert time.monotonic() - t0 < 10.0  # the 5 s header timeout, and slack
        r = httpx.get(f"http://127.0.0.1:{port}/scenes/{scene}", timeout=10)
        assert r.status_code == 200 and r.json()["id"] == scene
    finally:
        for c in held:
            c.close()
        server.should_exit = True
        t.join(10)


def _answers(url: str) -> bool:
    import httpx

    try:
        return httpx.get(url, timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


@pytest.mark.slow
def test_a_signalled_experiment_saves_its_model_and_leaves_no_generator(tmp_path: Path) -> None:
    proc, out, log = _experiment(tmp_path)
    run = out / "runs" / "seed-0" / "posenet2"
    try:
        _wait(lambda: _steps(run / "train_log.csv") >= 24 or proc.poll() is not None, "24 steps")
        assert proc.poll() is None, log.read_text()
        children = psutil.Process(proc.pid).children(recursive=True)
        assert children
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 130, log.read_text()
        _, alive = psutil.wait_procs(children, timeout=30)
        assert not alive, f"generators outlived the experiment: {[p.pid for p in alive]}"
        assert load_checkpoint(run / CHECKPOINT)["step"] >= 24  # saved at the signal
        assert "rerun the same command to resume" in log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()


def test_the_camera_is_saved_and_a_resumed_stream_accepts_only_it(tmp_path: Path) -> None:
    Trainer(_cfg(3), LocalSource(batch), tmp_path / "run").train()
    assert load_checkpoint(tmp_path / "run" / CHECKPOINT)["camera"] == CAM.model_dump()
    ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
    src = StreamSource("tcp://127.0.0.1:*", timeout_s=20, context=ctx)
    try:
        t = Trainer(_cfg(6), src, tmp_path / "run")  # resumes: no batch read yet
        assert src.camera == CAM and t.camera == CAM
        push = ctx.socket(zmq.PUSH)
        push.setsockopt(zmq.LINGER, 2000)
        push.connect(src.endpoint)
        push.send_multipart(parts(batch(1, camera=Camera(width=48, height=48))))  # first, hostile
        push.send_multipart(parts(batch(2)))
        assert src.next().images.shape == (8, 32, 32, 3)  # the other camera never locked it
        assert src.rejected["camera"] == 1
        push.close()
    finally:
        src.close()
        ctx.destroy(linger=0)


@pytest.mark.slow
@pytest.mark.parametrize("part", ["render server", "preview"])
def test_a_part_that_cannot_bind_fails_the_start(part: str, tmp_path: Path) -> None:
    """An address already in use (the render server's ZeroMQ port, or the preview's TCP port)
    ends `hinted-generator run` at once with a non-zero status and the reason, rather than a
    dead thread behind a /health that says ok."""
    import socket

    ctx = zmq.Context()
    holder = ctx.socket(zmq.REP)
    reply_port = holder.bind_to_random_port("tcp://127.0.0.1")
    tcp = socket.socket()
    tcp.bind(("127.0.0.1", 0))
    tcp.listen(1)
    web_port = tcp.getsockname()[1]
    free = _free_port()
    args = [
        sys.executable, "-m", "generator.cli", "run", "--synthetic-size", "256",
        "--cache-dir", str(tmp_path / "cache"), "--width", "32", "--height", "32",
        "--altitude", "300", "400", "--stream-address", f"tcp://127.0.0.1:{free}",
        "--serve-preview",
    ]  # fmt: skip
    if part == "render server":
        args += ["--reply-address", f"tcp://127.0.0.1:{reply_port}", "--preview-port", "0"]
    else:
        args += ["--reply-address", f"tcp://127.0.0.1:{_free_port()}", "--preview-port",
                 str(web_port)]  # fmt: skip
    try:
        r = subprocess.run(args, capture_output=True, text=True, timeout=120)
    finally:
        holder.close(0)
        ctx.term()
        tcp.close()
    assert r.returncode == 1, r.stderr[-2000:]
    last = r.stderr.strip().splitlines()[-1]
    if part == "render server":
        assert last.startswith(f"hinted-generator: cannot bind 'tcp://127.0.0.1:{reply_port}'")
    else:
        assert last.startswith(f"hinted-generator: cannot bind the preview to 127.0.0.1:{web_port}")
    assert "Traceback" not in r.stderr


def test_frames_over_the_size_limit_are_counted_and_the_timeout_says_why(tmp_path: Path) -> None:
    """Every frame dropped by --max-frame-mib is counted (``too-large``), and a run that gets
    nothing else ends with a message that says how many frames arrived and why they were
    refused, not that no generator sent anything. (Spaced so that each goes out on its own
    connection, ZeroMQ's reconnect after the drop before it: one queued behind an oversize
    part on the same connection is lost with it, trainer/data/stream.py says why.)"""
    with _stream(linger_ms=0, timeout_s=6, max_message_mib=0.01) as (_, src, push):
        big = parts(batch(0))  # 24 KiB of images: over 0.01 MiB
        for _ in range(8):
            push.send_multipart(big)
            time.sleep(0.5)
        with pytest.raises(NoDataError) as e:
            src.next()
        assert src.rejected["too-large"] == 8, src.rejected
        msg = str(e.value)
        assert "frames arrived" in msg and "too-large" in msg and "--max-frame-mib" in msg
        assert src.received == 0


def test_the_run_camera_comes_from_the_render_server_not_the_first_sender() -> None:
    """A stream that holds for its camera reads nothing until the run names it, so a foreign
    camera sent first is refused (``camera``, naming where the run's camera came from) and
    the run's own batches are accepted after it; a wait that gets only foreign frames says so."""
    with _stream(timeout_s=5, hold_for_camera=True) as (_, src, push):
        push.send_multipart(parts(batch(1, camera=Camera(width=64, height=64))))  # first
        for i in range(3):
            push.send_multipart(parts(batch(2 + i)))
        time.sleep(0.5)
        assert src.received == 0 and not src.rejected  # nothing read before the camera is known
        src.use_camera(CAM, "the render server's evaluation set")
        got = [src.next() for _ in range(3)]
        assert all(b.images.shape == (8, 32, 32, 3) for b in got)
        assert src.rejected["camera"] == 1 and src.camera == CAM
        for i in range(5):
            push.send_multipart(parts(batch(10 + i, camera=Camera(width=64, height=64))))
        with pytest.raises(NoDataError) as e:
            src.next()
        msg = str(e.value)
        assert "9 frames arrived, 6 refused (camera: 6" in msg, msg
        assert "64 x 64 px" in msg and "the render server's evaluation set" in msg


def _experiment(tmp_path: Path, **overrides: Any) -> tuple[subprocess.Popen[bytes], Path, Path]:
    import yaml

    from tests.test_experiment import TINY

    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump({**TINY, "steps": 100_000, "seeds": [0], **overrides}))
    out = tmp_path / "out"
    env = {**os.environ, "HINTED_CACHE_DIR": str(tmp_path / "cache")}
    log = tmp_path / "log.txt"
    cmd = [sys.executable, "-m", "orchestration.experiment.cli", "run", str(cfg), "--out", str(out)]
    with log.open("wb") as fh:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=fh, stderr=subprocess.STDOUT)
    return proc, out, log


@pytest.mark.slow
def test_an_experiment_whose_generator_dies_stops_at_once_with_its_last_lines(
    tmp_path: Path,
) -> None:
    proc, out, log = _experiment(tmp_path)
    run = out / "runs" / "seed-0" / "posenet2"
    try:
        _wait(lambda: _steps(run / "train_log.csv") >= 4 or proc.poll() is not None, "4 steps")
        assert proc.poll() is None, log.read_text()
        (generator,) = psutil.Process(proc.pid).children(recursive=True)
        generator.kill()
        t0 = time.monotonic()
        assert proc.wait(30) == 1, log.read_text()
        assert time.monotonic() - t0 < 5.0
        text = log.read_text()
        assert "local generator 0 exited (status -9)" in text, text[-3000:]
        assert "its last lines:" in text  # the generator's own log, as it was
        assert load_checkpoint(run / CHECKPOINT)["step"] >= 4  # the steps trained are kept
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.slow
def test_an_experiment_signalled_while_it_waits_for_its_evaluation_set_stops_at_once(
    tmp_path: Path,
) -> None:
    """The generator prepares a large region first (its render server answers only after),
    so the experiment is waiting for its evaluation set when SIGTERM comes."""
    from tests.test_experiment import TINY

    proc, out, log = _experiment(tmp_path, generator={**TINY["generator"], "synthetic_size": 6144})
    try:
        _wait(
            lambda: bool(psutil.Process(proc.pid).children()) or proc.poll() is not None,
            "the generator to start",
            60,
        )
        time.sleep(2.0)  # the experiment is in the evaluation set's wait by now
        assert proc.poll() is None and not (out / "eval_set.npz").exists(), log.read_text()
        children = psutil.Process(proc.pid).children(recursive=True)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 130, log.read_text()
        assert time.monotonic() - t0 < 5.0, log.read_text()
        _, alive = psutil.wait_procs(children, timeout=10)
        assert not alive, f"generators outlived the experiment: {[p.pid for p in alive]}"
        assert "stopped by a signal while waiting" in log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()


def test_an_oversize_part_counts_once_after_valid_frames_or_as_the_first(tmp_path: Path) -> None:
    """A part over --max-frame-mib is ``too-large`` once, whether the connection delivered
    20 valid frames before it or none; the reconnect that ZeroMQ makes after the drop, which
    closes with nothing to send, is not counted; a sender that closes after valid frames is
    not counted either (issue 41: the first case was missed, the second counted twice)."""
    with _stream(timeout_s=20, max_message_mib=1) as (ctx, src, push):
        for i in range(20):
            push.send_multipart(parts(batch(i)))
        assert len([src.next() for _ in range(20)]) == 20
        good = parts(batch(1))
        push.send_multipart([good[0], b"\0" * (2 * 2**20), good[2]])  # the 21st: over 1 MiB
        _wait(lambda: src.rejected["too-large"] == 1, "the drop after 20 frames counted", 10)

        def first_oversize(n: int) -> None:
            """A new sender whose first (and every) frame is over the limit: n of them, each
            on its own connection (the reconnect after each drop), then it closes."""
            over = ctx.socket(zmq.PUSH)
            over.setsockopt(zmq.LINGER, 2000)
            over.connect(src.endpoint)
            for _ in range(n):
                over.send_multipart([good[0], b"\0" * (2 * 2**20), good[2]])
                time.sleep(0.5)  # the drop, then ZeroMQ's reconnect (100-200 ms), empty
            over.close()

        first_oversize(1)
        _wait(lambda: src.rejected["too-large"] == 2, "the first-frame drop counted", 10)
        first_oversize(2)
        _wait(lambda: src.rejected["too-large"] == 4, "both first-frame drops counted", 10)
        # a sender of valid frames that closes, and its connection's end, count nothing
        fine = ctx.socket(zmq.PUSH)
        fine.setsockopt(zmq.LINGER, 2000)
        fine.connect(src.endpoint)
        fine.send_multipart(parts(batch(30)))
        assert src.next().poses.shape == (8, 4)
        fine.close()
        time.sleep(1.5)  # every connection's end judged, the empty reconnects' included
        assert src.rejected["too-large"] == 4, src.rejected
        assert sum(src.rejected.values()) == 4, src.rejected


def test_a_connection_closed_before_the_source_looked_is_judged_by_its_frames(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A sender that sends a few batches and closes before the receive loop answers its
    accept (a busy trainer: the duplicate of its socket cannot be taken any more) is not
    counted as ``too-large``: its frames are still read after ZeroMQ says it closed. One
    whose first frame was over the limit left nothing and is counted (CI once counted the
    first kind, which failed tests/test_trainer_stream.py)."""
    import trainer.data.stream

    monkeypatch.setattr(trainer.data.stream, "_duplicate", lambda fd: None)  # every race lost
    with _stream(timeout_s=20, max_message_mib=1, hold_for_camera=True) as (ctx, src, push):
        # frames wait unread while the source holds for its camera; its events do not
        quick = ctx.socket(zmq.PUSH)
        quick.setsockopt(zmq.LINGER, 2000)
        quick.connect(src.endpoint)
        for i in range(3):
            quick.send_multipart(parts(batch(i)))
        _wait(lambda: src.connections == 2, "the quick sender's handshake", 10)
        quick.close()
        _wait(lambda: src.connections == 1, "the quick sender's close to be seen", 10)
        src.use_camera(CAM, "the test")
        assert len([src.next() for _ in range(3)]) == 3
        time.sleep(0.5)
        assert not src.rejected, src.rejected
        good = parts(batch(9))
        over = ctx.socket(zmq.PUSH)
        over.setsockopt(zmq.LINGER, 0)
        over.connect(src.endpoint)
        over.send_multipart([good[0], b"\0" * (2 * 2**20), good[2]])
        _wait(lambda: src.rejected["too-large"] == 1, "the first-frame drop counted", 10)
        push.send_multipart(parts(batch(10)))  # the source still works
        assert src.next().poses.shape == (8, 4)
        assert sum(src.rejected.values()) == 1, src.rejected
        # (not closed before: with every race lost, the empty reconnect that ZeroMQ makes
        # after the drop would count once more as it closes; the duplicate tells it apart)
        over.close()
