"""hinted-locate: a user's frame in, a pose out (the command line and POST /localize).

A PoseNet2 trained here on the fake tile (a few hundred steps of the small CNN) localizes
crops rendered at known poses better than the mean pose; bad frames get clear errors.
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from generator.render.context import RenderContext
from generator.render.renderer import Renderer
from generator.scenes.cache import SceneCache
from generator.scenes.regions import Region, build_region
from generator.scenes.sources import SceneSource
from generator.serve.batches import BatchMaker, batch_seeds
from orchestration.locate_api import create_app
from orchestration.locate_cli import main
from protocols import Batch, Camera, decode_batch, encode_batch
from tests.conftest import write_fake_tile
from trainer.data.stream import LocalSource
from trainer.errors import ImageError, ImageTooLargeError, NotAnImageError
from trainer.infer.hints import RefineConfig
from trainer.infer.locate import Locator, decode_frame
from trainer.nets.models import ModelConfig
from trainer.train import TrainConfig, Trainer

CAM = Camera(width=32, height=32)
ALT = (120.0, 200.0)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("locate")
    region = build_region(
        "fake",
        [SceneSource(write_fake_tile(tmp / "fake.tif"), scene_id="fake")],
        cache=SceneCache(tmp / "c"),
    )
    maker = BatchMaker(region, RenderContext(CAM, ALT), split=None)

    def make(i: int) -> Batch:
        buf = np.empty((16, CAM.height, CAM.width, 3), np.uint8)
        header, poses = maker.batch(
            batch_seeds(0, "local", i, 16), buf, replica="local", sequence=i
        )
        return decode_batch([bytes(p) for p in encode_batch(header, buf, poses)])

    runs = {}
    for kind, steps in (("posenet2", 300), ("hinted_residual", 20)):
        cfg = TrainConfig(
            model=ModelConfig(kind=kind, backbone="small", hidden=(64,)),  # type: ignore[arg-type]
            steps=steps,
            lr=1e-3,
            whitening_poses=2000,
            eval_every=0,
            log_every=50,
            checkpoint_every=10_000,
            refine=RefineConfig(max_iter=10),
        )
        Trainer(cfg, LocalSource(make), tmp / kind).train()
        runs[kind] = tmp / kind / "checkpoint.pt"
    return {"region": region, "maker": maker, "runs": runs, "tmp": tmp}


def png(img: np.ndarray) -> bytes:
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR if img.shape[2] == 3 else cv2.COLOR_RGBA2BGRA)
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def _crops(region: Region, maker: BatchMaker, n: int) -> tuple[list[np.ndarray], np.ndarray]:
    samples = [maker.sample(10_000 + i) for i in range(n)]
    r = Renderer(region.scenes[0], RenderContext(CAM))
    return [r.render(s.pose, max_invalid=None) for s in samples], np.array(
        [[s.pose.x, s.pose.y] for s in samples]
    )


def test_a_rendered_crop_is_localized_better_than_the_mean_pose(trained: dict[str, Any]) -> None:
    loc = Locator(trained["runs"]["posenet2"])
    assert loc.camera == CAM and loc.crs == "EPSG:32632"  # both recorded from the frames
    images, truth = _crops(trained["region"], trained["maker"], 40)
    got = np.array(
        [
            (a.pose.x, a.pose.y)
            for a in (
                loc.locate(decode_frame(png(im), f"crop {i}", CAM)[0])
                for i, im in enumerate(images)
            )
        ]
    )
    err = np.linalg.norm(got - truth, axis=1)
    mean_pose = truth.mean(axis=0)  # the best constant answer on these very crops
    err_mean = np.linalg.norm(truth - mean_pose, axis=1)
    assert np.median(err) < 0.6 * np.median(err_mean), (np.median(err), np.median(err_mean))


def test_a_hinted_model_answers_with_hypotheses(trained: dict[str, Any]) -> None:
    loc = Locator(trained["runs"]["hinted_residual"], hints=12)
    images, _ = _crops(trained["region"], trained["maker"], 1)
    a = loc.locate(images[0], "crop")
    assert sum(h.support for h in a.hypotheses) == pytest.approx(1.0)
    assert a.pose == a.hypotheses[0].pose
    assert a.hypotheses[0].support == max(h.support for h in a.hypotheses)
    assert 0.0 <= a.heading_deg < 360.0 and a.corners.shape == (4, 2)
    # a wider lens at the same footprint is a lower camera
    wide = loc.locate(images[0], "crop", hfov_deg=120.0)
    assert wide.pose.altitude < a.pose.altitude
    assert (wide.pose.x, wide.pose.y) == pytest.approx((a.pose.x, a.pose.y))


def test_frames_of_another_size_and_aspect_are_fitted_to_the_camera(
    trained: dict[str, Any],
) -> None:
    loc = Locator(trained["runs"]["posenet2"])
    images, _ = _crops(trained["region"], trained["maker"], 1)
    big = cv2.resize(images[0], (96, 96), interpolation=cv2.INTER_LINEAR)
    wide = np.concatenate([big[:, :20], big, big[:, -20:]], axis=1)  # 136 x 96, extra margins
    a, b = loc.locate(images[0]), loc.locate(wide)
    assert b.input_shape == (96, 136)
    assert np.hypot(a.pose.x - b.pose.x, a.pose.y - b.pose.y) < 60.0  # the same place


def _png_header_only(width: int, height: int) -> bytes:
    """A PNG whose header claims width x height (a decompression bomb's shape)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))


def zero_png(width: int, height: int) -> bytes:
    """An all-black RGB PNG, compressed row by row: 8,000 x 8,000 is 186,696 bytes that decode
    to 192 MB (the image bomb of issue 23)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    z = zlib.compressobj(9)
    row = b"\0" * (1 + 3 * width)  # filter byte, then the pixels
    idat = b"".join(z.compress(row) for _ in range(height)) + z.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def _peak_rss(pid: int) -> int:
    """The process's peak resident memory so far (VmHWM), in bytes."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmHWM")


@pytest.mark.slow
def test_image_bombs_one_and_six_at_once_stay_within_a_memory_bound(
    trained: dict[str, Any], tmp_path: Path
) -> None:
    """The bomb is a valid (black) frame within the 64-megapixel limit, so it is answered; but
    it is fitted to the camera in 8 bits (no float copy), and frames are decoded one at a time
    on one thread (256 MB for a 64-megapixel frame): one upload, then six at once, raise the
    server's peak memory by under 400 MB (measured 250 and 310 MB; it was about 1.8 GB for
    each, and six at once failed with 500s)."""
    import socket
    import subprocess
    import sys
    import threading
    import time

    import httpx

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ckpt = str(trained["runs"]["posenet2"])
    proc = subprocess.Popen(
        [sys.executable, "-m", "orchestration.locate_cli", "serve", "--checkpoint", ckpt,
         "--port", str(port), "--device", "cpu"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    base = f"http://127.0.0.1:{port}"
    bomb = zero_png(8000, 8000)
    assert len(bomb) < 200_000
    try:
        deadline = time.monotonic() + 120
        while True:
            assert proc.poll() is None and time.monotonic() < deadline, "the server did not start"
            try:
                if httpx.get(f"{base}/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.3)
        images, _ = _crops(trained["region"], trained["maker"], 1)
        assert httpx.post(f"{base}/localize", content=png(images[0]), timeout=60).status_code == 200
        before = _peak_rss(proc.pid)
        r = httpx.post(f"{base}/localize?name=bomb.png", content=bomb, timeout=120)
        assert r.status_code == 200, r.text
        assert r.json()["input_shape"] == [8000, 8000]
        one = _peak_rss(proc.pid) - before
        codes: list[int] = []

        def post() -> None:
            codes.append(httpx.post(f"{base}/localize", content=bomb, timeout=180).status_code)

        threads = [threading.Thread(target=post) for _ in range(6)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(200)
        six = _peak_rss(proc.pid) - before
        assert codes == [200] * 6, codes
        assert one < 400 * 2**20 and six < 400 * 2**20, (one >> 20, six >> 20)
        assert httpx.get(f"{base}/health", timeout=5).status_code == 200
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=30)
    assert "Traceback" not in out, out


def bad_frames() -> list[tuple[str, bytes, type[Exception], str]]:
    rgb = np.full((40, 40, 3), 120, np.uint8)
    good = png(rgb)
    return [
        ("text", b"this is not an image", NotAnImageError, "not an image"),
        ("empty", b"", NotAnImageError, "empty"),
        ("truncated", good[: len(good) // 2], ImageError, "truncated or corrupt"),
        ("grey", png(rgb[..., 0]), ImageError, "1 channel"),
        ("rgba", png(np.dstack([rgb, rgb[..., :1]])), ImageError, "4 channels"),
        ("huge", _png_header_only(100_000, 100_000), ImageTooLargeError, "above the limit"),
        ("big", _png_header_only(9_000, 9_000), ImageTooLargeError, "9000 x 9000 pixels"),
    ]


@pytest.mark.parametrize(("name", "data", "error", "says"), bad_frames())
def test_bad_frames_get_clear_errors(name: str, data: bytes, error: type, says: str) -> None:
    with pytest.raises(error, match=says) as e:
        decode_frame(data, name, CAM)
    assert str(e.value).startswith(name)


def test_the_command_prints_the_pose_and_writes_geojson(
    trained: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    images, _ = _crops(trained["region"], trained["maker"], 2)
    paths = []
    for i, im in enumerate(images):
        paths.append(tmp_path / f"frame{i}.png")
        paths[-1].write_bytes(png(im))
    out = tmp_path / "where.geojson"
    ckpt = str(trained["runs"]["hinted_residual"])
    assert (
        main([*map(str, paths), "--checkpoint", ckpt, "--hints", "4", "--geojson", str(out)]) == 0
    )
    text = capsys.readouterr().out
    assert "frame0.png: x " in text and "lat " in text and "heading " in text
    assert "hypothesis 1:" in text or "support" not in text
    doc = json.loads(out.read_text())
    assert doc["type"] == "FeatureCollection" and len(doc["features"]) == 2
    ring = doc["features"][0]["geometry"]["coordinates"][0]
    assert len(ring) == 5 and ring[0] == ring[-1]
    lon, lat = ring[0]
    assert 10.2 < lon < 10.4 and 45.0 < lat < 45.2  # EPSG:32632 at (600 km, 5000 km): Lombardy
    assert "crs" not in doc  # RFC 7946: longitude and latitude

    # a bad frame among good ones: the good are answered, the bad named, the status says so
    bad = tmp_path / "notes.txt"
    bad.write_text("hello")
    assert main([str(paths[0]), str(bad), "--checkpoint", ckpt, "--json"]) == 1
    captured = capsys.readouterr()
    assert json.loads(captured.out.splitlines()[0])["image"] == str(paths[0])
    assert f"hinted-locate: {bad}: not an image" in captured.err
    assert main([str(paths[0]), "--checkpoint", str(tmp_path / "none.pt")]) == 1
    assert "no such checkpoint" in capsys.readouterr().err


def test_post_localize_answers_and_refuses_bad_uploads(
    trained: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    import trainer.infer.locate

    loc = Locator(trained["runs"]["posenet2"])
    client = TestClient(create_app(loc, loc.crs))
    images, _ = _crops(trained["region"], trained["maker"], 1)
    r = client.post("/localize?name=mine.png", content=png(images[0]))
    assert r.status_code == 200, r.text
    a = r.json()
    assert a["image"] == "mine.png" and {"x", "y", "altitude", "heading_deg", "lat", "lon"} <= set(
        a["pose"]
    )
    assert a["footprint"]["type"] == "Feature"
    codes = {
        "text": 415,
        "empty": 415,
        "truncated": 400,
        "grey": 400,
        "rgba": 400,
        "huge": 413,
        "big": 413,
    }
    for name, data, _, says in bad_frames():
        r = client.post(f"/localize?name={name}", content=data)
        assert r.status_code == codes[name], (name, r.text)
        assert says in r.json()["detail"]
    assert client.post("/localize?hfov_deg=500", content=png(images[0])).status_code == 422
    assert client.get("/health").json()["model"] == "posenet2"
    # still answering after all that
    assert client.post("/localize", content=png(images[0])).status_code == 200
    monkeypatch.setattr(trainer.infer.locate, "MAX_IMAGE_BYTES", 1000)
    small = TestClient(create_app(loc, loc.crs))
    r = small.post("/localize", content=b"\0" * 5000)
    assert r.status_code == 413 and "limit" in r.json()["detail"]


def test_a_large_jpeg_is_decoded_at_reduced_size_and_fits_as_the_png_does(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """PIL's draft mode: a 2,048 px JPEG for a 32 px camera is decoded at 1/8 in the decoder
    (256 px), and the fitted frame matches the same picture given as a PNG."""
    from PIL import JpegImagePlugin

    rows, cols = np.mgrid[0:2048, 0:1536]
    img = np.stack([cols % 256, rows % 256, (rows + cols) // 16 % 256], -1).astype(np.uint8)
    img = cv2.GaussianBlur(img, (0, 0), 3)
    ok, jpeg = cv2.imencode(
        ".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95]
    )
    assert ok
    sizes: list[tuple[int, int]] = []
    real = JpegImagePlugin.JpegImageFile.draft

    def spy(self: Any, mode: Any, size: Any) -> Any:
        out = real(self, mode, size)
        sizes.append(self.size)
        return out

    monkeypatch.setattr(JpegImagePlugin.JpegImageFile, "draft", spy)
    cam = Camera(width=32, height=32)
    from_jpeg, shape = decode_frame(jpeg.tobytes(), "big.jpg", cam)
    assert shape == (2048, 1536) and sizes == [(192, 256)]  # 1/8 of each side, before decoding
    from_png, _ = decode_frame(png(img), "big.png", cam)
    assert from_jpeg.shape == from_png.shape == (32, 32, 3)
    assert np.abs(from_jpeg.astype(int) - from_png.astype(int)).mean() < 4.0


def test_a_fix_draws_the_hints_weighs_the_hypotheses_and_is_refused_outside_the_region(
    trained: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from trainer.errors import FixError
    from trainer.infer.locate import Fix

    loc = Locator(trained["runs"]["hinted_residual"], hints=12)
    images, truth = _crops(trained["region"], trained["maker"], 1)
    (x0, x1), (y0, y1) = loc.span()
    assert x0 < truth[0, 0] < x1 and y0 < truth[0, 1] < y1  # the region's span holds its poses
    fix = Fix(float(truth[0, 0]) + 20.0, float(truth[0, 1]) - 10.0, 50.0)
    a = loc.locate(images[0], "crop", fix=fix)
    assert a.fix == fix and a.pose == a.hypotheses[0].pose
    weights = [h.weight for h in a.hypotheses]
    assert all(w is not None for w in weights) and sum(weights) == pytest.approx(1.0)  # type: ignore[arg-type]
    assert weights[0] == max(weights)  # type: ignore[type-var]  # the prior rule's pick first
    for h in a.hypotheses:
        assert h.distance_m == pytest.approx(math.hypot(h.pose.x - fix.x, h.pose.y - fix.y))
    # the first hints were drawn around the fix: a far-off fix moves where they start
    with pytest.raises(FixError, match="outside the region this model learned"):
        loc.locate(images[0], "crop", fix=Fix(x1 + 10 * (x1 - x0), y0, 50.0))
    with pytest.raises(FixError, match="uncertainty"):
        Fix(fix.x, fix.y, 0.0)
    # the command: a fix in metres or in degrees, with its uncertainty, or a one-line refusal
    frame = tmp_path / "frame.png"
    frame.write_bytes(png(images[0]))
    ckpt = str(trained["runs"]["hinted_residual"])
    args = [str(frame), "--checkpoint", ckpt, "--hints", "6", "--json"]
    assert main([*args, "--fix", str(fix.x), str(fix.y), "--fix-sigma", "50"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["fix"]["sigma_m"] == 50.0 and "lat" in got["fix"]
    assert all("distance_m" in h and "weight" in h for h in got["hypotheses"])
    lon, lat = got["fix"]["lon"], got["fix"]["lat"]
    assert main([*args, "--fix-lonlat", str(lon), str(lat), "--fix-sigma", "50"]) == 0
    again = json.loads(capsys.readouterr().out)["fix"]
    assert again["x"] == pytest.approx(fix.x, abs=0.01) and again["y"] == pytest.approx(
        fix.y, abs=0.01
    )
    with pytest.raises(SystemExit):
        main([*args, "--fix", "1", "2"])  # no --fix-sigma: argparse's usage error
    assert "needs --fix-sigma" in capsys.readouterr().err
    assert main([*args, "--fix", str(x1 + 1e6), str(y0), "--fix-sigma", "50"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "outside the region" in err[0]
    # POST /localize: the same, by query parameters; a half-given or far fix is a 422
    client = TestClient(create_app(loc, loc.crs))
    ok = client.post(
        f"/localize?fix_x={fix.x}&fix_y={fix.y}&fix_sigma_m=50", content=png(images[0])
    )
    assert ok.status_code == 200, ok.text
    assert ok.json()["fix"]["distance_m"] >= 0 and "weight" in ok.json()["hypotheses"][0]
    assert (
        client.post(
            f"/localize?fix_lon={lon}&fix_lat={lat}&fix_sigma_m=50", content=png(images[0])
        ).status_code
        == 200
    )
    for bad, says in (
        (f"fix_x={fix.x}&fix_sigma_m=50", "both fix_x and fix_y"),
        (f"fix_x={fix.x}&fix_y={fix.y}", "needs fix_sigma_m"),
        (f"fix_x={x1 + 1e6}&fix_y={y0}&fix_sigma_m=50", "outside the region"),
        ("fix_sigma_m=50", "without a fix"),
    ):
        r = client.post(f"/localize?{bad}", content=png(images[0]))
        assert r.status_code == 422 and says in r.json()["detail"], (bad, r.text)
    assert client.post("/localize?fix_x=1&fix_y=2&fix_sigma_m=-1", content=b"x").status_code == 422
