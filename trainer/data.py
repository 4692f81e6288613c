"""Where training batches come from: the generator's stream, or any local iterator.

``StreamSource`` binds a PULL socket (replicas connect to it), decodes frames
without copying on a background thread, counts and logs every rejected frame,
pins memory when a GPU is present and keeps a few batches prefetched, so the
accelerator does not wait while the farm keeps up. ``LocalSource`` serves
batches from a function of the batch index (deterministic, so a resumed run
sees the same next batch); tests wire the generator into it in-process.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import torch
import zmq
from torch import Tensor

from protocols import (
    Batch,
    BatchHeader,
    FrameError,
    RemoteError,
    RenderRequest,
    decode_batch,
    decode_reply,
    encode_request,
)
from trainer.errors import NoDataError

log = logging.getLogger("hinted.data")


@dataclass
class TrainBatch:
    images: Tensor  # (B, H, W, 3) uint8
    poses: Tensor  # (B, 4) float64: x, y, altitude, yaw
    scene_ids: list[str]
    wait_s: float = 0.0  # how long the consumer waited for it


def to_train_batch(b: Batch, pin: bool = False) -> TrainBatch:
    images = torch.from_numpy(np.array(b.images))  # one copy out of the receive buffer
    poses = torch.from_numpy(np.array(b.poses))
    if pin:
        images, poses = images.pin_memory(), poses.pin_memory()
    return TrainBatch(images, poses, [s.scene_id for s in b.header.samples])


class StreamSource:
    """Batches from generator replicas that connect to ``address``."""

    def __init__(
        self,
        address: str = "tcp://127.0.0.1:5555",
        *,
        prefetch: int = 4,
        timeout_s: float = 120.0,
        rcvhwm: int = 4,
        pin_memory: bool | None = None,
        context: zmq.Context[zmq.Socket[bytes]] | None = None,
    ) -> None:
        self.address = address
        self.timeout_s = timeout_s
        self.pin = torch.cuda.is_available() if pin_memory is None else pin_memory
        self.rejected: Counter[str] = Counter()
        self.received = 0
        self._queue: queue.Queue[TrainBatch] = queue.Queue(maxsize=prefetch)
        self._stop = threading.Event()
        self._ctx = context or zmq.Context.instance()
        self._sock = self._ctx.socket(zmq.PULL)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.setsockopt(zmq.RCVHWM, rcvhwm)
        self._sock.bind(address)
        self.endpoint = self._sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self._thread = threading.Thread(target=self._receive, name="stream-source", daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        while not self._stop.is_set():
            if not self._sock.poll(100):
                continue
            frames = self._sock.recv_multipart(copy=False)
            try:
                batch = to_train_batch(decode_batch(frames), self.pin)
            except FrameError as e:
                self.rejected[e.reason] += 1
                log.warning(
                    "rejected a frame (%s; %d rejected so far)", e, sum(self.rejected.values())
                )
                continue
            self.received += 1
            while not self._stop.is_set():
                try:
                    self._queue.put(batch, timeout=0.1)
                    break
                except queue.Full:
                    pass

    def next(self) -> TrainBatch:
        t = time.perf_counter()
        deadline = t + self.timeout_s
        while True:
            try:
                b = self._queue.get(timeout=0.5)
                b.wait_s = time.perf_counter() - t
                return b
            except queue.Empty:
                if time.perf_counter() > deadline:
                    raise NoDataError(
                        f"no generator sent a batch to {self.endpoint} for {self.timeout_s:.0f} s; start one "
                        f"with: hinted-generator run --stream-address {self.endpoint}"
                    ) from None

    def __iter__(self) -> Iterator[TrainBatch]:
        while True:
            yield self.next()

    def state_dict(self) -> dict[str, int]:
        return {}  # a live stream cannot be rewound: a resumed run continues with fresh samples

    def load_state_dict(self, state: dict[str, int]) -> None:
        pass

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self._sock.close(0)


class LocalSource:
    """Batches from ``make(i)`` for i = 0, 1, ...; its position is saved with checkpoints."""

    def __init__(self, make: Callable[[int], Batch]) -> None:
        self.make = make
        self.position = 0

    def next(self) -> TrainBatch:
        t = time.perf_counter()
        b = to_train_batch(self.make(self.position))
        b.wait_s = time.perf_counter() - t
        self.position += 1
        return b

    def __iter__(self) -> Iterator[TrainBatch]:
        while True:
            yield self.next()

    def state_dict(self) -> dict[str, int]:
        return {"position": self.position}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.position = int(state.get("position", 0))

    def close(self) -> None:
        pass


def collect_poses(source: StreamSource | LocalSource, n: int) -> np.ndarray:
    """At least ``n`` training poses from the source, for fitting the whitening."""
    got: list[np.ndarray] = []
    count = 0
    while count < n:
        b = source.next()
        got.append(b.poses.numpy())
        count += len(b.poses)
    return np.concatenate(got)


def request_eval_set(
    address: str, seed: int, count: int, timeout_s: float = 300.0, chunk: int = 500
) -> Batch:
    """A fixed evaluation set of the test scenes from a generator's render server."""
    ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context.instance()
    parts: list[Batch] = []
    for start in range(0, count, chunk):
        sock = ctx.socket(zmq.REQ)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVTIMEO, int(timeout_s * 1000))
        sock.connect(address)
        try:
            n = min(chunk, count - start)
            # chunks are sub-sets drawn from their own seeds: the same (seed, count) gives the same set
            sock.send_multipart(
                encode_request(
                    RenderRequest(seed=seed + start, count=n, request_id=f"eval-{start}")
                )
            )
            try:
                parts.append(decode_reply(sock.recv_multipart(copy=False)))
            except zmq.Again:
                raise NoDataError(
                    f"the render server at {address} did not answer within {timeout_s:.0f} s; "
                    "start a generator with --reply-address there"
                ) from None
            except RemoteError as e:
                raise NoDataError(
                    f"the render server at {address} refused the evaluation set: {e}"
                ) from e
        finally:
            sock.close(0)
    return concat_batches(parts)


def concat_batches(parts: list[Batch]) -> Batch:
    if len(parts) == 1:
        return parts[0]
    h0 = parts[0].header
    samples = tuple(s for p in parts for s in p.header.samples)
    images = np.concatenate([p.images for p in parts])
    poses = np.concatenate([p.poses for p in parts])
    header = BatchHeader(
        region=h0.region,
        replica=h0.replica,
        sequence=0,
        batch_size=len(samples),
        image_shape=(images.shape[0], images.shape[1], images.shape[2], images.shape[3]),
        samples=samples,
    )
    return Batch(header, images, poses)
