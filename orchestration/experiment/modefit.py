"""``hinted-experiment modes``: averaging and mode seeking measured as such, from a results
folder's predictions and the scene's look-alike copies (its ``overview.npz``).

A many-valued sample's footprint lies inside one copy of a look-alike patch, at some offset
from that copy's centre; every copy holds the same picture at the same offset. So a row's
answers on those samples, against their offsets, tell what it learned:

- **averaging**: the answer is the copies' centroid plus the offset: a slope near 1, the
  intercept at the centroid;
- **mode seeking**: the answer is one copy's centre plus the offset: a slope near 1, the
  intercept of each answer (its answer less its offset) at a copy's centre;
- **knowing nothing**: the answer does not follow the offset: a slope near 0.

The own intercepts say which copy an answer read only where the slope is near 1; at a
slope near 0 they say where the answers sit. For each row set and row: the least-squares
slope of the answer's (x, y) against the
offset's, one slope for both axes, and the intercept's distance from the copies' centroid
and from the nearest copy's centre; then each sample's own intercept (answer less offset),
counted as on a copy (within a quarter of the copies' nearest spacing of one's centre), at
the centroid (as near the centroid), or elsewhere. Each seed's figures, then their mean.
"""

from __future__ import annotations

from collections import defaultdict
from itertools import combinations
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from orchestration.experiment.config import FIX, STARTS, TRIVIAL, fix_sigma
from orchestration.experiment.results import read_overview
from orchestration.experiment.tables import TITLES
from protocols import Pose, copy_of
from trainer.errors import TrainerError
from trainer.infer.predictions import predictions_in, read_predictions

F64 = npt.NDArray[np.float64]


def fit(
    answers: F64, offsets: F64, centres: F64, truth: npt.NDArray[np.intp] | None = None
) -> dict[str, float]:
    """The slope and intercept of ``answers`` (n, 2) against ``offsets`` (n, 2), and where
    each answer's own intercept (answer less offset) falls among ``centres`` (k, 2); with
    ``truth`` (n,), each sample's own copy, which copy it is on: the truth's, or another of
    the truth's column (the same easting: in a ``repeat`` with ``repeat_dates`` and as many
    dates as columns, the same date)."""
    n = len(answers)
    # answer_d = a_d + b * offset_d for d in (x, y): one slope, an intercept per axis
    design = np.zeros((2 * n, 3))
    design[:n, 0], design[n:, 0] = offsets[:, 0], offsets[:, 1]
    design[:n, 1], design[n:, 2] = 1.0, 1.0
    target = np.concatenate([answers[:, 0], answers[:, 1]])
    (b, ax, ay), *_ = np.linalg.lstsq(design, target, rcond=None)
    centroid = centres.mean(axis=0)
    spacing = min(float(np.hypot(*(p - q))) for p, q in combinations(centres, 2))
    radius = spacing / 4
    own = answers - offsets
    apart = np.hypot(*(own[:, None, :] - centres[None]).transpose(2, 0, 1))  # (n, k)
    to_copy = apart.min(axis=1)
    to_centroid = np.hypot(*(own - centroid).T)
    on_copy = to_copy <= radius
    at_centroid = ~on_copy & (to_centroid <= radius)
    which: dict[str, float] = {}
    if truth is not None:
        nearest = apart.argmin(axis=1)
        column = np.isclose(centres[nearest, 0], centres[truth, 0])
        which = {
            "on_truth": float((on_copy & (nearest == truth)).mean()),
            "on_column": float((on_copy & (nearest != truth) & column).mean()),
        }
    return {
        **which,
        "slope": float(b),
        "intercept_to_centroid_m": float(np.hypot(ax - centroid[0], ay - centroid[1])),
        "intercept_to_copy_m": float(np.min(np.hypot(ax - centres[:, 0], ay - centres[:, 1]))),
        "on_copy": float(on_copy.mean()),
        "at_centroid": float(at_centroid.mean()),
        "elsewhere": float((~on_copy & ~at_centroid).mean()),
        "samples": float(n),
        "radius_m": radius,
    }


COLUMNS = (
    ("samples", "samples", 0), ("slope", "slope", 2),
    ("intercept_to_centroid_m", "intercept to centroid (m)", 0),
    ("intercept_to_copy_m", "intercept to nearest copy (m)", 0),
    ("on_copy", "own intercept on a copy", 2), ("at_centroid", "at the centroid", 2),
    ("elsewhere", "elsewhere", 2), ("on_truth", "on the truth's copy", 2),
    ("on_column", "on another copy of its column", 2),
)  # fmt: skip


def mode_fit(out: Path) -> str:
    """The averaging table of a results folder (Markdown)."""
    seen = read_overview(out)
    if seen is None:
        raise TrainerError(f"{out}: no readable overview.npz; it holds the scene's copies")
    overview, camera = seen
    groups = overview.header.scene.lookalikes
    if not groups:
        raise TrainerError(f"{out}: its scene has no look-alike copies; nothing is many-valued")
    rows = read_predictions(predictions_in(out))
    if rows and "altitude" not in rows[0]:
        raise TrainerError(f"{out}: 6-DoF predictions have no look-alike copies")
    # (start, model, seed, group) -> answers, offsets
    data: dict[tuple[str, str, str, int], tuple[list[Any], list[Any], list[int]]] = defaultdict(
        lambda: ([], [], [])
    )
    where: dict[tuple[float, float, float, float], tuple[int, int] | None] = {}
    for r in rows:
        if str(r.get("modes") or "1") in ("", "1") or r["model"] in (TRIVIAL, FIX):
            continue
        key = (float(r["x"]), float(r["y"]), float(r["altitude"]), float(r["yaw"]))
        if key not in where:
            pose = Pose(x=key[0], y=key[1], altitude=key[2], yaw=key[3])
            where[key] = copy_of(pose, camera, groups)
        found = where[key]
        if found is None:  # a footprint on a copy's edge that the run counted: left out
            continue
        gi, ci = found
        cx, cy = groups[gi].centres[ci]
        answers, offsets, truth = data[(str(r["start"]), str(r["model"]), str(r["seed"]), gi)]
        answers.append((float(r["pred_x"]), float(r["pred_y"])))
        offsets.append((key[0] - cx, key[1] - cy))
        truth.append(ci)
    if not data:
        raise TrainerError(f"{out}: no many-valued sample in its predictions")
    per: dict[tuple[str, str, int], list[dict[str, float]]] = defaultdict(list)
    for (start, model, _seed, gi), (answers, offsets, truth) in data.items():
        if len(answers) < 3:
            continue
        centres = np.array(groups[gi].centres, dtype=np.float64)
        per[(start, model, gi)].append(
            fit(np.array(answers), np.array(offsets), centres, np.array(truth))
        )
    lines = [
        "Averaging and mode seeking, measured as such (`hinted-experiment modes`): each row's "
        "answers on the many-valued samples against the sample's offset inside its copy. "
        "Averaging: a slope near 1, the intercept at the copies' centroid; mode seeking: a "
        "slope near 1, each answer's own intercept (its answer less its offset) on a copy; "
        "knowing nothing: a slope near 0 (where the slope is far from 1, where the own "
        "intercepts fall says where the answers sit, not which copy was read). On a copy or "
        "at the centroid: within "
        f"{next(iter(per.values()))[0]['radius_m']:,.0f} m (a quarter of the copies' "
        "spacing). Which copy an answer is on: the truth's, or another in the truth's "
        "column (the same easting; a repeat with repeat_dates shows one date a column where "
        "it has as many dates as columns). The mean over seeds of each seed's figures.",
    ]
    have = {k[0] for k in per}
    more = sorted((s for s in have if s not in STARTS), key=lambda s: fix_sigma(s) or 0.0)
    for start in (*(s for s in STARTS if s in have), *more):
        sigma = fix_sigma(start)
        title = TITLES.get(start) or (
            f"Test scenes, informed first hint (a position fix {sigma:,.0f} m off), refined "
            "until it converges"
        )
        lines += ["", f"### {title}", ""]
        head = " | ".join(h for _, h, _ in COLUMNS)
        lines += [f"| model | seeds | {head} |", "|---|---:|" + "---:|" * len(COLUMNS)]
        for (s, model, gi), fits in per.items():
            if s != start:
                continue
            label = model if len(groups) == 1 else f"{model} (copies {gi + 1})"
            cells = " | ".join(f"{np.mean([f[k] for f in fits]):,.{d}f}" for k, _, d in COLUMNS)
            lines.append(f"| {label} | {len(fits)} | {cells} |")
    return "\n".join(lines) + "\n"
