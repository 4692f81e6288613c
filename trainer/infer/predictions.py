"""Per-sample predictions: one schema for every tool that writes them.

``hinted-eval --out`` and ``hinted-experiment`` both write ``predictions.csv`` (or
``predictions.csv.gz``) with these columns, one row per (image, first hint): which run
(seed, model, start), the sample (index, scene, true pose), the prediction in target form
(``pred_cos``/``pred_sin`` as the network gave them, not normalized), its errors and the
refinement iterations it took.
"""

from __future__ import annotations

import csv
import gzip
import json
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from protocols.predictions import FIELDS, FIELDS_6DOF, NAME, NAME_6DOF, OPTIONAL, read_rows
from trainer.errors import TrainerError
from trainer.infer.evaluate import EvalResult

Row = dict[str, Any]
SIX_DOF_NAMES = ("x", "y", "z", "qw", "qx", "qy", "qz")  # a 6-DoF row's pose columns


def prediction_rows(
    r: EvalResult,
    *,
    seed: int,
    start: str,
    scenes: list[str],
    model: str | None = None,
    iterations: npt.NDArray[np.int64] | None = None,
) -> list[Row]:
    """The rows of one evaluation; ``iterations`` defaults to the result's own (the mean pose
    and a position fix, which refine nothing, pass zeros)."""
    iters = r.iterations if iterations is None else iterations
    out: list[Row] = []
    for i in range(len(r.truth)):
        t, p = r.truth[i], r.predictions[i]
        out.append({
            "seed": seed, "model": model or r.name, "start": start, "index": i,
            "scene": scenes[i % len(scenes)] if scenes else "",
            "x": t[0], "y": t[1], "altitude": t[2], "yaw": t[3],
            "pred_x": p[0], "pred_y": p[1], "pred_altitude": p[2], "pred_cos": p[3], "pred_sin": p[4],
            "lateral_m": r.errors["lateral_m"][i], "heading_deg": r.errors["heading_deg"][i],
            "altitude_m": r.errors["altitude_m"][i],
            "iterations": int(iters[i]) if len(iters) > i else 0,
        })  # fmt: skip
        if r.n_hypotheses is not None and r.top is not None:
            out[-1]["hypotheses"] = int(r.n_hypotheses[i])
            out[-1]["top"] = "; ".join(
                f"{t[0]:.1f} {t[1]:.1f} {t[2]:.1f} "
                f"{np.degrees(np.arctan2(t[4], t[3])) % 360:.1f} {support:.3f}"
                for t, support in r.top[i]
            )
    return out


def prediction_rows_6dof(
    r: EvalResult,
    *,
    seed: int,
    start: str,
    scenes: list[str],
    model: str | None = None,
    iterations: npt.NDArray[np.int64] | None = None,
) -> list[Row]:
    """The rows of one 6-DoF evaluation (``protocols.predictions.FIELDS_6DOF``): the true
    pose, the prediction (PoseNet2's quaternion as the network gave it, not normalised; a
    hinted model's answer is a pose it was fed, of unit length), the errors;
    ``model`` and ``iterations`` as for ``prediction_rows``."""
    iters = r.iterations if iterations is None else iterations
    out: list[Row] = []
    names = SIX_DOF_NAMES
    for i in range(len(r.truth)):
        t, p = r.truth[i], r.predictions[i]
        row: Row = {"seed": seed, "model": model or r.name, "start": start, "index": i,
                    "scene": scenes[i % len(scenes)] if scenes else ""}  # fmt: skip
        row.update(zip(names, t.tolist(), strict=True))
        row.update(zip((f"pred_{n}" for n in names), p.tolist(), strict=True))
        row["position_m"] = r.errors["position_m"][i]
        row["orientation_deg"] = r.errors["orientation_deg"][i]
        row["iterations"] = int(iters[i]) if len(iters) > i else 0
        out.append(row)
    return out


def rows_of(r: EvalResult, **kw: Any) -> list[Row]:
    """The rows of one evaluation, aerial or 6-DoF by its errors."""
    return (prediction_rows_6dof if "position_m" in r.errors else prediction_rows)(r, **kw)


def is_6dof(rows: list[Row]) -> bool:
    return bool(rows) and "qw" in rows[0]


def predictions_in(folder: Path) -> Path:
    """The predictions file of a results folder: ``predictions.csv`` (aerial rows), or
    ``predictions_6dof.csv`` where only that one is there (either possibly gzipped)."""
    for name in (NAME, NAME_6DOF):
        if (folder / name).is_file() or (folder / (name + ".gz")).is_file():
            return folder / name
    return folder / NAME


def write_predictions(path: Path, rows: list[Row]) -> None:
    """The rows, gzipped when ``path`` ends in ``.gz``; atomically (a temporary file renamed).
    6-DoF rows (``prediction_rows_6dof``) get their own columns."""
    tmp = path.with_name(path.name + ".tmp")
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(tmp, "wt", newline="") as fh:
        # the optional columns only where a row has them: plain files keep the plain schema
        extra = [f for f in OPTIONAL if any(f in r for r in rows)]
        fields = FIELDS_6DOF if is_6dof(rows) else FIELDS + extra
        w = csv.DictWriter(fh, fieldnames=fields, restval="")
        w.writeheader()
        for r in rows:
            w.writerow(
                {
                    k: (repr(float(v)) if isinstance(v, float | np.floating) else v)
                    for k, v in r.items()
                }
            )
    tmp.replace(path)


def write_trajectories(path: Path, results: list[EvalResult]) -> None:
    """The kept refinement paths of ``results`` (``protocols.predictions.TRAJECTORIES``),
    atomically; a path's repeats after convergence are dropped."""
    models: dict[str, dict[str, list[list[float]]]] = {}
    for r in results:
        if r.trajectories is None:
            continue
        paths: dict[str, list[list[float]]] = {}
        for i in range(r.trajectories.shape[1]):
            p = r.trajectories[:, i]
            keep = [0] + [k for k in range(1, len(p)) if not np.array_equal(p[k], p[k - 1])]
            paths[str(i)] = [[round(float(v), 4) for v in p[k]] for k in keep]
        models[r.name] = paths
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"models": models}))
    tmp.replace(path)


def read_predictions(path: Path) -> list[Row]:
    """The rows of ``predictions.csv`` (or ``predictions_6dof.csv``, by its name), or of a
    gzipped ``.gz`` beside it."""
    gz = path.with_name(path.name + ".gz")
    if not path.is_file() and gz.is_file():
        path = gz
    if not path.is_file():
        raise TrainerError(
            f"{path}: no predictions; run hinted-experiment run or hinted-eval first"
        )
    try:
        six = path.name.removesuffix(".gz") == NAME_6DOF
        return list(read_rows(path, FIELDS_6DOF if six else FIELDS))
    except ValueError as e:
        raise TrainerError(
            f"{e}; write it again with hinted-eval --out or hinted-experiment"
        ) from e
