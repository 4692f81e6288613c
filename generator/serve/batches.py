"""Samples and batches: each sample (scene, pose) is drawn from its own seed, then rendered.

A sample's seed alone reproduces it (which scene of the split, which pose), so a
header that records the seeds makes every batch reproducible. A replica's
stream of seeds derives from the global seed, the replica's identity and the
batch number, so two replicas never draw the same stream and the same identity
replays the same batches.
"""

from __future__ import annotations

import hashlib
import os
import secrets
import socket
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from generator.errors import RegionError
from generator.render.camera import PoseSampler
from generator.render.context import RenderContext
from generator.render.looks import LookPainter, draw_looks
from generator.render.renderer import Renderer
from generator.render.rungs import limit_rungs, prepare_rungs
from generator.scenes.cache import PreparedScene
from generator.scenes.regions import Region
from protocols import BatchHeader, Camera, Look, Pose, SampleInfo, Split, modes_of, poses_array
from protocols.looks import Augmentation


@dataclass(frozen=True)
class Sample:
    """One drawn sample: the scene, the pose (sent in the pose array) and the seed."""

    scene_id: str
    pose: Pose
    seed: int
    modes: tuple[tuple[float, float], ...] = ()  # where the same image is seen; () only here
    look: Look | None = None  # how its crop is made to look; None: as the scene is

    @property
    def info(self) -> SampleInfo:
        """What the header records of it (the pose goes in the pose array)."""
        return SampleInfo(scene_id=self.scene_id, seed=self.seed, modes=self.modes, look=self.look)


def new_replica_id() -> str:
    """A replica identity unique to this start: host name, process id and a random nonce.

    Replicas scaled by ``docker compose`` share their environment but not their host
    name; a restarted container keeps its host name but draws a new nonce, so it
    never replays the stream it already sent.
    """
    return f"{socket.gethostname()}-{os.getpid()}-{secrets.token_hex(4)}"


def batch_seeds(stream_seed: int, replica: str, sequence: int, n: int) -> list[int]:
    """The per-sample seeds of batch ``sequence`` of a replica's stream."""
    key = int.from_bytes(hashlib.blake2b(replica.encode(), digest_size=8).digest(), "little")
    ss = np.random.SeedSequence([stream_seed, key, sequence])
    return [int(s) for s in ss.generate_state(n, dtype=np.uint64)]


def eval_seeds(seed: int, count: int) -> list[int]:
    """The seeds of a fixed evaluation set: the same for the same (seed, count) everywhere."""
    ss = np.random.SeedSequence([seed, 0x5EED])
    return [int(s) for s in ss.generate_state(count, dtype=np.uint64)]


class BatchMaker:
    """Draws samples from seeds over a set of scenes and renders them into batches, each
    sample given a look where the render context has an augmentation."""

    def __init__(
        self, region: Region, render: RenderContext, *, split: Split | None = Split.train
    ) -> None:
        scenes: Sequence[PreparedScene] = (
            region.split(split) if split is not None else region.scenes
        )
        if not scenes:
            raise RegionError(
                f"region {region.name!r} has no {split.value if split else ''} scenes; "
                "give some scenes that split in the manifest, or let the split be drawn"
            )
        self.region = region
        self.camera = camera = render.camera
        self.scenes = tuple(scenes)
        self.sampler = PoseSampler(
            camera,
            region.grid,
            region.validity,
            render.altitude_range,
            render.max_invalid,
            name=region.name,
        )
        self.renderers = {s.id: Renderer(s, render) for s in region.scenes}
        self.augmentation: Augmentation | None = render.augmentation
        if self.augmentation is not None and not self.augmentation.drawn:
            self.augmentation = None
        self.painter = LookPainter({s.id: s for s in region.scenes}, camera)
        # the dates of this split that may lend a sample of each scene their colours
        self.others = {s.id: [o.id for o in self.scenes if o.id != s.id] for s in self.scenes}
        for s in region.scenes:  # the ladder filter's rungs: these altitudes' only
            limit_rungs(s, render)
        for s in self.scenes:  # and built ahead of the stream
            prepare_rungs(s, render)

    def sample(self, seed: int, scene_index: int | None = None) -> Sample:
        """The sample of ``seed``: a scene drawn from it (or the given one) and a valid pose."""
        return self.samples([seed], None if scene_index is None else [scene_index])[0]

    def samples(
        self, seeds: Sequence[int], scene_indexes: Sequence[int] | None = None
    ) -> list[Sample]:
        """``sample`` of each of ``seeds`` (``scene_indexes``: the given scenes), their looks
        drawn together."""
        drawn = []
        for n, seed in enumerate(seeds):
            rng = np.random.default_rng(seed)
            k = int(rng.integers(len(self.scenes)))
            if scene_indexes is not None:
                k = scene_indexes[n] % len(self.scenes)
            scene = self.scenes[k]
            pose = self.sampler.sample(rng)
            modes: tuple[tuple[float, float], ...] = ()
            if scene.descriptor.lookalikes:  # a many-valued truth, known by construction
                found = modes_of(pose, self.camera, scene.descriptor.lookalikes)
                modes = tuple(found) if len(found) > 1 else ()
            drawn.append((scene.id, pose, seed, modes))
        looks: list[Look | None] = [None] * len(drawn)
        if self.augmentation is not None:
            others = [self.others[sid] for sid, *_ in drawn]
            looks = draw_looks(self.augmentation, seeds, others)
        return [
            Sample(scene_id=sid, pose=pose, seed=seed, modes=modes, look=look)
            for (sid, pose, seed, modes), look in zip(drawn, looks, strict=True)
        ]

    def render(self, samples: Sequence[Sample], out: npt.NDArray[np.uint8]) -> None:
        for i, s in enumerate(samples):
            # poses from the sampler are valid in every scene of the region: no second check
            self.renderers[s.scene_id].render(s.pose, out=out[i], max_invalid=None)
        self.painter.apply_many(
            out,
            [s.look for s in samples],
            [s.pose for s in samples],
            [s.scene_id for s in samples],
            [s.seed for s in samples],
        )

    def batch(
        self,
        seeds: Sequence[int],
        out: npt.NDArray[np.uint8],
        *,
        replica: str,
        sequence: int,
        stream_seed: int = 0,
        request_id: str | None = None,
        even: bool = False,
    ) -> tuple[BatchHeader, npt.NDArray[np.float64]]:
        """Render the samples of ``seeds``; ``even`` spreads them over the scenes in turn."""
        samples = self.samples(seeds, range(len(seeds)) if even else None)
        self.render(samples, out)
        return self.header(samples, replica, sequence, stream_seed, request_id), poses_array(
            [s.pose for s in samples]
        )

    def header(
        self,
        samples: Sequence[Sample],
        replica: str,
        sequence: int,
        stream_seed: int = 0,
        request_id: str | None = None,
    ) -> BatchHeader:
        return make_header(
            self.region.name,
            [s.info for s in samples],
            self.camera,
            replica,
            sequence,
            stream_seed,
            request_id,
            self.region.grid.crs,
            self.augmentation,
        )


def make_header(
    region: str,
    samples: Sequence[SampleInfo],
    camera: Camera,
    replica: str,
    sequence: int,
    stream_seed: int = 0,
    request_id: str | None = None,
    crs: str | None = None,
    augmentation: Augmentation | None = None,
) -> BatchHeader:
    return BatchHeader(
        region=region,
        replica=replica,
        stream_seed=stream_seed,
        sequence=sequence,
        batch_size=len(samples),
        camera=camera,
        crs=crs,
        image_shape=(len(samples), camera.height, camera.width, 3),
        samples=tuple(samples),
        request_id=request_id,
        augmentation=augmentation,
    )
