"""``hinted-experiment average``: the mean of several experiments' per-scene medians, the
way the paper averages its scenes (the Cambridge Landmarks and 7-Scenes average rows).

Each folder is one scene's experiment: its ``config.yaml`` (an ``--out`` folder, or a folder
holding only a config) and, where it has run, its predictions. For each row of the test
set's uninformed table, measured or a reference row (published numbers), the table gives
each scene's median errors (the mean over seeds of each seed's median, as table.md does)
and the mean over the scenes. Measured rows must be the same in every folder: a folder
missing one, or having another, is refused by name. A reference row is averaged only where
every folder has it; the others are listed as left out.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from orchestration.experiment.config import FIX, TRIVIAL, read_config
from orchestration.experiment.tables import COLUMNS, COLUMNS_6DOF, error_keys, summarize
from trainer.errors import TrainerError
from trainer.infer.predictions import predictions_in, read_predictions

START = "uninformed"  # the test set's uninformed first hint: the table the paper averages


@dataclass
class Scene:
    """One folder's rows: measured (mean over seeds of the seeds' medians) and reference."""

    folder: Path
    name: str
    kind: str  # "6dof" or "aerial"
    measured: dict[str, dict[str, float]] = field(default_factory=dict)
    reference: dict[str, dict[str, float]] = field(default_factory=dict)
    count: int | None = None  # test samples a seed was evaluated on; None: not run


def read_scene(folder: Path) -> Scene:
    cfg_path = folder / "config.yaml"
    if not cfg_path.is_file():
        raise TrainerError(
            f"{folder}: no config.yaml; give hinted-experiment --out folders (or folders "
            "holding an experiment's config)"
        )
    cfg = read_config(cfg_path)
    kind = "6dof" if cfg.dataset is not None else "aerial"
    scene = Scene(
        folder, cfg.name, kind, reference={r.label: dict(r.median) for r in cfg.reference}
    )
    if (folder / "runs.json").is_file():
        runs = json.loads((folder / "runs.json").read_text())
        rows = [r for r in read_predictions(predictions_in(folder)) if r["start"] == START]
        if rows:
            scene.kind = "6dof" if "position_m" in error_keys(rows) else "aerial"
            keys = error_keys(rows)
            for s in summarize(rows, runs).values():
                if s["model"] not in (TRIVIAL, FIX):
                    scene.measured[s["model"]] = {k: s[k] for k in keys}
            seeds = {str(r["seed"]) for r in rows}
            first = min(seeds, key=int)
            scene.count = len({r["index"] for r in rows if str(r["seed"]) == first})
    return scene


def average(folders: list[Path]) -> str:
    """The averaged table (Markdown) over ``folders``, one scene each."""
    if len(folders) < 2:
        raise TrainerError("average needs at least two results folders (one scene each)")
    scenes = [read_scene(f) for f in folders]
    kinds = {s.kind for s in scenes}
    if len(kinds) > 1:
        by = ", ".join(f"{s.folder} ({s.kind})" for s in scenes)
        raise TrainerError(f"the folders mix aerial and 6-DoF experiments: {by}")
    first = scenes[0]
    for s in scenes[1:]:
        extra = sorted(set(s.measured) - set(first.measured))
        lacking = sorted(set(first.measured) - set(s.measured))
        if extra or lacking:
            what = (
                f"has row {extra[0]!r}, which {first.folder} has not"
                if extra
                else f"has no row {lacking[0]!r}, which {first.folder} has"
            )
            raise TrainerError(
                f"{s.folder}: {what}; average the same rows of every scene (rerun the missing "
                "row, or leave the folder out)"
            )
    columns = COLUMNS_6DOF if first.kind == "6dof" else COLUMNS[:2]
    keys = [k for _, k, _ in columns]
    every_ref = [label for label in first.reference if all(label in s.reference for s in scenes)]
    left_out = sorted({label for s in scenes for label in s.reference} - set(every_ref))
    for label in every_ref:
        for s in scenes:
            missing = [k for k in keys if k not in s.reference[label]]
            if missing:
                raise TrainerError(
                    f"{s.folder}: reference row {label!r} has no {missing[0]}; give "
                    f"{' and '.join(keys)} in every scene's config"
                )
    rows = [(m, "measured") for m in first.measured] + [(r, "reference") for r in every_ref]

    def cell(v: float, digits: int) -> str:
        return f"{v:,.{digits}f}"

    head = " | ".join(title for title, _, _ in columns)
    lines = [
        f"### The mean over {len(scenes)} scenes of each scene's median error (test set, "
        "uninformed first hint)",
        "",
        f"| row | {head} | scenes | kind |",
        "|---|" + "---:|" * len(columns) + "---:|---|",
    ]
    for label, kind in rows:
        per = [(s.measured if kind == "measured" else s.reference)[label] for s in scenes]
        cells = " | ".join(cell(float(np.mean([p[k] for p in per])), d) for _, k, d in columns)
        what = "measured here" if kind == "measured" else "published, not measured here"
        lines.append(f"| {label} | {cells} | {len(scenes)} | {what} |")
    lines += ["", "Each scene's medians:", "", f"| scene | test samples | row | {head} |"]
    lines.append("|---|---:|---|" + "---:|" * len(columns))
    for s in scenes:
        for label, kind in rows:
            p = (s.measured if kind == "measured" else s.reference)[label]
            count = f"{s.count:,}" if s.count is not None and kind == "measured" else ""
            cells = " | ".join(f"{p[k]:,.{d}f}" for _, k, d in columns)
            lines.append(f"| {s.name} | {count} | {label} | {cells} |")
    if left_out:
        lines += ["", "Left out (a reference row not every scene has): " + ", ".join(left_out)]
    return "\n".join(lines) + "\n"
