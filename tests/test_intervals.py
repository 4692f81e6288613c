"""``hinted-experiment intervals``: 95 % bootstrap intervals of the tables' medians."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from orchestration.experiment.intervals import _draws, interval, seed_draws

ROOT = Path(__file__).resolve().parents[1]


def test_a_medians_interval_covers_it_as_wide_as_theory_says() -> None:
    """The median of n normal samples has a standard error of sqrt(pi / 2) sigma / sqrt(n):
    the percentile bootstrap's 95 % interval is about 1.96 of it each side."""
    rng = np.random.default_rng(3)
    widths = []
    for n in (400, 1600):
        x = rng.normal(100.0, 10.0, n)
        est, low, high = interval([x], [_draws(n, 2000, 0, "a")], "median")
        assert est == pytest.approx(float(np.median(x))) and low < est < high
        expected = 2 * 1.96 * math.sqrt(math.pi / 2) * 10.0 / math.sqrt(n)
        assert 0.7 * expected < high - low < 1.4 * expected
        widths.append(high - low)
    assert widths[1] < 0.65 * widths[0]  # four times the samples, about half as wide
    # two seeds: the mean of their medians, and a narrower interval than either alone
    a, b = rng.normal(100.0, 10.0, 400), rng.normal(110.0, 10.0, 400)
    both = interval([a, b], [_draws(400, 2000, 0, "a"), _draws(400, 2000, 0, "b")], "median")
    assert both[0] == pytest.approx((np.median(a) + np.median(b)) / 2)
    assert both[2] - both[1] < widths[0]
    # resampling the seeds too: two seeds that disagree by far more than their samples' error
    # give an interval as wide as the disagreement, where the samples alone give a narrow one
    c = rng.normal(200.0, 10.0, 400)
    draws = [_draws(400, 2000, 0, "a"), _draws(400, 2000, 0, "c")]
    samples_only = interval([a, c], draws, "median")
    with_seeds = interval([a, c], draws, "median", seed_draws(2, 2000, 0))
    assert samples_only[0] == with_seeds[0]
    assert samples_only[2] - samples_only[1] < 3  # the samples' error only
    assert with_seeds[1] < np.median(a) + 5 and with_seeds[2] > np.median(c) - 5  # the seeds'
    # a fraction (the right copy) takes the mean
    hits = (rng.random(300) < 0.4).astype(float)
    est, low, high = interval([hits], [_draws(300, 2000, 0, "c")], "mean")
    assert est == pytest.approx(hits.mean()) and low < 0.4 < high


def test_the_command_writes_every_rows_intervals_and_the_many_valued_ones(tmp_path: Path) -> None:
    from orchestration.experiment.cli import main

    folder = tmp_path / "d"
    shutil.copytree(
        ROOT / "results" / "diagnosis-low", folder, ignore=shutil.ignore_patterns("logs")
    )
    assert main(["intervals", str(folder), "--resamples", "300"]) == 0
    text = (folder / "intervals.md").read_text()
    assert "300 times" in text and "**uninformed, all samples**" in text
    assert "**uninformed, the samples with more than one mode**" in text
    line = next(x for x in text.splitlines() if x.startswith("| PoseNet2 | 500 | 1 |"))
    # the table's median (results/diagnosis-low/table.md: 2,902 m) inside its interval
    lateral = line.split(" | ")[3]
    est, low, high = (
        float(v.replace(",", "")) for v in lateral.replace("[", "").replace("]", "").split()
    )
    assert est == 2902 and low < est < high
    assert main(["intervals", str(folder), "--resamples", "50"]) == 1  # refused, in one line
