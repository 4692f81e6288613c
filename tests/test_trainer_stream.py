"""The trainer's stream consumer against a real generator stream on 127.0.0.1."""

from __future__ import annotations

import threading

import pytest
import zmq

from generator.render.context import RenderContext
from generator.scenes.cache import SceneCache
from generator.scenes.synthetic import DEFAULT_DATES, SyntheticConfig, synthetic_region
from generator.serve.batches import BatchMaker
from generator.serve.stream import SampleStream, SocketOptions
from protocols import Camera, Split
from trainer.data.stream import StreamSource
from trainer.errors import NoDataError


def test_stream_source_receives_counts_rejects_and_times_out(tmp_path) -> None:  # type: ignore[no-untyped-def]
    ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
    src = StreamSource("tcp://127.0.0.1:*", timeout_s=20, context=ctx)
    try:
        # a malformed frame and a wrong-version frame first: counted, logged, not fatal
        bad = ctx.socket(zmq.PUSH)
        bad.setsockopt(zmq.LINGER, 1000)
        bad.connect(src.endpoint)
        bad.send_multipart([b"{oops", b"", b""])
        bad.send_multipart([b'{"version": 9}', b"", b""])
        cfg = SyntheticConfig(
            size=512, lookalike_px=100, n_towns=1, dates=(DEFAULT_DATES[2], DEFAULT_DATES[3])
        )
        region = synthetic_region(cfg, cache=SceneCache(tmp_path / "c"))
        maker = BatchMaker(
            region, RenderContext(Camera(width=32, height=32), (300.0, 400.0)), split=Split.train
        )
        stream = SampleStream(
            maker,
            SocketOptions(src.endpoint),
            batch_size=8,
            replica="r",
            max_batches=3,
            context=ctx,
        )
        t = threading.Thread(target=stream.run, daemon=True)
        t.start()
        batches = [src.next() for _ in range(3)]
        assert all(b.images.shape == (8, 32, 32, 3) and b.poses.shape == (8, 4) for b in batches)
        assert src.rejected["bad-json"] == 1 and src.rejected["wrong-version"] == 1
        t.join(10)
        bad.close()
        src.timeout_s = 1.0
        # the wait says what arrived and why some was refused, not that nothing came
        with pytest.raises(
            NoDataError,
            match=r"for 1 s: 5 frames arrived, 2 refused \(bad-json: 1 \(last: .*wrong-version: 1",
        ):
            src.next()
    finally:
        src.close()
        ctx.destroy(linger=0)


def _one_batch_parts(n: int = 2) -> list[bytes]:
    import numpy as np

    from protocols import BatchHeader, Pose, SampleInfo, encode_batch, poses_array

    header = BatchHeader(
        region="r", replica="t", sequence=0, batch_size=n, camera=Camera(width=8, height=8),
        image_shape=(n, 8, 8, 3), samples=tuple(SampleInfo(scene_id="s", seed=i) for i in range(n)),
    )  # fmt: skip
    images = np.arange(n * 8 * 8 * 3, dtype=np.uint8).reshape(n, 8, 8, 3)
    poses = poses_array([Pose(x=1.0, y=2.0, altitude=300.0, yaw=0.5)] * n)
    return [bytes(memoryview(p)) for p in encode_batch(header, images, poses)]


def test_receive_modes_view_the_message_copy_it_or_refuse() -> None:
    import numpy as np

    from protocols import decode_batch
    from trainer.data.stream import to_train_batch
    from trainer.errors import TrainerError

    parts = _one_batch_parts()
    ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
    a, b = ctx.socket(zmq.PAIR), ctx.socket(zmq.PAIR)
    try:
        a.bind("inproc://modes")
        b.connect("inproc://modes")
        a.send_multipart(parts)
        frames = b.recv_multipart(copy=False)
        decoded = decode_batch(frames)
        view = to_train_batch(decoded, "view")  # the message's own memory, no copy
        assert np.shares_memory(view.images.numpy(), decoded.images)
        copy = to_train_batch(decoded, "copy")
        assert not np.shares_memory(copy.images.numpy(), decoded.images)
        assert (view.images == copy.images).all() and (view.poses == copy.poses).all()
        del frames, decoded  # the batch keeps the message alive
        assert int(view.images.sum()) == int(copy.images.sum())
        # parts from bytes are read-only: a view of them is a copy (torch has no read-only
        # tensors), not a warning or a tensor that may not be written
        ro = decode_batch(parts)
        assert not np.shares_memory(to_train_batch(ro, "view").images.numpy(), ro.images)
        with pytest.raises(TrainerError, match="receive must be one of view, copy, pinned"):
            to_train_batch(ro, "mmap")
        with pytest.raises(TrainerError, match="receive must be one of"):
            StreamSource("tcp://127.0.0.1:*", receive="zero")
    finally:
        a.close(0)
        b.close(0)
        ctx.term()


def test_local_generators_reach_a_tcp_source_over_its_private_ipc_endpoint() -> None:
    import os
    import stat

    ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
    src = StreamSource("tcp://127.0.0.1:*", timeout_s=20, context=ctx, local_ipc=True)
    folder = src.local_endpoint.removeprefix("ipc://").rsplit("/", 1)[0]
    try:
        assert src.endpoint.startswith("tcp://") and src.local_endpoint.startswith("ipc://")
        assert stat.S_IMODE(os.stat(folder).st_mode) == 0o700  # no other user connects
        for address in (src.local_endpoint, src.endpoint):  # either way in
            push = ctx.socket(zmq.PUSH)
            push.setsockopt(zmq.LINGER, 1000)
            push.connect(address)
            push.send_multipart(_one_batch_parts(3))
            assert src.next().images.shape == (3, 8, 8, 3)
            push.close()
        assert src.received == 2 and not src.rejected
    finally:
        src.close()
        ctx.destroy(linger=0)
    assert not os.path.exists(folder)  # the socket and its folder go with the source
    plain = StreamSource("tcp://127.0.0.1:*", local_ipc=False)
    try:
        assert plain.local_endpoint == plain.endpoint
    finally:
        plain.close()


def test_offset_port_gives_each_rank_its_stream() -> None:
    from trainer.data.stream import offset_port
    from trainer.errors import TrainerError

    assert offset_port("tcp://10.0.0.5:5555", 0) == "tcp://10.0.0.5:5555"
    assert offset_port("tcp://10.0.0.5:5555", 3) == "tcp://10.0.0.5:5558"
    with pytest.raises(TrainerError, match="needs an explicit port"):
        offset_port("tcp://10.0.0.5:*", 1)


@pytest.mark.slow
def test_torchrun_two_ranks_train_from_their_own_generators(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import os
    import socket
    import subprocess
    import sys

    import torch

    def free_ports(n: int, consecutive: bool) -> list[int]:
        """Ports that are free now, checked by binding each (a pair for the ranks' streams)."""
        for _ in range(100):
            socks = [socket.socket() for _ in range(n)]
            try:
                socks[0].bind(("127.0.0.1", 0))
                first = socks[0].getsockname()[1]
                for k, sk in enumerate(socks[1:], start=1):
                    sk.bind(("127.0.0.1", first + k if consecutive else 0))
                return [sk.getsockname()[1] for sk in socks]
            except OSError:
                continue
            finally:
                for sk in socks:
                    sk.close()
        raise AssertionError("no free ports")

    base, _ = free_ports(2, consecutive=True)
    reply, master = free_ports(2, consecutive=False)
    out = tmp_path / "ddp"
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", str(master),
        "-m", "orchestration.train_cli", "--out", str(out), "--kind", "hinted_residual", "--backbone", "small",
        "--steps", "6", "--log-every", "3", "--eval-every", "6", "--checkpoint-every", "6",
        "--stream-address", f"tcp://127.0.0.1:{base}", "--eval-address", f"tcp://127.0.0.1:{reply}",
        "--generators", "1", "--eval-count", "32", "--max-iter", "3", "--whitening-poses", "1000",
        "--generator-arg=--width=32", "--generator-arg=--height=32", "--generator-arg=--batch-size=16",
        "--generator-arg=--synthetic-size=512", "--timeout", "240",
    ]  # fmt: skip
    env = {**os.environ, "HINTED_CACHE_DIR": str(tmp_path / "cache"), "HINTED_ALTITUDE": "300,400"}
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    said = [line for line in r.stderr.splitlines() if line.startswith("hinted-train:")]
    assert r.returncode == 0, "\n".join(said) + "\n" + r.stderr[-3000:]
    state = torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert state["step"] == 6
    rows = (out / "train_log.csv").read_text().strip().splitlines()
    assert len(rows) == 3 and "eval_lateral_m" in rows[0]  # header, step 3, step 6 (rank 0 only)


def test_hinted_train_without_a_generator_says_so_after_its_timeout(
    tmp_path,
    capsys,
    caplog,  # type: ignore[no-untyped-def]
) -> None:
    import logging
    import socket

    from orchestration.train_cli import train_main

    caplog.set_level(logging.WARNING)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    args = [
        f"--out={tmp_path / 'run'}", "--backbone=small", "--steps=5", "--eval-count=0",
        f"--stream-address=tcp://127.0.0.1:{port}", "--timeout=3",
    ]  # fmt: skip
    assert train_main(args) == 1
    err = capsys.readouterr().err
    assert f"no generator sent a batch to tcp://127.0.0.1:{port} for 3 s" in err
    assert "hinted-generator run --stream-address" in err
    assert "waiting for data: no batch for" in caplog.text  # a warning before giving up
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_local_generators_fall_back_to_tcp_where_no_ipc_socket_can_be_bound(
    tmp_path, monkeypatch: pytest.MonkeyPatch
) -> None:  # type: ignore[no-untyped-def]
    import tempfile

    deep = tmp_path / ("d" * 60) / ("e" * 60)  # past a Unix socket path's 108 bytes
    deep.mkdir(parents=True)
    monkeypatch.setattr(tempfile, "tempdir", str(deep))
    src = StreamSource("tcp://127.0.0.1:*", local_ipc=True)
    try:
        assert src.local_endpoint == src.endpoint
        assert list(deep.iterdir()) == []  # the folder made for the socket is gone again
    finally:
        src.close()

    def no_folder(*_a: object, **_k: object) -> str:
        raise PermissionError("read-only /tmp")

    monkeypatch.setattr(tempfile, "mkdtemp", no_folder)
    src = StreamSource("tcp://127.0.0.1:*", local_ipc=True)
    try:
        assert src.local_endpoint == src.endpoint
    finally:
        src.close()
