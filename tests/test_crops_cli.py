import json
from pathlib import Path

import cv2
import pytest

from generator.crops import main


def test_crops_command_writes_pngs_and_poses(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "crops"
    args = [
        "--out",
        str(out),
        "--count",
        "2",
        "--synthetic-size",
        "512",
        "--altitude",
        "300",
        "400",
    ]
    assert main([*args, "--cache", str(tmp_path / "cache"), "--size", "64", "48"]) == 0
    meta = json.loads((out / "poses.json").read_text())
    assert len(meta["poses"]) == 2 and len(meta["scenes"]) == 8
    first = meta["scenes"][0]["id"]
    img = cv2.imread(str(out / f"{first}_000.png"))
    assert img.shape == (48, 64, 3) and img.std() > 3
    assert cv2.imread(str(out / "sheet.png")).shape == (8 * 48, 2 * 64, 3)
    assert str(out.resolve()) in capsys.readouterr().out


def test_crops_command_explains_an_impossible_altitude(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["--out", str(tmp_path / "c"), "--synthetic-size", "256", "--altitude", "5000", "6000"]
    assert main([*args, "--cache", str(tmp_path / "cache")]) == 1
    assert "use altitudes below" in capsys.readouterr().err


def test_crops_and_the_generator_open_the_same_region_at_one_size(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """One --synthetic-size is one region: hinted-generator finds every scene hinted-crops built
    in the cache (the same cache keys), and builds nothing new."""
    from generator.cli import main as generator_main

    cache = tmp_path / "cache"
    args = ["--synthetic-size", "512", "--cache-dir", str(cache)]
    assert (
        main(["--out", str(tmp_path / "c"), "--count", "1", "--altitude", "300", "400", *args]) == 0
    )
    built = sorted(p.name for p in (cache / "scenes").iterdir())
    assert len(built) == 8
    assert generator_main(["scenes", *args]) == 0
    assert sorted(p.name for p in (cache / "scenes").iterdir()) == built
    assert "region synthetic: 512 x 512 px" in capsys.readouterr().out
