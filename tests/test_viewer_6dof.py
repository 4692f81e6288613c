"""The viewer's page for 6-DoF runs: a run made here (a generated Cambridge-layout scene,
PoseNet2 and a Hinted Residual trained a few steps, ``hinted-eval --out``), its image index
and thumbnails, the endpoints the page reads, and the page itself in headless Chromium.

The browser test's screenshots go to ``$HINTED_TEST_ARTIFACTS`` (default ``test-artifacts/``)
as the aerial viewer's do.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from generator.render.context import RenderContext
from generator.scenes.regions import Region
from generator.serve.preview import create_app
from protocols.posed_images import NAME, read_index, thumb_path
from tests.test_posed import SMALL, plane_scene
from tests.test_viewer import ALT, ARTIFACTS, CAM, chrome, region, served  # noqa: F401

N_TEST = 12


def write_6dof_run(folder: Path, n: int = 4) -> None:
    """A tiny hand-written 6-DoF run: predictions_6dof.csv (a metre east of the truth), its
    image index and one thumbnail, for endpoint tests that need no training."""
    import csv

    import cv2

    from protocols.predictions import FIELDS_6DOF, NAME_6DOF

    folder.mkdir(parents=True, exist_ok=True)
    with (folder / NAME_6DOF).open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS_6DOF)
        w.writeheader()
        for i in range(n):
            pose = [float(i), 2.0, 1.0, 1.0, 0.0, 0.0, 0.0]
            w.writerow({"seed": 0, "model": "posenet2 (pn, step 9)", "start": "normal",
                        "index": i, "scene": "Plane",
                        **dict(zip(FIELDS_6DOF[5:12], pose, strict=True)),
                        **dict(zip(FIELDS_6DOF[12:19], [pose[0] + 1, *pose[1:]], strict=True)),
                        "position_m": 1.0, "orientation_deg": 0.0, "iterations": 1})  # fmt: skip
    doc = {
        "dataset": "cambridge:Plane", "rotation": "world_to_camera",
        "test": [{"path": f"test/{i}.png", "thumb": i == 0, "nearest": 0, "nearest_m": 0.5,
                  "nearest_deg": 3.0} for i in range(n)],
        "train": {"0": {"path": "train/0.png", "pose": [0, 2, 1, 1, 0, 0, 0], "thumb": True}},
        "positions": [[0, 2, 1], [1, 2, 1]],
    }  # fmt: skip
    (folder / NAME).write_text(json.dumps(doc))
    for split in ("test", "train"):
        thumb_path(folder, split, 0).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(thumb_path(folder, split, 0)), np.full((8, 8, 3), 90, np.uint8))


@pytest.fixture(scope="module")
def six_dof_runs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``runs/plane``: hinted-eval's folder for PoseNet2 and a Hinted Residual on the plane."""
    from orchestration.train_cli import eval_main, train_main

    tmp = tmp_path_factory.mktemp("six")
    data = f"cambridge:{plane_scene(tmp / 'Plane', n_train=48, n_test=N_TEST)}"
    flags = [*SMALL, "--dataset-workers", "0"]
    assert train_main(["--dataset", data, "--out", str(tmp / "pn"), "--steps", "20", *flags]) == 0
    hinted = ["--kind", "hinted_residual", "--hint-sigma", "0.3", "0.3", "0.3", "0.3", "0.3"]
    argv = ["--dataset", data, "--out", str(tmp / "hr"), "--steps", "20", *flags, *hinted]
    assert train_main(argv) == 0
    out = tmp / "runs" / "plane"
    argv = [str(tmp / "pn" / "checkpoint.pt"), str(tmp / "hr" / "checkpoint.pt"), "--dataset",
            data, "--image-size", "32", "--dataset-workers", "0", "--max-iter", "5",
            "--out", str(out)]  # fmt: skip
    assert eval_main(argv) == 0
    return tmp / "runs"


def test_a_6dof_evaluation_writes_an_index_of_its_images_and_their_nearest_training_ones(
    six_dof_runs: Path,
) -> None:
    from trainer.data.image_index import nearest_training
    from trainer.data.posed import quaternion_angle_deg

    folder = six_dof_runs / "plane"
    doc = read_index(folder)
    assert doc is not None and doc["dataset"] == "cambridge:Plane"
    assert doc["rotation"] == "world_to_camera"  # Cambridge's, VisualSFM's NVM convention
    assert len(doc["test"]) == N_TEST and len(doc["positions"]) == 48
    lines = (folder.parents[1] / "Plane" / "dataset_test.txt").read_text().splitlines()[3:]
    for i, t in enumerate(doc["test"]):  # all 12 are evaluated, in the file's order
        assert t["path"] == lines[i].split()[0] and t["thumb"]
        assert thumb_path(folder, "test", i).is_file()
        near = doc["train"][str(t["nearest"])]
        assert near["thumb"] and thumb_path(folder, "train", t["nearest"]).is_file()
    # the nearest by the rule: nearest in position among those facing within 45 degrees
    test = np.array([[float(v) for v in line.split()[1:]] for line in lines])
    train_lines = (folder.parents[1] / "Plane" / "dataset_train.txt").read_text().splitlines()[3:]
    train = np.array([[float(v) for v in line.split()[1:]] for line in train_lines])
    idx, dist, angle = nearest_training(test, train)
    for i in range(N_TEST):
        facing = quaternion_angle_deg(train[:, 3:], test[i, 3:]) <= 45
        d = np.linalg.norm(train[:, :3] - test[i, :3], axis=1)
        want = int(np.argmin(np.where(facing, d, np.inf))) if facing.any() else int(np.argmin(d))
        assert idx[i] == want == doc["test"][i]["nearest"]
        assert dist[i] == pytest.approx(d[want])
        assert angle[i] == pytest.approx(quaternion_angle_deg(train[want, 3:], test[i, 3:]))
        assert doc["test"][i]["nearest_deg"] == pytest.approx(angle[i], abs=1e-3)
    from PIL import Image

    with Image.open(thumb_path(folder, "test", 0)) as im:
        assert im.format == "JPEG" and max(im.size) <= 240
    paths = json.loads((folder / "trajectories.json").read_text())["models"]
    hinted = next(m for m in paths if m.startswith("hinted_residual"))
    assert all(len(step) == 7 for step in paths[hinted]["0"])  # 6-DoF steps
    assert not list(folder.rglob("*.tmp"))


def test_the_6dof_endpoints(region: Region, six_dof_runs: Path) -> None:  # noqa: F811
    client = TestClient(create_app(region, RenderContext(CAM, ALT), runs=six_dof_runs))
    page = client.get("/viewer/6dof")
    assert page.status_code == 200 and "<svg" in page.text
    assert "http://" not in page.text.replace('"http://www.w3.org/2000/svg"', "")  # no CDN
    runs = client.get("/runs").json()
    assert runs == [{"name": "plane", "kind": "6dof", "damaged": None, "predictions": True}]
    got = client.get("/runs/plane/posed").json()
    assert got["rotation"] == "world_to_camera" and len(got["positions"]) == 48
    assert got["start"] == got["starts"][0] and len(got["models"]) == 3  # with the mean pose
    assert len(got["rows"]) == 3 * N_TEST
    hinted = next(m for m in got["models"] if m.startswith("hinted_residual"))
    rows = client.get("/runs/plane/posed", params={"model": hinted}).json()["rows"]
    assert [r["index"] for r in rows] == list(range(N_TEST))
    r = rows[3]
    assert r["image"]["thumb"] and r["nearest"]["thumb"] and len(r["nearest"]["pose"]) == 7
    for k in ("x", "pred_qw", "position_m", "orientation_deg", "iterations"):
        assert isinstance(r[k], int | float), k
    thumb = client.get("/runs/plane/thumbs/test/3.jpg")
    assert thumb.status_code == 200 and thumb.headers["content-type"] == "image/jpeg"
    key = r["nearest"]["key"]
    assert client.get(f"/runs/plane/thumbs/train/{key}.jpg").content[:2] == b"\xff\xd8"
    for bad in ("test/999.jpg", "test/-1.jpg", "other/1.jpg", "test/..%2f..%2fx.jpg"):
        assert client.get(f"/runs/plane/thumbs/{bad}").status_code in (404, 422), bad
    path = client.get("/runs/plane/trajectory", params={"model": hinted, "index": 3}).json()
    assert path["path"] and all(len(s) == 7 for s in path["path"])
    final = path["path"][-1]
    assert final[:3] == pytest.approx([r["pred_x"], r["pred_y"], r["pred_z"]], abs=1e-3)
    # the aerial endpoint points the other way, and the 6-DoF one refuses aerial runs
    aerial = client.get("/runs/plane/predictions")
    assert aerial.status_code == 404 and "/viewer/6dof?run=plane" in aerial.json()["detail"]
    assert client.get("/runs/nothing/posed").status_code == 404


def test_a_damaged_image_index_greys_the_run_and_the_predictions_still_load(
    region: Region,  # noqa: F811
    six_dof_runs: Path,
    tmp_path: Path,
) -> None:
    import shutil

    runs = tmp_path / "runs"
    shutil.copytree(six_dof_runs / "plane", runs / "plane")
    (runs / "plane" / NAME).write_text('{"rotation": "sideways", "test": [], "train": {}}')
    client = TestClient(create_app(region, RenderContext(CAM, ALT), runs=runs))
    (info,) = client.get("/runs").json()
    assert info["predictions"] and "plane/images.json: rotation is 'sideways'" in info["damaged"]
    assert str(tmp_path) not in info["damaged"]
    got = client.get("/runs/plane/posed").json()
    assert len(got["rows"]) == 3 * N_TEST and "rotation is 'sideways'" in got["images"]
    assert all("image" not in r for r in got["rows"])
    (runs / "plane" / NAME).unlink()
    got = client.get("/runs/plane/posed").json()
    assert got["images"].startswith("no image index")
    # a thumbnail folder linked out of the run folder serves nothing
    outside = tmp_path / "outside"
    shutil.copytree(runs / "plane" / "thumbs", outside)
    shutil.rmtree(runs / "plane" / "thumbs")
    (runs / "plane" / "thumbs").symlink_to(outside)
    assert client.get("/runs/plane/thumbs/test/0.jpg").status_code == 404


@pytest.mark.slow
def test_the_6dof_page_in_a_browser(
    region: Region,  # noqa: F811
    six_dof_runs: Path,
    served: Any,  # noqa: F811
) -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select, WebDriverWait

    preview = served(create_app(region, RenderContext(CAM, ALT), runs=six_dof_runs))
    driver = chrome()
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    wait = WebDriverWait(driver, 30)
    try:
        # from the aerial viewer: choosing the 6-DoF run opens its page
        driver.get(f"{preview}/viewer")
        wait.until(lambda d: d.find_element(By.TAG_NAME, "body").get_attribute("data-ready") == "1")
        Select(driver.find_element(By.ID, "run")).select_by_value("plane")
        wait.until(lambda d: "/viewer/6dof?run=plane" in d.current_url)
        wait.until(lambda d: d.find_element(By.TAG_NAME, "body").get_attribute("data-ready") == "1")
        model = Select(driver.find_element(By.ID, "model")).first_selected_option.text
        assert model.startswith("hinted_residual")
        for view in ("plan", "elevation"):  # each test camera, true and predicted
            for cls in ("truth", "pred"):
                drawn = driver.find_elements(By.CSS_SELECTOR, f"#{view} polygon.{cls}")
                assert len(drawn) == N_TEST, (view, cls)
            assert len(driver.find_elements(By.CSS_SELECTOR, f"#{view} circle.train")) == 48

        def column(k: int) -> list[float]:
            cells = driver.find_elements(By.CSS_SELECTOR, f"#rows tr td:nth-child({k})")
            return [float(c.text) for c in cells]

        errors = column(2)
        assert len(errors) == N_TEST and errors == sorted(errors)  # by position error
        header = driver.find_element(By.CSS_SELECTOR, 'th[data-key="orientation_deg"]')
        header.click()
        wait.until(lambda d: column(3) == sorted(column(3)))
        header.click()
        wait.until(lambda d: column(3) == sorted(column(3), reverse=True))
        worst = driver.find_elements(By.CSS_SELECTOR, "#rows tr")[0]
        index = worst.get_attribute("data-index")
        worst.click()

        def shown(img_id: str) -> bool:
            img = driver.find_element(By.ID, img_id)
            return bool(
                driver.execute_script(
                    "return arguments[0].complete && arguments[0].naturalWidth > 0", img
                )
            )

        wait.until(lambda d: shown("test-img") and shown("near-img"))
        assert f"test image {index}" in driver.find_element(By.ID, "test-cap").text
        assert "nearest training image" in driver.find_element(By.ID, "near-cap").text
        assert driver.find_elements(By.CSS_SELECTOR, "#plan polygon.near")
        if int(index) < 200:  # the evaluation keeps the first 200 rows' paths
            wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "#plan circle.step"))
            assert "refined in" in driver.find_element(By.ID, "sample-info").text
        Select(driver.find_element(By.ID, "elev")).select_by_value("1")
        wait.until(lambda d: "y right" in d.find_element(By.ID, "elev-caption").text)
        assert not driver.find_element(By.ID, "problem").text
        driver.save_screenshot(str(ARTIFACTS / "viewer-6dof.png"))
    finally:
        driver.quit()
