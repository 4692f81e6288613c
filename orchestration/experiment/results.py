"""Results on disk: predictions, runs.json, the convergence curves, and merging runs."""

from __future__ import annotations

import csv
import json
import logging
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from orchestration.experiment.config import FIX, TRIVIAL, ExperimentConfig, slug, sweep_specs
from orchestration.experiment.plots import (
    draw_footprints,
    draw_modes,
    pick_ambiguous,
    plot_convergence,
    plot_sweep,
)
from orchestration.experiment.tables import recompute, summarize
from protocols import Camera, Overview, OverviewHeader
from protocols.predictions import is_extra
from trainer.errors import TrainerError
from trainer.infer.evaluate import KEYS, KEYS_6DOF, EvalResult, plot
from trainer.infer.predictions import NAME, NAME_6DOF, SIX_DOF_NAMES, is_6dof, write_predictions

log = logging.getLogger("hinted.experiment")


OVERVIEW = "overview.npz"


def write_overview(out: Path, overview: Overview, camera: Camera) -> None:
    """A test scene's overview and the evaluation camera, for the footprint plot (kept in the
    --out, so that plots drawn later, with no generator running, have them)."""
    tmp = out / (OVERVIEW + ".tmp.npz")
    np.savez_compressed(
        tmp,
        image=overview.image,
        header=np.array(overview.header.model_dump_json()),
        camera=np.array(camera.model_dump_json()),
    )
    tmp.replace(out / OVERVIEW)


def read_overview(out: Path) -> tuple[Overview, Camera] | None:
    path = out / OVERVIEW
    if not path.is_file():
        return None
    try:
        with np.load(path) as z:
            header = OverviewHeader.model_validate_json(str(z["header"]))
            return Overview(header, np.array(z["image"])), Camera.model_validate_json(
                str(z["camera"])
            )
    except (OSError, KeyError, ValueError) as e:
        log.warning("%s: not a readable overview (%s); no footprint plot", path, e)
        return None


def read_convergence(log_path: Path) -> list[list[float]]:
    """[step, lateral, heading, altitude on the test scenes, then the same three on held-out
    poses of the training scenes (NaN where not logged)] at each convergence eval of a log;
    of a 6-DoF run, position and orientation in the first two of each three (the third NaN)."""
    if not log_path.is_file():
        return []
    with log_path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        keys: tuple[str, ...] = KEYS
        if "eval_position_m" in (reader.fieldnames or []):
            keys = (*KEYS_6DOF, "none")
        cols = [f"eval_{k}" for k in keys] + [f"eval_train_{k}" for k in keys]
        return [
            [float(r["step"]), *(float(r.get(c) or "nan") for c in cols)]
            for r in reader
            if r.get(cols[0])
        ]


def with_curves(folder: Path, runs: dict[str, Any]) -> dict[str, Any]:
    """Convergence curves into runs.json from the training logs of a run written before they
    were kept there (the logs stay behind in the source folder)."""
    for seed, per_model in runs["seeds"].items():
        for label, stats in per_model.items():
            if "convergence" not in stats:
                log_path = folder / "runs" / f"seed-{seed}" / slug(label) / "train_log.csv"
                if curve := read_convergence(log_path):
                    stats["convergence"] = curve
    return runs


def read_runs(folder: Path) -> dict[str, Any]:
    path = folder / "runs.json"
    try:
        runs = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise TrainerError(f"{path}: not readable ({e}); run hinted-experiment run first") from e
    if not isinstance(runs, dict) or not {"models", "seeds"} <= runs.keys():
        raise TrainerError(f"{path}: not a hinted-experiment runs.json (no models and seeds)")
    return runs


def _truth(r: dict[str, Any]) -> tuple[str, tuple[float, ...]]:
    names = SIX_DOF_NAMES if "qw" in r else ("x", "y", "altitude", "yaw")
    return str(r["scene"]), tuple(float(r[k]) for k in names)


def merge_results(
    parts: list[tuple[Path, list[dict[str, Any]], dict[str, Any]]],
    order: list[str],
    *,
    replace: bool,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Join the rows and runs of several runs (``(where, rows, runs)``, earliest first).

    Every part must have evaluated the same samples (the same truth at each row index of
    each row set), or the medians would not be comparable. A (seed, model) in several
    parts: with ``replace``, the later part's evaluation wins (a rerun into the same
    folder); without, it is an error for a trained model, and the first part's mean pose
    and fix rows are kept (they differ only by each run's whitening sample).
    """
    truth: dict[tuple[str, int], tuple[str, tuple[float, ...]]] = {}
    owner: dict[tuple[str, str], int] = {}
    for i, (where, rows, _) in enumerate(parts):
        for r in rows:
            key = (str(r["start"]), int(r["index"]))
            t = _truth(r)
            ref = truth.setdefault(key, t)
            if (
                ref[0] != t[0]
                or len(ref[1]) != len(t[1])
                or not np.allclose(ref[1], t[1], rtol=1e-9, atol=1e-6)
            ):
                raise TrainerError(
                    f"{where}: its {key[0]} sample {key[1]} is not the one the other runs "
                    "evaluated (another eval_seed, eval_count or scene set?): runs on different "
                    "samples cannot share one table"
                )
        for seed_model in {(str(r["seed"]), str(r["model"])) for r in rows}:
            if seed_model in owner and not replace:
                if seed_model[1] in (TRIVIAL, FIX):
                    continue
                raise TrainerError(
                    f"{where}: seed {seed_model[0]} of {seed_model[1]!r} is also in "
                    f"{parts[owner[seed_model]][0]}; keep one of the two runs"
                )
            owner[seed_model] = i
    merged = [
        r for i, (_, rows, _) in enumerate(parts) for r in rows
        if owner[(str(r["seed"]), str(r["model"]))] == i
    ]  # fmt: skip
    seeds: dict[str, dict[str, Any]] = {}
    labels: list[str] = []
    for _, _, runs in parts:
        labels += [m for m in runs["models"] if m not in labels]
        for seed, per_model in runs["seeds"].items():
            for model, stats in per_model.items():
                if replace or model not in seeds.get(seed, {}):
                    seeds.setdefault(seed, {})[model] = stats
    labels.sort(key=lambda m: order.index(m) if m in order else len(order))
    merged.sort(key=lambda r: (int(r["seed"]), str(r["start"]), int(r["index"])))
    return merged, {
        "models": labels,
        "seeds": dict(sorted(seeds.items(), key=lambda kv: int(kv[0]))),
    }


def write_results(
    out: Path, cfg: ExperimentConfig, rows: list[dict[str, Any]], runs: dict[str, Any]
) -> str:
    """predictions, runs.json, table.md (rendered from what was written) and the plots."""
    # 6-DoF rows in a file of their own (the viewer's predictions.csv holds aerial ones)
    plain = out / (NAME_6DOF if is_6dof(rows) else NAME)
    gz = plain.with_name(plain.name + ".gz")
    # keep the folder's format: gzip where the predictions were committed compressed
    path = gz if gz.is_file() and not plain.is_file() else plain
    write_predictions(path, rows)
    (gz if path == plain else plain).unlink(missing_ok=True)
    tmp = out / "runs.json.tmp"
    tmp.write_text(json.dumps(runs, indent=1))
    tmp.replace(out / "runs.json")
    text = recompute(out)
    (out / "table.md").write_text(text)
    print(text)
    draw_plots(out, cfg, rows, runs)
    return text


def results_from_rows(
    rows: list[dict[str, Any]], runs: dict[str, Any], start: str = "uninformed"
) -> tuple[list[EvalResult], list[str], str]:
    """The EvalResults of the lowest seed (the plots' seed), rebuilt from the predictions
    (the test set's samples: none drawn beyond it, ``extra``)."""
    rows = [r for r in rows if r["start"] == start and not is_extra(r)]
    if not rows:
        return [], [], ""
    seed = min({str(r["seed"]) for r in rows}, key=int)
    by_model: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        if str(r["seed"]) == seed:
            by_model[str(r["model"])].append(r)
    results, scenes = [], []
    for model in [TRIVIAL, *runs["models"]]:
        group = sorted(by_model.get(model, []), key=lambda r: int(r["index"]))
        if not group:
            continue

        def col(*keys: str, group: list[dict[str, Any]] = group) -> np.ndarray:
            return np.array([[float(r[k]) for k in keys] for r in group])

        six = "qw" in group[0]
        e = {k: col(k)[:, 0] for k in (KEYS_6DOF if six else KEYS)}
        median = {k: float(np.median(v)) for k, v in e.items()}
        stats = runs["seeds"].get(seed, {}).get(model, {})
        iters = col("iterations")[:, 0].astype(np.int64)
        results.append(
            EvalResult(
                model,
                median,
                stats.get(f"per_iteration_{start}") or [median],
                float(iters.mean()),
                float(stats.get(f"eval_wall_s_{start}", 0.0)),
                col(*(f"pred_{n}" for n in SIX_DOF_NAMES))
                if six
                else col("pred_x", "pred_y", "pred_altitude", "pred_cos", "pred_sin"),
                col(*SIX_DOF_NAMES) if six else col("x", "y", "altitude", "yaw"),
                e,
                iters,
            )
        )
        scenes = [str(r["scene"]) for r in group]
    return results, scenes, seed


def draw_ambiguous(
    out: Path, overview: Overview, camera: Camera, rows: list[dict[str, Any]], seed: str
) -> Path | None:
    """``modes.jpg``: one ambiguous test sample (``pick_ambiguous``) of the overview's
    scene, where the evaluation set (kept beside the results, not committed) records
    modes; None where it is absent or one-valued."""
    path = out / "eval_set.npz"
    if not path.is_file():
        return None
    with np.load(path) as z:
        if "modes" not in z:
            return None
        modes = json.loads(str(z["modes"]))
        scenes = [str(s) for s in z["scenes"]]
        images = z["images"]
        shown = [
            r
            for r in rows
            if str(r["seed"]) == seed and r["scene"] == overview.header.scene.id
            and int(r["index"]) < len(scenes)
        ]  # fmt: skip
        index = pick_ambiguous(shown, modes)
        if index is None:
            return None
        image = np.array(images[index])
    return draw_modes(overview, camera, rows, image, index, modes[index], out / "modes.jpg", seed)


def draw_plots(
    out: Path, cfg: ExperimentConfig, rows: list[dict[str, Any]], runs: dict[str, Any]
) -> None:
    """Every plot, from the written results alone (so a merged folder gets them too)."""
    results, scenes, seed = results_from_rows(rows, runs)
    try:
        if results:
            plot(results, out)
        plot_convergence(out, runs, six=is_6dof(rows))
        sweep = sweep_specs(cfg)
        if [s.label for s in sweep] == runs["models"]:
            plot_sweep(out, cfg.sweep_scales, sweep, summarize(rows, runs))
        shown = read_overview(out)
        if results and shown is not None:
            overview, camera = shown
            draw_footprints(
                overview, camera, results, scenes, out / "footprints.jpg", title=f"seed {seed}"
            )
            draw_ambiguous(out, overview, camera, rows, seed)
    except Exception as e:  # a plot must not lose the results written above
        log.warning("a plot was skipped: %s: %s", type(e).__name__, e)
