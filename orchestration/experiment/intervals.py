"""``hinted-experiment intervals``: how far a results folder's medians could move with other
samples, as 95 % bootstrap intervals.

A table's median rests on a few hundred samples, and the many-valued table's on the few
whose footprint lies in a copy: one sample can move it. For each (start, model) row this
resamples the seeds with replacement, then each seed's samples with replacement (the same
draws for every row, so that two rows' intervals are comparable), takes each seed's
statistic (the median of an error, the fraction on the right copy) and the mean over the
drawn seeds, as the tables do, and reports the 2.5th and 97.5th percentiles of that mean
over the resamples (the percentile bootstrap). Three seeds x 300 samples are not 900
independent draws: the seeds' spread counts. With one seed, the intervals are the
evaluation set's share of the uncertainty only.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from orchestration.experiment.tables import error_keys
from protocols.predictions import is_extra
from trainer.errors import TrainerError
from trainer.infer.predictions import predictions_in, read_predictions

RESAMPLES = 2000
LEVEL = 0.95

# the many-valued table's columns: (its key in a row, the statistic, the header)
MODE_COLUMNS = (
    ("lateral_m", "median", "true pose (m)"),
    ("nearest_mode_m", "median", "nearest mode (m)"),
    ("centroid_m", "median", "modes' centroid (m)"),
    ("right_copy", "mean", "right copy"),
)
HEADERS = {
    "lateral_m": "lateral (m)",
    "heading_deg": "heading (°)",
    "altitude_m": "altitude (m)",
    "position_m": "position (m)",
    "orientation_deg": "orientation (°)",
}


def interval(
    per_seed: list[npt.NDArray[np.float64]],
    draws: list[npt.NDArray[np.intp]],
    statistic: str,
    seed_draws: npt.NDArray[np.intp] | None = None,
) -> tuple[float, float, float]:
    """(estimate, low, high): the mean over seeds of each seed's statistic, and the
    bootstrap interval of it; ``draws[i]`` holds seed i's resampled indices (R, n_i) and
    ``seed_draws`` (R, S), where given, which seeds each resample takes (with replacement):
    the seeds resampled first, then the samples within each seed, so that the spread between
    seeds counts (it is larger than the samples' when seeds disagree)."""
    f = np.median if statistic == "median" else np.mean
    estimate = float(np.mean([f(v) for v in per_seed]))
    stats = np.stack([f(v[d], axis=1) for v, d in zip(per_seed, draws, strict=True)])  # (S, R)
    if seed_draws is None:
        boot = stats.mean(axis=0)
    else:
        boot = stats[seed_draws.T, np.arange(stats.shape[1])].mean(axis=0)
    tail = (1 - LEVEL) / 2 * 100
    low, high = np.percentile(boot, [tail, 100 - tail])
    return estimate, float(low), float(high)


def seed_draws(n_seeds: int, resamples: int, seed: int) -> npt.NDArray[np.intp]:
    """(R, S): the seeds each resample takes, with replacement; the same for every row."""
    rng = np.random.default_rng([seed, n_seeds, *b"seeds"])
    return rng.integers(0, n_seeds, size=(resamples, n_seeds))


def _draws(n: int, resamples: int, seed: int, key: str) -> npt.NDArray[np.intp]:
    """The resampled indices of one sample set: fixed by the seed and the set's name."""
    rng = np.random.default_rng([seed, *key.encode()])
    return rng.integers(0, n, size=(resamples, n))


def _fmt(est: float, low: float, high: float, key: str) -> str:
    if key == "right_copy":
        return f"{est:.2f} [{low:.2f}, {high:.2f}]"
    d = 1 if key.endswith("_deg") else 0
    return f"{est:,.{d}f} [{low:,.{d}f}, {high:,.{d}f}]"


def intervals(folder: Path, resamples: int = RESAMPLES, seed: int = 0) -> str:
    """The folder's intervals as Markdown: the all-samples table's error medians, and the
    many-valued table's (samples with more than one mode) where there are any."""
    if resamples < 100:
        raise TrainerError(f"--resamples {resamples}: give at least 100 for a 95 % interval")
    rows = read_predictions(predictions_in(folder))
    if not rows:
        raise TrainerError(f"{folder}: no predictions to resample")
    keys = error_keys(rows)
    # rows by (start, model) and seed, in the file's order: every row of a seed was
    # evaluated on the same samples in the same order, so one draw serves them all
    groups: dict[tuple[str, str], dict[str, list[dict[str, Any]]]] = defaultdict(
        lambda: defaultdict(list)
    )
    for r in rows:
        if not is_extra(r):  # beyond the test set: the many-valued intervals only
            groups[(str(r["start"]), str(r["model"]))][str(r["seed"])].append(r)
    ordered = list(dict.fromkeys((str(r["start"]), str(r["model"])) for r in rows))
    level = f"{LEVEL:.0%}"
    out = [
        f"### {level} bootstrap intervals of the tables' medians",
        "",
        f"Resampled {resamples:,} times in two stages: the seeds with replacement, then each "
        "seed's samples with replacement (the same draws for every row), each seed's median "
        "(or fraction) taken and averaged over the drawn seeds as the tables do; the interval "
        "is the percentile bootstrap's. With several seeds it counts the spread between them "
        "as well as the samples'; with one, the samples' only. `hinted-experiment intervals` "
        "wrote it from the folder's predictions.",
    ]
    starts = list(dict.fromkeys(g[0] for g in ordered))
    for start in starts:
        out += ["", f"**{start}, all samples**", ""]
        out.append("| model | samples | seeds | " + " | ".join(HEADERS[k] for k in keys) + " |")
        out.append("|---|---:|---:|" + "---:|" * len(keys))
        for g in (g for g in ordered if g[0] == start and g in groups):
            seeds = groups[g]
            draws = [
                _draws(len(seeds[s]), resamples, seed, f"{start}|{s}|all") for s in sorted(seeds)
            ]
            picks = seed_draws(len(seeds), resamples, seed)
            cells = []
            for k in keys:
                vals = [np.array([float(r[k]) for r in seeds[s]]) for s in sorted(seeds)]
                cells.append(_fmt(*interval(vals, draws, "median", picks), k))
            n = sum(len(v) for v in seeds.values())
            out.append(f"| {g[1]} | {n:,} | {len(seeds)} | " + " | ".join(cells) + " |")
    many = [r for r in rows if str(r.get("modes") or "1") not in ("", "1")]
    if many:
        out += _mode_intervals(many, ordered, resamples, seed)
    return "\n".join(out) + "\n"


def _mode_intervals(
    rows: list[dict[str, Any]], ordered: list[tuple[str, str]], resamples: int, seed: int
) -> list[str]:
    groups: dict[tuple[str, str], dict[str, list[dict[str, Any]]]] = defaultdict(
        lambda: defaultdict(list)
    )
    for r in rows:
        groups[(str(r["start"]), str(r["model"]))][str(r["seed"])].append(r)
    out = []
    for start in dict.fromkeys(g[0] for g in ordered if g in groups):
        out += ["", f"**{start}, the samples with more than one mode**", ""]
        out.append("| model | samples | " + " | ".join(h for _, _, h in MODE_COLUMNS) + " |")
        out.append("|---|---:|" + "---:|" * len(MODE_COLUMNS))
        for g in (g for g in ordered if g in groups and g[0] == start):
            seeds = groups[g]
            draws = [
                _draws(len(seeds[s]), resamples, seed, f"{start}|{s}|modes") for s in sorted(seeds)
            ]
            picks = seed_draws(len(seeds), resamples, seed)
            cells = []
            for key, statistic, _ in MODE_COLUMNS:
                vals = [np.array([_value(r, key) for r in seeds[s]]) for s in sorted(seeds)]
                if any(np.isnan(v).any() for v in vals):  # a column this row does not have
                    cells.append("")
                    continue
                cells.append(_fmt(*interval(vals, draws, statistic, picks), key))
            n = sum(len(v) for v in seeds.values())
            out.append(f"| {g[1]} | {n:,} | " + " | ".join(cells) + " |")
    return out


def _value(row: dict[str, Any], key: str) -> float:
    if key == "right_copy":  # as summarize_modes counts it: no other mode nearer than the truth
        return float(float(row["lateral_m"]) <= float(row["nearest_mode_m"]) + 1e-6)
    v = str(row.get(key, ""))
    return float(v) if v != "" else float("nan")
