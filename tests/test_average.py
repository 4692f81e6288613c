"""hinted-experiment average: the paper's terrestrial averages from its per-scene rows, and
measured rows averaged only where every scene has them."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from orchestration.experiment.cli import main

ROOT = Path(__file__).resolve().parents[1]
CAMBRIDGE = ("kingscollege", "oldhospital", "shopfacade", "stmaryschurch", "greatcourt")
SEVEN = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
# the paper's average rows: (position m, orientation deg) for PoseNet2 with its learned loss
# (published), PoseNet2 as the paper trained it, Hinted Embedding, Hinted Residual
PAPER = {
    "cambridge": [(2.54, 3.01), (2.76, 4.30), (2.50, 4.70), (2.62, 3.78)],
    "seven": [(0.24, 7.87), (0.230, 9.13), (0.247, 9.95), (0.215, 8.51)],
}
LABELS = ("PoseNet2, learned loss (published)", "PoseNet2 (the paper's)",
          "Hinted Embedding (the paper's)", "Hinted Residual (the paper's)")  # fmt: skip


def _config_folders(tmp_path: Path, scenes: tuple[str, ...]) -> list[Path]:
    out = []
    for s in scenes:
        folder = tmp_path / s
        folder.mkdir()
        shutil.copy(ROOT / "experiments" / f"terrestrial-{s}.yaml", folder / "config.yaml")
        out.append(folder)
    return out


def _row(text: str, label: str) -> tuple[float, float]:
    (line,) = [x for x in text.splitlines() if x.startswith(f"| {label} |") and "scenes" not in x]
    cells = [c.strip() for c in line.strip("|").split("|")]
    return float(cells[1]), float(cells[2])


@pytest.mark.parametrize("group", ["cambridge", "seven"])
def test_the_papers_average_rows_come_back_from_its_scene_rows(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], group: str
) -> None:
    scenes = CAMBRIDGE if group == "cambridge" else SEVEN
    folders = _config_folders(tmp_path, scenes)
    assert main(["average", *map(str, folders), "--out", str(tmp_path / "avg")]) == 0
    text = capsys.readouterr().out
    assert (tmp_path / "avg" / "table.md").read_text() == text.removesuffix("\n")
    assert f"The mean over {len(scenes)} scenes" in text
    head = [x for x in text.splitlines() if x.startswith("| ") and " scenes " not in x]
    for label, (pos, ori) in zip(LABELS, PAPER[group], strict=True):
        got = _row("\n".join(head), label)
        # to the paper's rounding: within one unit of its last digit (it averaged unrounded
        # per-scene numbers; its Hinted Embedding 4.70 and Residual 0.215 are such cases)
        unit_pos = 10.0 ** -len(f"{pos}".split(".")[1])
        assert got[0] == pytest.approx(pos, abs=unit_pos + 1e-9), (label, got)
        assert got[1] == pytest.approx(ori, abs=0.01 + 1e-9), (label, got)
    assert "published, not measured here" in text


def _measured(folder: Path, rows: dict[str, float], name: str) -> None:
    """A results folder as hinted-experiment writes one: config, runs.json, predictions."""
    from protocols.predictions import FIELDS_6DOF, NAME_6DOF

    folder.mkdir(parents=True)
    cfg = (ROOT / "experiments" / "terrestrial-chess.yaml").read_text()
    (folder / "config.yaml").write_text(re.sub(r"^name: .*$", f"name: {name}", cfg, flags=re.M))
    runs = {"models": list(rows), "seeds": {"0": {m: {"steps": 10, "train_wall_s": 1.0}
                                                    for m in rows}}}  # fmt: skip
    (folder / "runs.json").write_text(json.dumps(runs))
    lines = [",".join(FIELDS_6DOF)]
    for model, err in rows.items():
        for i in range(5):  # the median of err - 2 .. err + 2 is err
            vals = {k: "0" for k in FIELDS_6DOF}
            vals |= {"seed": "0", "model": model, "start": "uninformed", "index": str(i),
                     "scene": name, "qw": "1", "pred_qw": "1", "iterations": "1",
                     "position_m": str(err + i - 2), "orientation_deg": str(2 * err + i - 2)}  # fmt: skip
            lines.append(",".join(vals[k] for k in FIELDS_6DOF))
    (folder / NAME_6DOF).write_text("\n".join(lines) + "\n")


def test_measured_rows_are_averaged_and_a_row_missing_from_a_scene_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    _measured(a, {"PoseNet2": 4.0, "Hinted Residual": 3.0}, "scene-a")
    _measured(b, {"PoseNet2": 6.0, "Hinted Residual": 5.0}, "scene-b")
    assert main(["average", str(a), str(b)]) == 0
    text = capsys.readouterr().out
    assert _row(text, "PoseNet2") == (5.0, 10.0)
    assert _row(text, "Hinted Residual") == (4.0, 8.0)
    assert "| scene-a | 5 | PoseNet2 | 4.000 | 8.00 |" in text  # each scene's count
    # the paper's rows of the same scene config are averaged beside them
    assert _row(text, "Hinted Residual (the paper's)") == (0.115, 5.04)
    _measured(c, {"PoseNet2": 6.0}, "scene-c")
    assert main(["average", str(a), str(c)]) == 1
    err = capsys.readouterr().err
    assert f"{c}: has no row 'Hinted Residual', which {a} has" in err
    assert main(["average", str(a)]) == 1
    assert "at least two results folders" in capsys.readouterr().err
    assert main(["average", str(a), str(tmp_path / "nothing")]) == 1
    assert "no config.yaml" in capsys.readouterr().err


def test_a_split_that_holds_another_count_than_the_papers_is_named(
    caplog: pytest.LogCaptureFixture,
) -> None:
    from orchestration.experiment.config import load_config
    from orchestration.experiment.run import check_count
    from protocols import Split

    counts = {}
    for s in (*CAMBRIDGE, *SEVEN):
        d = load_config(ROOT / "experiments" / f"terrestrial-{s}.yaml").dataset
        assert d is not None and d.counts is not None
        counts[s] = (d.counts[Split.train], d.counts[Split.test])
    assert counts["kingscollege"] == (1220, 343) and counts["redkitchen"] == (7000, 5000)
    assert sum(te for _, te in counts.values()) == 343 + 182 + 103 + 530 + 760 + 17_000
    d = load_config(ROOT / "experiments" / "terrestrial-chess.yaml").dataset
    assert d is not None
    assert check_count(d, Split.test, 2000) and not caplog.records
    assert not check_count(d, Split.train, 3000)
    (msg,) = [r.getMessage() for r in caplog.records]
    assert "its train split holds 3000 images where 4000 are expected" in msg
    assert "partial download" in msg
