"""The per-sample predictions file (``predictions.csv``, or ``.csv.gz``): its columns, and
reading it back with the standard library only.

``trainer/infer/predictions.py`` writes it (``hinted-eval --out``, ``hinted-experiment``); the
generator's viewer reads it to draw a run's results. One row per (image, first hint):
which run (seed, model, start), the sample (index, scene, true pose), the prediction in
target form (``pred_cos``/``pred_sin`` as the network gave them), its errors and the
refinement iterations it took.
"""

from __future__ import annotations

import csv
import gzip
import json
import zlib
from pathlib import Path
from typing import Any

FIELDS = ["seed", "model", "start", "index", "scene", "x", "y", "altitude", "yaw",
          "pred_x", "pred_y", "pred_altitude", "pred_cos", "pred_sin",
          "lateral_m", "heading_deg", "altitude_m", "iterations"]  # fmt: skip
# written by a multi-hint evaluation with a choice rule (hinted-eval --choose), blank
# otherwise; readers need only FIELDS: "top" is up to three hypotheses, "; "-separated,
# each "x y altitude heading_deg support"; where the evaluation set knows a many-valued truth
# (look-alike places, trainer/infer/modes.py): the sample's modes, the error to the nearest and
# the distance from their centroid, and with a choice rule the fraction of its modes that
# a hypothesis reaches and the best hypothesis' error to the nearest mode, and the same of
# every one of the K answers ("mode_recall_k", "best_answer_m"); "extra" 1 marks a
# many-valued sample drawn beyond the test set (an experiment's ambiguous_count): the
# all-sample tables leave it out, the many-valued ones count it
OPTIONAL = [
    "hypotheses",
    "top",
    "modes",
    "nearest_mode_m",
    "centroid_m",
    "mode_recall",
    "best_hypothesis_m",
    "mode_recall_k",
    "best_answer_m",
    "extra",
]
NAME = "predictions.csv"
# 6-DoF results (posed images: position and unit quaternion, trainer/data/posed.py) have their own
# file and columns, so that every reader of predictions.csv keeps reading aerial rows only
FIELDS_6DOF = ["seed", "model", "start", "index", "scene", "x", "y", "z", "qw", "qx", "qy", "qz",
               "pred_x", "pred_y", "pred_z", "pred_qw", "pred_qx", "pred_qy", "pred_qz",
               "position_m", "orientation_deg", "iterations"]  # fmt: skip
NAME_6DOF = "predictions_6dof.csv"
# beside it (hinted-eval --out): the refinement paths of the first rows of each model,
# {"models": {MODEL: {INDEX: [[x, y, altitude, yaw], ...]}}} (6-DoF: [x, y, z, qw, qx, qy,
# qz] steps), iteration 0 the first hint, a converged path ending where it converged
TRAJECTORIES = "trajectories.json"


def is_extra(row: dict[str, Any]) -> bool:
    """Whether a row is of a many-valued sample drawn beyond the test set (``extra``)."""
    return str(row.get("extra") or "") not in ("", "0")


def predictions_file(folder: Path, name: str = NAME) -> Path | None:
    """``folder``'s predictions file (plain or gzipped), or None; ``name`` ``NAME_6DOF`` for
    a 6-DoF run's."""
    for file in (name, name + ".gz"):
        if (folder / file).is_file():
            return folder / file
    return None


def read_trajectories(folder: Path) -> dict[str, dict[str, list[Any]]]:
    """The refinement paths beside a predictions file ({} where there are none): model to
    sample index to path. Raises OSError or ValueError, naming the file, on a damaged one (not
    JSON, nested past reason, or not of that shape); the steps of a path are the reader's to
    check."""
    path = folder / TRAJECTORIES
    if not path.is_file():
        return {}
    try:
        doc = json.loads(path.read_text())
    except RecursionError:  # nested thousands deep: not ours
        raise ValueError(f"{path}: nested too deeply to be refinement paths") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not JSON ({e})") from None
    models = doc.get("models") if isinstance(doc, dict) else None
    if not isinstance(models, dict) or not all(
        isinstance(paths, dict) and all(isinstance(p, list) for p in paths.values())
        for paths in models.values()
    ):
        raise ValueError(
            f"{path}: not refinement paths (a 'models' object of index to path lists); write it "
            "again with hinted-eval --out"
        )
    return models


def read_rows(path: Path, fields: list[str] = FIELDS) -> list[dict[str, str]]:
    """The rows of a predictions file (the aerial ``fields``, or ``FIELDS_6DOF``), as strings;
    gzipped when its name ends in ``.gz``. Raises OSError, csv.Error or ValueError (a missing
    column) on a bad file."""
    opener = gzip.open if path.suffix == ".gz" else open
    try:
        with opener(path, "rt", newline="") as fh:
            reader = csv.DictReader(fh, restval="")  # a short row's missing cells: empty
            missing = [f for f in fields if f not in (reader.fieldnames or [])]
            if missing:
                raise ValueError(f"{path}: not a predictions file (no column {missing[0]!r})")
            # cells past the header's columns (under the key None) are dropped
            return [{k: v for k, v in row.items() if k is not None} for row in reader]
    except (zlib.error, EOFError) as e:  # a damaged or cut-off .gz
        raise OSError(f"{path}: damaged gzip data ({e})") from e
