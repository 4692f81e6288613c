"""hinted-experiment modes: averaging, mode seeking and knowing nothing told apart."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from orchestration.experiment.modefit import fit

ROOT = Path(__file__).resolve().parents[1]
CENTRES = np.array([[0.0, 0.0], [5120.0, 0.0], [5120.0, 5120.0]])


def _offsets(n: int = 200, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1500, 1500, (n, 2))


def test_averaging_mode_seeking_and_nothing_each_read_as_such() -> None:
    off = _offsets(2000)
    rng = np.random.default_rng(1)
    noise = rng.normal(0, 50, off.shape)
    averaging = fit(CENTRES.mean(axis=0) + off + noise, off, CENTRES)
    assert averaging["slope"] == pytest.approx(1.0, abs=0.02)
    assert averaging["intercept_to_centroid_m"] < 30 and averaging["at_centroid"] == 1.0
    seeking = fit(CENTRES[rng.integers(0, 3, len(off))] + off + noise, off, CENTRES)
    # the copies an answer picks scatter the pooled fit: its slope is near 1, not exactly
    assert seeking["slope"] == pytest.approx(1.0, abs=0.15) and seeking["on_copy"] == 1.0
    nothing = fit(np.full_like(off, 7000.0) + noise, off, CENTRES)
    assert abs(nothing["slope"]) < 0.05 and nothing["on_copy"] + nothing["at_centroid"] < 0.5
    assert averaging["radius_m"] == pytest.approx(1280.0)  # a quarter of the spacing


def test_which_copy_an_answer_is_on_the_truths_or_another_of_its_column() -> None:
    # copies 1 and 2 share an easting (a column); an answer that reads the column but not
    # the copy is on the truth's copy or the other of its column, never on copy 0
    off = _offsets(3000)
    rng = np.random.default_rng(2)
    truth = rng.integers(1, 3, len(off))
    picked = rng.integers(1, 3, len(off))
    f = fit(CENTRES[picked] + off, off, CENTRES, truth)
    assert f["on_truth"] == pytest.approx(0.5, abs=0.03)
    assert f["on_truth"] + f["on_column"] == pytest.approx(1.0)
    wrong = fit(CENTRES[np.zeros(len(off), int)] + off, off, CENTRES, truth)
    assert wrong["on_truth"] == wrong["on_column"] == 0.0 and wrong["on_copy"] == 1.0
    assert "on_truth" not in fit(CENTRES[picked] + off, off, CENTRES)  # no truth, not said


def test_the_command_reads_a_committed_many_valued_folder(tmp_path: Path) -> None:
    from orchestration.experiment.cli import main

    src = ROOT / "results" / "lookalikes-low"
    out = tmp_path / "run"
    out.mkdir()
    for name in ("config.yaml", "runs.json", "overview.npz", "predictions.csv.gz"):
        shutil.copy(src / name, out / name)
    assert main(["modes", str(out)]) == 0
    text = (out / "modes.md").read_text()
    assert text.index("uninformed first hint (a unit normal") < text.index("noisy position fix")
    assert "| PoseNet2 | 1 | 148 |" in text and "a position fix 2,560 m off" in text
    (tmp_path / "flat").mkdir()
    shutil.copy(src / "config.yaml", tmp_path / "flat" / "config.yaml")
    assert main(["modes", str(tmp_path / "flat")]) == 1  # no overview: said, not a traceback
