"""The browser viewer: its endpoints, then the page itself in headless Chromium.

The browser test drives Debian's chromium through its chromedriver (Selenium), against a
preview and a ``hinted-locate serve`` app on 127.0.0.1: it drags the footprint and sees
the crop change, loads a tiny run and finds its predicted footprints drawn, and gives a
frame to the localize zone and sees the answer drawn. Screenshots go to
``$HINTED_TEST_ARTIFACTS`` (default ``test-artifacts/``). Without a browser it is skipped,
saying what to install.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import uvicorn
from fastapi.testclient import TestClient

from generator.render.context import RenderContext
from generator.render.renderer import Renderer
from generator.scenes.cache import SceneCache
from generator.scenes.regions import Region, build_region
from generator.scenes.sources import SceneSource
from generator.serve import viewer
from generator.serve.preview import create_app
from protocols import Camera, Pose
from protocols.predictions import FIELDS
from tests.conftest import write_fake_tile

ROOT = Path(__file__).resolve().parents[1]
CAM = Camera(width=32, height=32)
ALT = (120.0, 200.0)
ARTIFACTS = Path(os.environ.get("HINTED_TEST_ARTIFACTS", ROOT / "test-artifacts"))


@pytest.fixture(scope="module")
def region(tmp_path_factory: pytest.TempPathFactory) -> Region:
    tmp = tmp_path_factory.mktemp("viewer")
    return build_region(
        "fake",
        [SceneSource(write_fake_tile(tmp / "fake.tif"), scene_id="fake")],
        cache=SceneCache(tmp / "c"),
    )


def write_run(folder: Path, n: int = 6) -> list[dict[str, Any]]:
    """A tiny run's predictions.csv: true poses across the tile, predictions 40 m east."""
    import csv

    folder.mkdir(parents=True, exist_ok=True)
    rows = []
    for i in range(n):
        x, y, yaw = 600300.0 + 80 * i, 4999500.0 + 40 * i, 0.3 * i
        rows.append({
            "seed": 0, "model": "posenet2 (pn, step 9)", "start": "normal", "index": i,
            "scene": "fake", "x": x, "y": y, "altitude": 150.0, "yaw": yaw,
            "pred_x": x + 40.0, "pred_y": y, "pred_altitude": 160.0,
            "pred_cos": math.cos(yaw + 0.1), "pred_sin": math.sin(yaw + 0.1),
            "lateral_m": 40.0, "heading_deg": 5.73, "altitude_m": 10.0, "iterations": 1,
        })  # fmt: skip
    with (folder / "predictions.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS)
        w.writeheader()
        w.writerows(rows)
    # sample 2's refinement: from 300 m west of its answer, in three steps
    r = rows[2]
    path = [[r["pred_x"] - 300 + 100 * k, r["pred_y"], 160.0, r["yaw"]] for k in range(4)]
    (folder / "trajectories.json").write_text(json.dumps({"models": {r["model"]: {"2": path}}}))
    return rows


def _damage(folder: Path, case: str) -> str:
    """Damages one file of a good run in ``folder`` as ``case`` says; the file's name."""
    import gzip

    preds, trajs = folder / "predictions.csv", folder / "trajectories.json"
    if case == "empty scene cells":
        lines = preds.read_text().splitlines()
        header = lines[0].split(",")
        cut = header.index("scene")
        lines[2] = ",".join(lines[2].split(",")[:cut])  # a short row: scene and after missing
        lines[3] = lines[3].replace(",fake,", ",,")  # an empty scene cell
        preds.write_text("\n".join(lines) + "\n")
        return "predictions.csv"
    if case == "extra cells":
        lines = preds.read_text().splitlines()
        preds.write_text("\n".join([lines[0], lines[1] + ",9,9,9", *lines[2:]]) + "\n")
        return "predictions.csv"
    if case == "binary":  # bytes, not text: a missing column, or not UTF-8
        preds.write_bytes(bytes(range(256)) * 40)
        return "predictions.csv"
    if case == "missing column":
        lines = preds.read_text().splitlines()
        lines[0] = lines[0].replace("pred_x", "px")
        preds.write_text("\n".join(lines) + "\n")
        return "predictions.csv"
    if case == "gz bomb":  # a small file of more text than the viewer reads (a cap lowered)
        preds.unlink()
        (folder / "predictions.csv.gz").write_bytes(gzip.compress(b"0" * (3 * 2**20)))
        return "predictions.csv.gz"
    if case.startswith("gz"):
        data = gzip.compress(preds.read_bytes())
        preds.unlink()
        gz = folder / "predictions.csv.gz"
        gz.write_bytes(
            data[:40] + b"\xff" * 64 + data[104:]
            if case == "gz corrupt"
            else data[: len(data) // 2]
        )
        return "predictions.csv.gz"
    body = {
        "trajectories a list": "[1, 2, 3]",
        "trajectories nested": "[" * 100_000 + "]" * 100_000,
        "trajectories huge integer": json.dumps(
            {"models": {"posenet2 (pn, step 9)": {"2": [[10**400, 1, 2, 3], [1, 2, 3, 4]]}}}
        ),
        "trajectories models of lists": json.dumps({"models": {"posenet2 (pn, step 9)": [1]}}),
        "trajectories not utf-8": "\udcff",
    }[case]
    if case == "trajectories not utf-8":
        trajs.write_bytes(b"\xff\xfe{")
    else:
        trajs.write_text(body)
    return "trajectories.json"


DAMAGE = [
    "empty scene cells", "extra cells", "binary", "missing column", "gz bomb", "gz corrupt",
    "gz truncated", "trajectories a list",
    "trajectories nested", "trajectories huge integer", "trajectories models of lists",
    "trajectories not utf-8",
]  # fmt: skip


@pytest.mark.parametrize("case", DAMAGE)
def test_a_damaged_run_file_gets_the_documented_error_and_the_rest_still_loads(
    region: Region,
    tmp_path: Path,
    case: str,
    caplog: pytest.LogCaptureFixture,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A damaged file answers 409 (the run's state, documented), naming the file relative
    to --runs and never a server path; it is logged once, in one line, not a traceback a
    request; ``/runs`` lists the run with the reason."""
    runs = tmp_path / "runs"
    write_run(runs / "pn")
    damaged = _damage(runs / "pn", case)
    if case == "gz bomb":
        monkeypatch.setattr(viewer, "MAX_RUN_FILE_BYTES", 2**20)
    app = create_app(region, RenderContext(CAM, ALT), runs=runs)
    client = TestClient(app, raise_server_exceptions=False)
    model = "posenet2 (pn, step 9)"
    with caplog.at_level("INFO"):
        for _ in range(3):  # asked again and again: still one log line
            preds = client.get("/runs/pn/predictions")
            path = client.get("/runs/pn/trajectory", params={"model": model, "index": 2})
            listed = client.get("/runs").json()
    for r in (preds, path):
        assert r.status_code in (200, 409), (r.status_code, r.text)
        if r.status_code == 409:  # the documented body, naming the damaged file
            assert set(r.json()) == {"detail", "error"} and r.json()["error"] == "RunDataError"
            assert f"pn/{damaged}" in r.json()["detail"], r.json()
            assert str(tmp_path) not in r.text and str(tmp_path.resolve()) not in r.text
    if case in ("binary", "missing column", "gz bomb"):  # nothing to draw
        assert preds.status_code == 409 and path.status_code == 200
    elif damaged == "predictions.csv":  # the damaged rows are skipped, the others drawn
        assert preds.status_code == 200 and 3 <= len(preds.json()["rows"]) <= 6
        assert preds.json()["scenes"] == ["fake"] and path.status_code == 200
    elif damaged == "predictions.csv.gz":
        assert preds.status_code == 409 and path.status_code == 200
    else:  # the predictions load; the path is an error or, for a bad step, empty
        assert preds.status_code == 200 and len(preds.json()["rows"]) == 6
        assert path.status_code == 409 or path.json()["path"] == (
            [[1.0, 2.0, 3.0, 4.0]] if case == "trajectories huge integer" else []
        )
    bad = preds.status_code == 409 or path.status_code == 409
    (run,) = listed
    assert run["name"] == "pn" and run["predictions"] == (preds.status_code == 200)
    assert (run["damaged"] is not None) == bad and str(tmp_path) not in str(run)
    if bad:
        assert damaged in run["damaged"]
    lines = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(lines) == (1 if bad else 0), [r.getMessage() for r in lines]
    assert not any(r.exc_info for r in caplog.records)  # no traceback
    assert all(str(tmp_path) not in r.getMessage() for r in lines)
    assert client.get("/viewer/config").json()["runs"] == listed
    doc = app.openapi()["paths"]
    assert "409" in doc["/runs/{name}/predictions"]["get"]["responses"]


def test_the_viewer_endpoints(region: Region, tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    write_run(runs / "exp" / "pn")
    (runs / "broken").mkdir(parents=True)
    (runs / "broken" / "predictions.csv").write_text("seed,model\n0,x\n")
    (runs / "empty").mkdir()
    client = TestClient(
        create_app(region, RenderContext(CAM, ALT), runs=runs, localize_url="http://x:1")
    )
    page = client.get("/viewer")
    assert page.status_code == 200 and "<svg" in page.text and "cdn" not in page.text.lower()
    assert "http://" not in page.text.replace('"http://www.w3.org/2000/svg"', "")  # no CDN
    cfg = client.get("/viewer/config").json()
    assert cfg["camera"] == CAM.model_dump() and cfg["altitude"] == list(ALT)
    assert [r["name"] for r in cfg["runs"]] == ["broken", "exp/pn"]
    assert cfg["runs"][0]["damaged"] and not cfg["runs"][0]["predictions"]
    assert cfg["runs"][1] == {
        "name": "exp/pn", "kind": "aerial", "damaged": None, "predictions": True
    }  # fmt: skip
    assert cfg["localize_url"] == "http://x:1"
    poses = client.get("/poses/random?seed=4&count=20").json()
    assert len(poses) == 20 and poses == client.get("/poses/random?seed=4&count=20").json()
    for p in poses:  # every one renders: the sampler's valid poses
        Renderer(region.scenes[0], RenderContext(CAM)).render(Pose(**p))
    assert client.get("/poses/random?count=100000").status_code == 422
    got = client.get("/runs/exp/pn/predictions?limit=4").json()
    assert got["models"] == ["posenet2 (pn, step 9)"] and len(got["rows"]) == 4
    assert got["rows"][1]["pred_yaw"] == pytest.approx(0.4)
    assert client.get("/runs/exp/pn/predictions?model=other").json()["rows"] == []
    assert got["scenes"] == ["fake"] and got["rows"][0]["seed"] == 0
    assert client.get("/runs/exp/pn/predictions?scene=other").json()["rows"] == []
    model = "posenet2 (pn, step 9)"
    path = client.get("/runs/exp/pn/trajectory", params={"model": model, "index": 2}).json()
    assert len(path["path"]) == 4 and path["path"][-1][0] == pytest.approx(got["rows"][2]["pred_x"])
    assert (
        client.get("/runs/exp/pn/trajectory", params={"model": model, "index": 3}).json()["path"]
        == []
    )
    (runs / "exp" / "pn" / "trajectories.json").write_text("[1, 2")
    assert (
        client.get("/runs/exp/pn/trajectory", params={"model": model, "index": 2}).status_code
        == 409
    )
    broken = client.get("/runs/broken/predictions")
    assert broken.status_code == 409 and "no column" in broken.json()["detail"]
    # a file is parsed once while it stays as it is, and again once it is rewritten
    reads: list[Path] = []
    real = viewer.read_rows

    def counting(path: Path, *fields: Any) -> list[dict[str, str]]:
        reads.append(path)
        return real(path, *fields)

    viewer._rows.cache_clear()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(viewer, "read_rows", counting)
        for _ in range(3):
            assert len(client.get("/runs/exp/pn/predictions").json()["rows"]) == 6
        assert len(reads) == 1
        write_run(runs / "exp" / "pn", n=9)
        assert len(client.get("/runs/exp/pn/predictions").json()["rows"]) == 9
        assert len(reads) == 2
        for _ in range(2):  # a damaged file is judged once while it stays as it is
            assert client.get("/runs/broken/predictions").status_code == 409
        assert len(reads) == 2
    for name in ("empty", "..", "../..", "exp/../../etc", "%2e%2e/%2e%2e"):
        assert client.get(f"/runs/{name}/predictions").status_code == 404, name
    assert TestClient(create_app(region, RenderContext(CAM, ALT))).get("/runs").json() == []


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def served(request: pytest.FixtureRequest) -> Iterator[Any]:
    """Serve apps on 127.0.0.1 in threads; returns each one's base URL."""
    servers: list[tuple[uvicorn.Server, threading.Thread]] = []

    def serve(app: Any) -> str:
        port = _free_port()
        server = uvicorn.Server(
            uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning")
        )
        t = threading.Thread(target=server.run, daemon=True)
        t.start()
        deadline = time.monotonic() + 30
        while not server.started:
            if time.monotonic() > deadline or not t.is_alive():
                raise RuntimeError("the test server did not start")
            time.sleep(0.05)
        servers.append((server, t))
        return f"http://127.0.0.1:{port}"

    yield serve
    for server, t in servers:
        server.should_exit = True
        t.join(10)


def chrome() -> Any:
    """A headless Chromium under Selenium (Debian's chromium and chromedriver; skips naming
    what to install where either is missing). The caller quits it."""
    chromium = (
        os.environ.get("HINTED_CHROMIUM")
        or shutil.which("chromium")
        or shutil.which("chromium-browser")
    )
    driver = shutil.which("chromedriver")
    if not chromium or not driver:
        pytest.skip(
            "no chromium and chromedriver here: apt-get install chromium chromium-driver "
            "(.ci/run does) to run the browser test"
        )
    pytest.importorskip(
        "selenium", reason="pip install selenium (the dev extra) for the browser test"
    )
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
              "--window-size=1300,900"):  # fmt: skip
        opts.add_argument(a)
    return webdriver.Chrome(service=Service(driver), options=opts)


@pytest.mark.slow
def test_the_viewer_in_a_browser(region: Region, tmp_path: Path, served: Any) -> None:
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select, WebDriverWait

    from generator.serve.batches import BatchMaker, batch_seeds
    from orchestration.locate_api import create_app as locate_app
    from protocols import decode_batch, encode_batch
    from trainer.data.stream import LocalSource
    from trainer.infer.locate import Locator
    from trainer.nets.models import ModelConfig
    from trainer.train import TrainConfig, Trainer

    # a tiny hinted model for the localize zone (its answer's quality is not the point here)
    maker = BatchMaker(region, RenderContext(CAM, ALT), split=None)

    def make(i: int) -> Any:
        buf = np.empty((8, 32, 32, 3), np.uint8)
        header, poses = maker.batch(batch_seeds(0, "v", i, 8), buf, replica="v", sequence=i)
        return decode_batch([bytes(p) for p in encode_batch(header, buf, poses)])

    cfg = TrainConfig(
        model=ModelConfig(kind="hinted_residual", backbone="small", hidden=(32,)),
        steps=5, whitening_poses=1000, eval_every=0, log_every=5, checkpoint_every=5,
    )  # fmt: skip
    Trainer(cfg, LocalSource(make), tmp_path / "hr").train()
    locator = Locator(tmp_path / "hr" / "checkpoint.pt", hints=4)
    localize = served(locate_app(locator, locator.crs))
    rows = write_run(tmp_path / "runs" / "pn")
    write_run(tmp_path / "runs" / "cut")
    _damage(tmp_path / "runs" / "cut", "gz truncated")  # listed greyed, with its reason
    preview = served(
        create_app(region, RenderContext(CAM, ALT), runs=tmp_path / "runs", localize_url=localize)
    )
    frame = tmp_path / "frame.png"
    crop = Renderer(region.scenes[0], RenderContext(CAM)).render(
        maker.sample(3).pose, max_invalid=None
    )
    cv2.imwrite(str(frame), cv2.cvtColor(crop, cv2.COLOR_RGB2BGR))

    driver = chrome()
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    wait = WebDriverWait(driver, 30)
    try:
        driver.get(f"{preview}/viewer")
        wait.until(lambda d: d.find_element(By.TAG_NAME, "body").get_attribute("data-ready") == "1")

        def loaded_crop() -> str | None:
            img = driver.find_element(By.ID, "crop")
            ok = driver.execute_script(
                "return arguments[0].complete && arguments[0].naturalWidth > 0", img
            )
            return img.get_attribute("src") if ok else None

        wait.until(lambda d: loaded_crop())
        cut = driver.find_element(By.CSS_SELECTOR, '#run option[value="cut"]')
        assert cut.get_attribute("disabled") and "damaged" in (cut.get_attribute("class") or "")
        assert "cut/predictions.csv.gz" in cut.text and str(tmp_path) not in cut.text
        assert cut.value_of_css_property("color") != driver.find_element(
            By.CSS_SELECTOR, '#run option[value="pn"]'
        ).value_of_css_property("color")
        before = loaded_crop()
        pose_before = driver.find_element(By.ID, "pose").text
        footprint = driver.find_element(By.ID, "footprint")
        ActionChains(driver).click_and_hold(footprint).move_by_offset(25, 15).pause(
            0.2
        ).release().perform()
        wait.until(lambda d: loaded_crop() not in (None, before))
        assert driver.find_element(By.ID, "pose").text != pose_before
        driver.save_screenshot(str(ARTIFACTS / "viewer-dragged.png"))

        driver.find_element(By.ID, "batch").click()
        wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "#batch-layer polygon")) == 32)

        Select(driver.find_element(By.ID, "run")).select_by_value("pn")
        wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "polygon.pred")) == len(rows))
        assert len(driver.find_elements(By.CSS_SELECTOR, "polygon.truth")) == len(rows)
        driver.find_elements(By.CSS_SELECTOR, "#samples div")[2].click()
        wait.until(lambda d: "sample 2" in d.find_element(By.ID, "sample-info").text)
        wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, "circle.step")) == 4)
        assert "refined in 3 steps" in driver.find_element(By.ID, "sample-info").text
        driver.save_screenshot(str(ARTIFACTS / "viewer-results.png"))

        driver.find_element(By.ID, "localize-file").send_keys(str(frame))
        wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "polygon.answer"))
        text = driver.find_element(By.ID, "answer").text
        assert text.startswith("frame.png: x ") and "heading" in text, text
        driver.save_screenshot(str(ARTIFACTS / "viewer-localized.png"))
    finally:
        driver.quit()
