"""The trainer's stream consumer against a real generator stream on 127.0.0.1."""

from __future__ import annotations

import threading

import pytest
import zmq

from generator.batches import BatchMaker
from generator.cache import SceneCache
from generator.stream import SampleStream, SocketOptions
from generator.synthetic import DEFAULT_DATES, SyntheticConfig, synthetic_region
from protocols import Camera, Split
from trainer.data import StreamSource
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
        maker = BatchMaker(region, Camera(width=32, height=32), (300.0, 400.0), split=Split.train)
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
        with pytest.raises(
            NoDataError, match=r"no generator sent a batch .* hinted-generator run --stream-address"
        ):
            src.next()
    finally:
        src.close()
        ctx.destroy(linger=0)
