"""Where training batches come from: the generator's stream, or any local iterator.

Every source is a ``BatchSource``: ``next()`` gives a ``TrainBatch``, and its
position can be saved and restored with a checkpoint. ``StreamSource`` binds a
PULL socket (replicas connect to it), decodes frames on a background thread into
tensors that are the received messages' own memory (or one copy into pinned memory
when a GPU is present), counts and logs every rejected frame, and keeps a few
batches prefetched, so the accelerator does not wait
while the farm keeps up. ``LocalSource`` serves batches from a function of the
batch index (deterministic, so a resumed run sees the same next batch); tests
wire the generator into it in-process. ``BatchDataset`` wraps any source as a
``torch.utils.data.IterableDataset``, so the stream feeds a user's own loop.
"""

from __future__ import annotations

import logging
import math
import os
import queue
import shutil
import socket
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
import zmq
from torch import Tensor
from torch.utils.data import IterableDataset
from tqdm import tqdm
from zmq.utils.monitor import recv_monitor_message

from protocols import (
    STREAM_ADDRESS,
    Augmentation,
    Batch,
    BatchHeader,
    Camera,
    FrameError,
    Overview,
    OverviewRequest,
    RemoteError,
    RenderRequest,
    Request,
    Split,
    decode_batch,
    decode_overview,
    decode_reply,
    encode_request,
)
from protocols.curve import CurveKeys, secure, start_authenticator
from protocols.throttle import Throttle
from trainer.errors import Interrupted, NoDataError, TrainerError

log = logging.getLogger("hinted.data")
MAX_MESSAGE_MIB = 256.0
"""The largest frame part the stream accepts by default (a paper-scale batch, 64 x 224 x
224 x 3, is 9.2 MiB; 64 crops of 1024 x 1024 are 192 MiB)."""
ACTIVE_S = 3.0
"""Data flows while some replica's batch was read this recently: replicas' silence counts."""
MIN_SIDE = 8
"""The smallest image side a batch may have (the generator renders at least 8 pixels)."""


@dataclass
class TrainBatch:
    images: Tensor  # (B, H, W, 3) uint8
    poses: Tensor  # (B, 4) float64: x, y, altitude, yaw
    scene_ids: list[str]
    wait_s: float = 0.0  # how long the consumer waited for it
    camera: Camera | None = None  # the camera that took the images (from the frame header)
    crs: str | None = None  # the CRS of the poses' x and y (from the frame header)
    # what the sending generator drew its crops' looks from (from the frame header): None,
    # crops as the scenes are
    augmentation: Augmentation | None = None


@runtime_checkable
class BatchSource(Protocol):
    """Where a trainer's batches come from."""

    def next(self) -> TrainBatch:
        """The next batch; raises ``NoDataError`` when none comes in time."""
        ...

    def __iter__(self) -> Iterator[TrainBatch]: ...

    def state_dict(self) -> dict[str, int]:
        """The source's position, saved with a checkpoint."""
        ...

    def load_state_dict(self, state: dict[str, int]) -> None: ...

    def close(self) -> None: ...


class BatchDataset(IterableDataset[tuple[Tensor, Tensor]]):
    """A source as an ``IterableDataset`` of (images (B, H, W, 3) uint8, poses (B, 4)
    float64) batches, for a training loop of one's own: use it with
    ``DataLoader(dataset, batch_size=None)`` (the batches come batched) and no worker
    processes (a stream's socket lives in this process). ``steps`` bounds it."""

    def __init__(self, source: BatchSource, steps: int | None = None) -> None:
        self.source = source
        self.steps = steps

    def __iter__(self) -> Iterator[tuple[Tensor, Tensor]]:
        info = torch.utils.data.get_worker_info()
        if info is not None:
            raise TrainerError(
                "BatchDataset cannot be split over DataLoader workers (each would need its own "
                "stream); use num_workers=0: the source already prefetches on its own thread"
            )
        n = 0
        while self.steps is None or n < self.steps:
            b = self.source.next()
            n += 1
            yield b.images, b.poses


def offset_port(address: str, rank: int) -> str:
    """tcp://host:5555 for rank 0, tcp://host:5556 for rank 1, ...: one stream per rank."""
    head, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise TrainerError(
            f"with several ranks --stream-address needs an explicit port, got {address!r}"
        )
    return f"{head}:{int(port) + rank}"


RECEIVE = ("view", "copy", "pinned")
"""How a received frame becomes a batch's tensors (``StreamSource(receive=...)``):

- ``view``: the tensors are the received message's own memory, no copy (ZeroMQ hands each
  message over whole and frees it when the last view goes: the batch keeps it alive);
- ``copy``: one copy out of it (the path before issue 37, and what a source whose buffers
  are reused needs);
- ``pinned``: one copy straight into page-locked memory (torch's caching host allocator),
  for a non-blocking copy to a GPU; before issue 37 this was a copy and a second one into
  pinned memory.

benchmarks/stream_bench.py measures them side by side."""


def _checked_receive(receive: str) -> str:
    if receive not in RECEIVE:
        raise TrainerError(f"receive must be one of {', '.join(RECEIVE)}, got {receive!r}")
    return receive


def to_train_batch(b: Batch, receive: str = "copy") -> TrainBatch:
    """A decoded batch as tensors, ``receive`` saying how (``RECEIVE``). A ``view`` of
    arrays that are not writable (a frame built from ``bytes``) is a copy instead: torch has
    no read-only tensors."""
    _checked_receive(receive)
    if receive == "view" and b.images.flags.writeable and b.poses.flags.writeable:
        images, poses = torch.from_numpy(b.images), torch.from_numpy(b.poses)
    elif receive == "pinned":
        images = torch.empty(b.images.shape, dtype=torch.uint8, pin_memory=True)
        poses = torch.empty(b.poses.shape, dtype=torch.float64, pin_memory=True)
        np.copyto(images.numpy(), b.images)
        np.copyto(poses.numpy(), b.poses)
    else:
        images = torch.from_numpy(np.array(b.images))  # one copy out of the receive buffer
        poses = torch.from_numpy(np.array(b.poses))
    return TrainBatch(
        images,
        poses,
        [s.scene_id for s in b.header.samples],
        camera=b.header.camera,
        crs=b.header.crs,
        augmentation=b.header.augmentation,
    )


class StreamSource:
    """Batches from generator replicas that connect to ``address``.

    It follows the replicas: each one's first batch is logged, a connection that
    closes is a warning, as is a replica that has sent nothing for
    ``replica_timeout_s`` while training goes on with the others; a replica that
    comes back (a restarted one has a new identity) is logged as joining. With
    ``curve`` keys only generators whose public key is in the keys' ``peers``
    folder get in; a refused handshake is a warning.

    The run's camera is its own, not whoever sends first: with ``hold_for_camera`` no frame
    is read (the generators wait, by back-pressure) until ``use_camera`` names it (from the
    render server's evaluation set, or a resumed checkpoint); without, the first accepted
    batch's camera is the run's.

    Nothing a peer sends stops it. A message part larger than ``max_message_mib`` drops its
    connection before it is allocated (ZeroMQ's MAXMSGSIZE), and is counted as ``too-large``
    once, whether it was the connection's first frame or its hundredth. ZeroMQ says only
    that a connection closed, not why, so the source holds a duplicate of each accepted
    connection's socket and, when ZeroMQ closes it, looks at which side closed it
    (``_dropped``): a sender that closed (a generator that stops, the empty reconnect of a
    sender that then closes) is not counted. A connection closed before its duplicate could
    be taken is judged by its frames: its last ones are still read after ZeroMQ says it
    closed (each frame names its connection, ``SRCFD``), so one that delivered a frame was
    closed by its sender (a generator that sent a few batches and stopped while this side
    was busy), and one the socket has nothing left of was dropped at its first frame. The
    duplicate keeps a dropped connection open until that look, a fraction of a millisecond:
    frames its sender had queued behind the oversize part go into it and are lost with it
    (before, they went out on the reconnect). Every frame that does not decode, whose camera
    is not the run's (``camera``), whose images are smaller than ``MIN_SIDE`` pixels
    (``shape``), or that fails in any other way (``internal``), is counted in ``rejected`` by
    reason and logged at a bounded rate; the next one is received as usual. A wait for data that times out says how many frames arrived and why each kind
    was refused.

    ``receive`` says how a frame becomes tensors (``RECEIVE``; by default the message's own
    memory, or one copy into pinned memory where CUDA is present). With ``local_ipc`` a tcp
    source also binds a private ipc endpoint, ``local_endpoint``, for generators started on
    the same host (``hinted-train --generators``); the others connect to ``endpoint``.
    """

    def __init__(
        self,
        address: str = STREAM_ADDRESS,
        *,
        prefetch: int = 4,
        timeout_s: float = 120.0,
        replica_timeout_s: float = 60.0,
        rcvhwm: int = 4,
        receive: str | None = None,
        curve: CurveKeys | None = None,
        context: zmq.Context[zmq.Socket[bytes]] | None = None,
        max_message_mib: float = MAX_MESSAGE_MIB,
        hold_for_camera: bool = False,
        gone: Callable[[], str | None] | None = None,
        local_ipc: bool = False,
    ) -> None:
        self.address = address
        self.throttle = Throttle(log)
        self.camera: Camera | None = None  # the run's; every accepted batch's
        self.camera_from = "its first batch"  # where the camera came from, for the messages
        self._camera_known = threading.Event()
        if not hold_for_camera:
            self._camera_known.set()
        self.max_message_mib = max_message_mib
        # polled at every next(): why no data can come any more (the local generators that
        # feed this stream have exited, say); it may raise to stop the wait (a signal)
        self.gone = gone
        self.timeout_s = timeout_s
        self.replica_timeout_s = replica_timeout_s
        if receive is None:  # pinned memory is for a copy to a GPU, and needs one
            receive = "pinned" if torch.cuda.is_available() else "view"
        self.receive = _checked_receive(receive)
        self.rejected: Counter[str] = Counter()
        self._why: dict[str, str] = {}  # reason -> its last message
        self.refused = 0  # handshakes refused (CURVE)
        # connection fd -> a duplicate of its socket (None: closed before it could be taken),
        # to tell when it closes whether its sender closed it or MAXMSGSIZE dropped it
        self._peers: dict[int, socket.socket | None] = {}
        # connections closed before their duplicate was taken: judged by whether a frame of
        # theirs is still read (their sender closed them) or none is left (dropped)
        self._unsure: set[int] = set()
        self.received = 0
        self.connections = 0
        self.last_seen: dict[str, float] = {}  # replica -> monotonic time of its last batch
        self.silent: set[str] = set()
        self._quiet: dict[str, float] = {}  # replica -> seconds the trainer waited since its last
        self._last_check = time.monotonic()
        self._waiting = threading.Event()  # set while next() waits for a batch
        self._last_frame = -math.inf  # when a batch was last read, from any replica
        self._replica_lock = threading.Lock()
        self._failed_handshakes = 0
        self._queue: queue.Queue[TrainBatch] = queue.Queue(maxsize=prefetch)
        self._stop = threading.Event()
        self._interrupted = threading.Event()
        self._ctx = context or zmq.Context.instance()
        self._auth = start_authenticator(self._ctx, curve) if curve is not None else None
        self._sock = self._ctx.socket(zmq.PULL)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.setsockopt(zmq.RCVHWM, rcvhwm)
        self._sock.setsockopt(zmq.MAXMSGSIZE, int(max_message_mib * 2**20))
        if curve is not None:
            secure(self._sock, curve, server=True)
        self._monitor = self._sock.get_monitor_socket(
            zmq.EVENT_ACCEPTED
            | zmq.EVENT_HANDSHAKE_SUCCEEDED
            | zmq.EVENT_DISCONNECTED
            | zmq.EVENT_HANDSHAKE_FAILED_AUTH
            | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
            | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
        )
        try:
            self._bind(address)
        except zmq.ZMQError as e:
            self._close_sockets()
            raise NoDataError(
                f"cannot bind the stream address {address!r}: {e}; choose a free port with "
                "--stream-address"
            ) from None
        self.endpoint = self._sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self.local_endpoint = self.endpoint
        self._ipc_dir: str | None = None
        if local_ipc and self.endpoint.startswith("tcp://"):
            self._bind_local_ipc()
        self._thread = threading.Thread(target=self._receive, name="stream-source", daemon=True)
        self._thread.start()

    def use_camera(self, camera: Camera, source: str) -> None:
        """The run's camera, from ``source`` (say "the render server's evaluation set"):
        only its batches are accepted, and with ``hold_for_camera`` reading starts now."""
        self.camera, self.camera_from = camera, source
        self._camera_known.set()

    def accept_first_camera(self) -> None:
        """Start reading with no camera named: the first accepted batch's is the run's."""
        self._camera_known.set()

    def _bind_local_ipc(self) -> None:
        """Also bind an ipc endpoint in a private folder (``local_endpoint``) for generators
        on this host: ZeroMQ's ipc leaves out the TCP stack, and its ceiling is the higher
        one (benchmarks/stream_bench.py measures both). Where it cannot be bound (no Unix
        sockets, a temporary folder whose path is too long) the local generators use tcp."""
        try:
            folder = tempfile.mkdtemp(prefix="hinted-stream-")  # mode 0700: this user's alone
        except OSError as e:  # no writable temporary folder: tcp serves them as well
            log.info("local generators use %s: no folder for an ipc socket (%s)", self.endpoint, e)
            return
        address = f"ipc://{folder}/stream"
        try:
            self._sock.bind(address)
        except zmq.ZMQError as e:
            os.rmdir(folder)
            log.info("local generators use %s: cannot bind %s (%s)", self.endpoint, address, e)
            return
        self._ipc_dir, self.local_endpoint = folder, address

    def _bind(self, address: str, wait_s: float = 10.0) -> None:
        """Bind, waiting a little while the port is in use: ZeroMQ closes sockets in the
        background, so a source closed just before (the previous model of a farm run) may
        still hold it."""
        deadline = time.monotonic() + wait_s
        while True:
            try:
                self._sock.bind(address)
                return
            except zmq.ZMQError as e:
                if e.errno != zmq.EADDRINUSE or time.monotonic() > deadline:
                    raise
                time.sleep(0.1)

    def _receive(self) -> None:
        poller = zmq.Poller()
        poller.register(self._sock, zmq.POLLIN)
        poller.register(self._monitor, zmq.POLLIN)
        while not self._stop.is_set():
            if not self._camera_known.is_set():  # not a frame read before the camera is known
                if self._monitor.poll(100, zmq.POLLIN):
                    self._drain_events()
                continue
            poller.poll(100)
            # every event, before the next frame: a connection's ACCEPTED is queued before its
            # first frame can be read, so the frame is credited to it and not to an earlier
            # connection that had the same descriptor (and was dropped mid-frame)
            self._drain_events()
            self._check_silence()
            # asked after the events: ZeroMQ makes a connection's frames readable before it
            # says the connection closed, so what a closed connection sent is readable now
            if not self._sock.poll(0, zmq.POLLIN):
                self._settle_unsure()
                continue
            frames = self._sock.recv_multipart(copy=False)
            self._unsure.discard(frames[0].get(zmq.SRCFD))  # it delivered: its sender closed it
            try:
                decoded = decode_batch(frames)
                self._check_camera(decoded.header)
                batch = to_train_batch(decoded, self.receive)
            except FrameError as e:
                self._reject(e.reason, str(e))
                continue
            except Exception as e:  # whatever one frame causes, the next is received
                log.debug("frame failed", exc_info=True)
                self._reject("internal", f"{type(e).__name__}: {str(e)[:200]}")
                continue
            self._seen(decoded.header.replica)
            self.received += 1
            while not self._stop.is_set():  # back-pressure: the trainer is behind
                try:
                    self._queue.put(batch, timeout=0.01)
                    break
                except queue.Full:  # the events go on meanwhile: a new connection's socket
                    self._drain_events()  # is duplicated while it is open, a closed one
                    self._check_silence()  # judged (and its duplicate let go) at once

    def _judge_closed(self, fd: int) -> None:
        """Count the connection ``fd``, now closed, as ``too-large`` if this side dropped it;
        one closed before its duplicate was taken is judged by its frames (``_unsure``)."""
        if fd not in self._peers:
            return
        peer = self._peers.pop(fd)
        if peer is None:
            self._unsure.add(fd)
        elif _dropped(peer):
            self._count_drop()

    def _settle_unsure(self) -> None:
        """Nothing is left to read: a connection that closed before its duplicate was taken
        and delivered no frame was dropped at its first frame's header."""
        for _ in range(len(self._unsure)):
            self._count_drop()
        self._unsure.clear()

    def _count_drop(self) -> None:
        self._reject(
            "too-large",
            f"a generator's connection was dropped mid-frame: a frame part over "
            f"--max-frame-mib ({self.max_message_mib:g} MiB) drops its sender before it is "
            "allocated; raise --max-frame-mib, or send smaller frames",
        )

    def _reject(self, reason: str, message: str) -> None:
        self.rejected[reason] += 1
        self._why[reason] = message
        self.throttle.warn(
            reason,
            "rejected a frame (%s; %d rejected so far)",
            message,
            sum(self.rejected.values()),
        )

    def _check_camera(self, h: BatchHeader) -> None:
        """Every batch of one run comes from one camera: the first accepted batch's."""
        _, height, width, _ = h.image_shape
        if min(height, width) < MIN_SIDE:
            raise FrameError(
                "shape", f"images of {height} x {width} pixels; training needs {MIN_SIDE} or more"
            )
        if self.camera is None:
            self.camera = h.camera
            return
        if h.camera != self.camera:
            c, mine = h.camera, self.camera
            raise FrameError(
                "camera",
                f"a {c.width} x {c.height} px, {c.hfov_deg:g} degree camera from {h.replica}; "
                f"this run trains on {mine.width} x {mine.height} px, {mine.hfov_deg:g} degrees "
                f"(the camera of {self.camera_from}): give that generator the run's camera",
            )

    def _seen(self, replica: str) -> None:
        with self._replica_lock:
            if replica not in self.last_seen:
                log.info("replica %s joined (%d sending)", replica, len(self._live()) + 1)
            elif replica in self.silent:
                log.info("replica %s is sending again", replica)
            self.silent.discard(replica)
            self.last_seen[replica] = self._last_frame = time.monotonic()
            self._quiet[replica] = 0.0

    def live(self) -> list[str]:
        """Replicas that sent a batch within ``replica_timeout_s``."""
        with self._replica_lock:
            return self._live()

    def _live(self) -> list[str]:
        return [r for r in self.last_seen if r not in self.silent]

    def _check_silence(self) -> None:
        with self._replica_lock:
            self._check_silence_locked()

    def _check_silence_locked(self) -> None:
        """A replica's silence counts only while data flows (the trainer waits for a batch, or
        some replica's batch was read within ``ACTIVE_S``): while the trainer sets up,
        evaluates or saves, back-pressure holds every replica, and their quiet is its doing."""
        now = time.monotonic()
        dt, self._last_check = now - self._last_check, now
        flowing = self._waiting.is_set() or now - self._last_frame < ACTIVE_S
        if not flowing:  # nothing read for a while: the trainer holds every replica back
            return
        for replica in self.last_seen:
            if replica in self.silent:
                continue
            self._quiet[replica] = self._quiet.get(replica, 0.0) + dt
            if self._quiet[replica] > self.replica_timeout_s:
                log.warning(
                    "replica %s has sent nothing for %.0f s while the trainer waited for data; "
                    "training goes on with %d other replica(s)",
                    replica,
                    self._quiet[replica],
                    len(self._live()) - 1,
                )
                self.silent.add(replica)

    def _drain_events(self) -> None:
        while self._monitor.poll(0, zmq.POLLIN):
            self._on_event(recv_monitor_message(self._monitor))

    def _on_event(self, ev: Mapping[str, Any]) -> None:
        kind = ev["event"]
        if kind == zmq.EVENT_ACCEPTED:
            fd = int(ev["value"])
            self._judge_closed(fd)  # (an earlier connection of the number, not yet judged)
            if fd in self._unsure:  # its frames can no longer be told from the new one's
                self._unsure.discard(fd)
                self._count_drop()
            self._peers[fd] = _duplicate(fd)
        elif kind == zmq.EVENT_HANDSHAKE_SUCCEEDED:
            self.connections += 1
        elif kind in (
            zmq.EVENT_HANDSHAKE_FAILED_AUTH,
            zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL,
            zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL,
        ):
            self._failed_handshakes += 1
            self.refused += 1
            why = (
                "its key is not in the trainer's peers folder"
                if kind == zmq.EVENT_HANDSHAKE_FAILED_AUTH
                else "the handshake failed (a wrong server key, or CURVE on one side only)"
            )
            self.throttle.warn("refused", "refused a generator on %s: %s", self.endpoint, why)
        elif kind == zmq.EVENT_DISCONNECTED:
            if self._failed_handshakes:  # the refused peer's connection closing (not a drop)
                self._failed_handshakes -= 1
                peer = self._peers.pop(int(ev["value"]), None)
                if peer is not None:
                    peer.close()
            else:
                self._judge_closed(int(ev["value"]))
                self.connections = max(0, self.connections - 1)
                log.warning(
                    "a generator disconnected from %s; %d connection(s) left",
                    self.endpoint,
                    self.connections,
                )

    def interrupt(self) -> None:
        """Make a waiting (or the next) ``next()`` raise ``Interrupted`` (a stop signal)."""
        self._interrupted.set()

    def next(self) -> TrainBatch:
        t = time.perf_counter()
        deadline = t + self.timeout_s
        warn_at = t + min(30.0, self.timeout_s / 2)
        while True:
            if self._interrupted.is_set():
                raise Interrupted("stopped while waiting for a batch")
            why = self.gone() if self.gone is not None else None
            if why is not None:
                raise NoDataError(f"no more batches can come to {self.endpoint}: {why}")
            self._waiting.set()
            try:
                b = self._queue.get(timeout=0.5)
                b.wait_s = time.perf_counter() - t
                return b
            except queue.Empty:
                now = time.perf_counter()
                if now > deadline:
                    raise NoDataError(self._no_data()) from None
                if now > warn_at:
                    log.warning(
                        "waiting for data: no batch for %.0f s (%d generator connection(s)); "
                        "giving up after %.0f s",
                        now - t,
                        self.connections,
                        self.timeout_s,
                    )
                    warn_at = now + 30.0
            finally:
                self._waiting.clear()

    def _no_data(self) -> str:
        """Why the wait ended: no frame at all, or frames that were refused, and why."""
        refused = sum(self.rejected.values())
        if not refused:
            return (
                f"no generator sent a batch to {self.endpoint} for {self.timeout_s:.0f} s; start "
                f"one with: hinted-generator run --stream-address {self.endpoint}"
            )
        why = "; ".join(
            f"{reason}: {n} (last: {self._why.get(reason, '?')})"
            for reason, n in self.rejected.most_common()
        )
        return (
            f"no batch this run can use arrived at {self.endpoint} for {self.timeout_s:.0f} s: "
            f"{self.received + refused} frames arrived, {refused} refused ({why})"
        )

    def __iter__(self) -> Iterator[TrainBatch]:
        while True:
            yield self.next()

    def state_dict(self) -> dict[str, int]:
        return {}  # a live stream cannot be rewound: a resumed run continues with fresh samples

    def load_state_dict(self, state: dict[str, int]) -> None:
        pass

    def _close_sockets(self) -> None:
        for peer in self._peers.values():
            if peer is not None:
                peer.close()
        self._peers.clear()
        self._sock.disable_monitor()
        self._monitor.close(0)
        self._sock.close(0)
        if self._auth is not None:
            self._auth.stop()
        if self._ipc_dir is not None:  # ZeroMQ removes the socket file it bound as it closes
            shutil.rmtree(self._ipc_dir, ignore_errors=True)
            self._ipc_dir = None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self._close_sockets()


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


def collect_poses(source: BatchSource, n: int) -> np.ndarray:
    """At least ``n`` training poses from the source, for fitting the whitening; a finite
    set's own poses where the source has them (``poses()``: every one, no batch read)."""
    own = getattr(source, "poses", None)
    if callable(own):
        return np.asarray(own())
    got: list[np.ndarray] = []
    count = 0
    while count < n:
        b = source.next()
        got.append(b.poses.numpy())
        count += len(b.poses)
    return np.concatenate(got)


def _ask(
    address: str,
    request: Request,
    timeout_s: float,
    curve: CurveKeys | None,
    what: str,
    gone: Callable[[], str | None] | None = None,
) -> list[zmq.Frame]:
    """One request to a render server and its reply frames, or ``NoDataError`` in time.
    ``gone`` (polled while waiting) names why no answer can come, a dead local server say."""
    ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context.instance()
    sock = ctx.socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    if curve is not None:
        secure(sock, curve, server=False)
    sock.connect(address)
    deadline = time.monotonic() + timeout_s
    try:
        sock.send_multipart(encode_request(request))
        while not sock.poll(200, zmq.POLLIN):
            why = gone() if gone is not None else None
            if why is not None:
                raise NoDataError(f"no answer for {what} from {address}: {why}")
            if time.monotonic() > deadline:
                raise NoDataError(
                    f"the render server at {address} did not answer {what} within "
                    f"{timeout_s:.0f} s; start a generator with --reply-address there"
                    + (
                        " (and check that both sides use keys from one hinted-farm keys run)"
                        if curve
                        else ""
                    )
                )
        return sock.recv_multipart(copy=False)
    finally:
        sock.close(0)


def request_eval_set(
    address: str,
    seed: int,
    count: int,
    timeout_s: float = 300.0,
    chunk: int = 500,
    curve: CurveKeys | None = None,
    split: Split = Split.test,
    gone: Callable[[], str | None] | None = None,
    clouds: tuple[float, float] | None = None,
) -> Batch:
    """A fixed evaluation set of the test scenes (or ``split``) from a generator's render
    server; ``gone`` as for ``_ask``; ``clouds``: the same samples, each under synthetic
    clouds of a cover drawn from this range."""
    parts: list[Batch] = []
    t0 = time.monotonic()
    bar = tqdm(total=count, desc="evaluation set", unit="crop", disable=not sys.stderr.isatty())
    for start in range(0, count, chunk):
        n = min(chunk, count - start)
        # chunks are sub-sets drawn from their own seeds: the same (seed, count) gives the same set
        req = RenderRequest(
            seed=seed + start, count=n, split=split, request_id=f"eval-{start}", clouds=clouds
        )
        frames = _ask(address, req, timeout_s, curve, "the evaluation set", gone)
        try:
            parts.append(decode_reply(frames))
        except RemoteError as e:
            raise NoDataError(
                f"the render server at {address} refused the evaluation set: {e}"
            ) from e
        except FrameError as e:
            raise NoDataError(f"the render server at {address} sent a bad reply: {e}") from e
        bar.update(n)
        log.info(
            "evaluation set: %d of %d crops from %s (%.0f s)",
            start + n, count, address, time.monotonic() - t0,
        )  # fmt: skip
    bar.close()
    return concat_batches(parts)


def request_overview(
    address: str,
    scene_id: str,
    max_side: int = 512,
    timeout_s: float = 60.0,
    curve: CurveKeys | None = None,
    gone: Callable[[], str | None] | None = None,
) -> Overview:
    """A scene's thumbnail from a render server (its corners are the scene's bounds);
    ``gone`` as for ``_ask``."""
    req = OverviewRequest(scene_id=scene_id, max_side=max_side, request_id=f"overview-{scene_id}")
    frames = _ask(address, req, timeout_s, curve, f"the overview of {scene_id!r}", gone)
    try:
        return decode_overview(frames)
    except RemoteError as e:
        raise NoDataError(f"the render server at {address} refused the overview: {e}") from e
    except FrameError as e:
        raise NoDataError(f"the render server at {address} sent a bad overview: {e}") from e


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
        camera=h0.camera,
        batch_size=len(samples),
        image_shape=(images.shape[0], images.shape[1], images.shape[2], images.shape[3]),
        samples=samples,
    )
    return Batch(header, images, poses)


def _duplicate(fd: int) -> socket.socket | None:
    """A duplicate of ZeroMQ's accepted connection ``fd``, which keeps the connection
    readable after ZeroMQ closes it; None where it is closed already."""
    try:
        dup = os.dup(fd)
    except OSError:
        return None
    try:
        return socket.socket(fileno=dup)
    except OSError:  # the number now names something else than a socket
        os.close(dup)
        return None


def _dropped(peer: socket.socket) -> bool:
    """Whether a connection that ZeroMQ closed, with ``peer`` its duplicate, was dropped
    by this side (MAXMSGSIZE) rather than closed by its sender. The sender closed it when
    the duplicate reads the end of the stream (or a reset); this side dropped it when the
    sender is still there, with the rest of the oversize part unread or nothing yet."""
    try:
        peer.setblocking(False)
        return bool(peer.recv(1, socket.MSG_PEEK))
    except BlockingIOError:  # connected, nothing unread: dropped between two frames' bytes
        return True
    except OSError:  # reset by the sender
        return False
    finally:
        peer.close()
