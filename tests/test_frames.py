"""Batch frames: zero-copy round trip and every way a frame can be refused."""

import io
import json
import os
import subprocess
import sys
import tarfile
from pathlib import Path

import numpy as np
import pytest

from protocols import (
    PROTOCOL_VERSION,
    Augmentation,
    BatchHeader,
    Camera,
    FrameError,
    Look,
    Pose,
    RemoteError,
    RenderRequest,
    SampleInfo,
    decode_batch,
    decode_reply,
    decode_request,
    encode_batch,
    encode_error,
    encode_request,
    poses_array,
    poses_from_array,
)

ROOT = Path(__file__).resolve().parents[1]
V3_COMMIT = "e4fe586d39579f5ac001f863b35d0d018a320064"  # the last commit whose protocol was 3
V4_COMMIT = "7b756351f3cc26891c680b422a6afd2cc07dcfe6"  # the last commit whose protocol was 4


def _batch(n: int = 3) -> tuple[BatchHeader, np.ndarray, np.ndarray]:
    poses = [Pose(x=1000.0 + i, y=2000.0, altitude=2500.0, yaw=0.1 * i) for i in range(n)]
    header = BatchHeader(
        region="r",
        replica="host-1-abcd",
        sequence=7,
        batch_size=n,
        camera=Camera(width=6, height=8),
        image_shape=(n, 8, 6, 3),
        samples=tuple(SampleInfo(scene_id="s", seed=i) for i in range(n)),
    )
    images = np.random.default_rng(0).integers(0, 256, size=(n, 8, 6, 3), dtype=np.uint8)
    return header, images, poses_array(poses)


def test_round_trip_is_zero_copy() -> None:
    header, images, poses = _batch()
    parts = encode_batch(header, images, poses)
    assert isinstance(parts[1], memoryview) and np.shares_memory(np.asarray(parts[1]), images)
    wire = [bytes(p) for p in parts]  # what arrives
    batch = decode_batch(wire)
    assert batch.header == header
    assert np.array_equal(batch.images, images) and np.array_equal(batch.poses, poses)
    assert not batch.images.flags.writeable  # a view of the received bytes, not a copy
    assert np.shares_memory(batch.images, np.frombuffer(wire[1], np.uint8))


def _parts() -> list[bytes]:
    return [bytes(p) for p in encode_batch(*_batch())]


def _with_header(change: dict[str, object]) -> list[bytes]:
    parts = _parts()
    doc = json.loads(parts[0])
    doc.update(change)
    return [json.dumps(doc).encode(), parts[1], parts[2]]


@pytest.mark.parametrize(
    ("parts", "reason"),
    [
        (_parts()[:2], "bad-parts"),
        ([b"{not json", *_parts()[1:]], "bad-json"),
        ([b"[1, 2]", *_parts()[1:]], "bad-header"),
        (_with_header({"version": 99}), "wrong-version"),
        (_with_header({"batch_size": 4}), "bad-header"),
        (_with_header({"image_dtype": "float32"}), "bad-header"),
        (_with_header({"image_shape": [3, 8, 6, 4]}), "bad-header"),
        ([_parts()[0], _parts()[1][:-1], _parts()[2]], "bad-size"),
        ([_parts()[0], _parts()[1], _parts()[2][:-8]], "bad-size"),
        ([_parts()[0], _parts()[1], np.zeros((3, 4)).tobytes()], "bad-poses"),  # altitude 0
        (_with_header({"image_shape": [3, 8, 7, 3]}), "bad-header"),  # not the camera's
        (_with_header({"samples": [{"scene_id": "s", "seed": 0, "pose": {}}] * 3}), "bad-header"),
        ([_parts()[0], _parts()[1], np.full((3, 4), np.nan).tobytes()], "bad-poses"),
    ],
    ids=lambda v: v if isinstance(v, str) else "",
)
def test_malformed_frames_are_refused_with_a_reason(parts: list[bytes], reason: str) -> None:
    with pytest.raises(FrameError) as e:
        decode_batch(parts)
    assert e.value.reason == reason


def _many_valued() -> list[bytes]:
    header, images, poses = _batch()
    modes = ((1000.0, 2000.0), (6120.0, 2000.0))
    samples = (SampleInfo(scene_id="s", seed=0, modes=modes), *header.samples[1:])
    many = BatchHeader(**{**header.model_dump(exclude={"version"}), "samples": samples})
    return [bytes(p) for p in encode_batch(many, images, poses)]


def _looked() -> list[bytes]:
    """A batch whose first sample was made to look otherwise (protocol 5)."""
    header, images, poses = _batch()
    look = Look(gain=(1.1, 1.0, 0.9), haze=0.2, clouds=None)
    samples = (SampleInfo(scene_id="s", seed=0, look=look), *header.samples[1:])
    looked = BatchHeader(
        **{**header.model_dump(exclude={"version"}), "samples": samples},
        augmentation=Augmentation(cloud_probability=0.5),
    )
    return [bytes(p) for p in encode_batch(looked, images, poses)]


def test_each_frame_carries_the_lowest_version_that_holds_it_and_readers_say_who_is_newer() -> None:
    from protocols.frames import OLDEST_VERSION

    one, many, looked = _parts(), _many_valued(), _looked()
    assert json.loads(one[0])["version"] == OLDEST_VERSION == 3  # what a version-3 reader takes
    assert json.loads(many[0])["version"] == 4  # modes need 4
    assert json.loads(looked[0])["version"] == PROTOCOL_VERSION == 5  # looks need 5
    assert json.loads(encode_request(RenderRequest(seed=1, count=2))[0])["version"] == 3
    cloudy = RenderRequest(seed=1, count=2, clouds=(0.0, 0.1))
    assert json.loads(encode_request(cloudy)[0])["version"] == 5
    assert decode_request(encode_request(cloudy)) == cloudy
    # this reader reads all three
    assert decode_batch(one).header.samples[0].modes == ()
    assert decode_batch(many).header.samples[0].modes == ((1000.0, 2000.0), (6120.0, 2000.0))
    got = decode_batch(looked).header
    assert got.samples[0].look is not None and got.samples[0].look.haze == 0.2
    assert got.samples[1].look is None and got.augmentation == Augmentation(cloud_probability=0.5)
    # a newer sender, an older one, a version that is no number: one line each, by name
    with pytest.raises(FrameError, match=r"version 6, newer than this side's \(it reads 3 to 5\)"
                       r".*upgrade this side") as e:  # fmt: skip
        decode_batch(_with_header({"version": 6}))
    assert e.value.reason == "wrong-version"
    with pytest.raises(FrameError, match=r"version 2, older than this side reads.*upgrade it"):
        decode_batch(_with_header({"version": 2}))
    with pytest.raises(FrameError, match=r"version '3', not a version number"):
        decode_batch(_with_header({"version": "3"}))
    with pytest.raises(FrameError, match="not a version number"):
        decode_request([b'{"version": true, "kind": "render", "seed": 1, "count": 1}'])
    # what version 3 cannot carry is refused, not read as if it could
    doc = json.loads(many[0])
    doc["version"] = 3
    with pytest.raises(FrameError, match="modes need protocol version 4") as e:
        decode_batch([json.dumps(doc).encode(), *many[1:]])
    assert e.value.reason == "bad-header"
    doc = json.loads(looked[0])
    doc["version"] = 4
    with pytest.raises(FrameError, match="need protocol version 5") as e:
        decode_batch([json.dumps(doc).encode(), *looked[1:]])
    assert e.value.reason == "bad-header"
    doc = json.loads(encode_request(cloudy)[0])
    doc["version"] = 4
    with pytest.raises(FrameError, match="clouds need protocol version 5"):
        decode_request([json.dumps(doc).encode()])
    with pytest.raises(ValueError, match="cover range"):
        RenderRequest(seed=1, count=2, clouds=(0.2, 0.1))


@pytest.mark.parametrize(
    ("commit", "version", "reads"),
    [(V3_COMMIT, 3, {"one"}), (V4_COMMIT, 4, {"one", "many"})],
    ids=["version-3", "version-4"],
)
def test_an_older_reader_takes_what_its_version_carries_and_refuses_the_rest_by_version(
    tmp_path: Path, commit: str, version: int, reads: set[str]
) -> None:
    """The readers of the releases before versions 4 and 5, from git history (skipped
    without it): a newer generator still feeds them what they can read, and what they
    cannot is refused by version, not as an unknown key."""
    old = tmp_path / "old"
    old.mkdir()
    try:
        archive = subprocess.run(
            ["git", "-C", str(ROOT), "archive", commit, "protocols"],
            capture_output=True, check=True, timeout=60,
        ).stdout  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        pytest.skip(f"git history with {commit[:10]} (protocol {version}) is not here")
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(old, filter="data")
    frames = {"one": _parts(), "many": _many_valued(), "looked": _looked()}
    for name, parts in frames.items():
        for i, part in enumerate(parts):
            (tmp_path / f"{name}{i}").write_bytes(part)
    reader = (
        "import sys\n"
        "from pathlib import Path\n"
        "from protocols import FrameError, decode_batch, PROTOCOL_VERSION\n"
        f"assert PROTOCOL_VERSION == {version}, PROTOCOL_VERSION\n"
        "for name in ('one', 'many', 'looked'):\n"
        "    parts = [Path(sys.argv[1], f'{name}{i}').read_bytes() for i in range(3)]\n"
        "    try:\n"
        "        print(name, 'ok', len(decode_batch(parts).header.samples))\n"
        "    except FrameError as e:\n"
        "        print(name, 'refused', e.reason, e)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", reader, str(tmp_path)], capture_output=True, text=True,
        env={**os.environ, "PYTHONPATH": str(old)}, cwd=old, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    lines = dict(line.split(" ", 1) for line in out.stdout.splitlines())
    assert set(lines) == set(frames)
    for name, line in lines.items():
        if name in reads:
            assert line == "ok 3", (name, line)
        else:
            sent = json.loads(frames[name][0])["version"]
            assert line.startswith("refused wrong-version"), (name, line)
            assert f"protocol version {sent}" in line and "extra" not in line, (name, line)


def test_requests_and_error_replies() -> None:
    req = RenderRequest(seed=3, count=10, request_id="q1")
    assert decode_request(encode_request(req)) == req
    with pytest.raises(ValueError, match="either scene_id and poses, or seed and count"):
        RenderRequest(seed=3, count=10, scene_id="s", poses=(Pose(x=0, y=0, altitude=1),))
    with pytest.raises(FrameError) as e:
        decode_request([b'{"version": 3, "kind": "render", "count": -1}'])
    assert e.value.reason == "bad-request"
    with pytest.raises(RemoteError, match="unknown-scene: no scene 'x'") as r:
        decode_reply(encode_error("unknown-scene", "no scene 'x'", "q1"))
    assert r.value.reply.request_id == "q1"
    header, images, poses = _batch()
    assert decode_reply([bytes(p) for p in encode_batch(header, images, poses)]).header == header


def test_the_pose_array_is_the_only_pose_and_the_camera_travels_in_the_header() -> None:
    header, images, poses = _batch()
    doc = json.loads(encode_batch(header, images, poses)[0])
    assert all(set(s) == {"scene_id", "seed"} for s in doc["samples"])
    assert doc["camera"] == {"width": 6, "height": 8, "hfov_deg": 100.0}
    batch = decode_batch([bytes(p) for p in encode_batch(header, images, poses)])
    assert poses_from_array(batch.poses) == [
        Pose(x=1000.0 + i, y=2000.0, altitude=2500.0, yaw=0.1 * i) for i in range(3)
    ]


def test_overview_requests_and_replies_round_trip() -> None:
    from protocols import (
        Bounds,
        OverviewHeader,
        OverviewRequest,
        SceneDescriptor,
        decode_overview,
        encode_overview,
    )

    req = OverviewRequest(scene_id="s1", max_side=64, request_id="o")
    assert decode_request(encode_request(req)) == req
    scene = SceneDescriptor(
        id="s1", crs="EPSG:32632", bounds=Bounds(left=0, bottom=0, right=200, top=100),
        pixel_size=10, width=20, height=10,
    )  # fmt: skip
    img = np.arange(32 * 64 * 3, dtype=np.uint8).reshape(32, 64, 3)
    got = decode_overview(
        [
            bytes(p)
            for p in encode_overview(OverviewHeader(scene=scene, image_shape=(32, 64, 3)), img)
        ]
    )
    assert got.header.bounds == scene.bounds and np.array_equal(got.image, img)
    with pytest.raises(RemoteError, match="unknown-scene"):
        decode_overview(encode_error("unknown-scene", "no scene 'x'"))
    with pytest.raises(FrameError) as e:
        decode_overview(
            [
                encode_overview(OverviewHeader(scene=scene, image_shape=(32, 64, 3)), img)[0],
                b"short",
            ]
        )
    assert e.value.reason == "bad-size"
