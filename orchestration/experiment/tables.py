"""The experiment's tables, recomputed from the predictions and runs.json alone."""

from __future__ import annotations

import itertools
import json
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from orchestration.experiment.config import (
    FIX,
    STARTS,
    TRIVIAL,
    Reference,
    cloud_cover,
    fix_sigma,
    on_training_dates,
    read_config,
)
from protocols.predictions import is_extra
from trainer.errors import TrainerError
from trainer.infer.evaluate import KEYS, KEYS_6DOF
from trainer.infer.predictions import predictions_in, read_predictions

BEATS = 0.75  # "clearly beats the mean pose": at most this fraction of its lateral error

# the tables' error columns by pose kind: (title, key, digits)
COLUMNS = (("lateral (m)", "lateral_m", 0), ("heading (°)", "heading_deg", 1),
           ("altitude (m)", "altitude_m", 0))  # fmt: skip
COLUMNS_6DOF = (("position (m)", "position_m", 3), ("orientation (°)", "orientation_deg", 2))


def error_keys(rows: list[dict[str, Any]]) -> tuple[str, ...]:
    """The error columns of a results folder's rows: aerial, or 6-DoF (posed images)."""
    return KEYS_6DOF if rows and "position_m" in rows[0] else KEYS


def summarize(rows: list[dict[str, Any]], runs: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per (start, model): medians per seed, their mean and spread, iterations, steps, times."""
    keys = error_keys(rows)
    groups: dict[tuple[str, str, str], dict[str, list[float]]] = defaultdict(
        lambda: defaultdict(list)
    )
    for r in rows:
        if is_extra(r):  # a many-valued sample beyond the test set: its own tables only
            continue
        g = groups[(str(r["start"]), str(r["model"]), str(r["seed"]))]
        for k in (*keys, "iterations"):
            g[k].append(float(r[k]))
    out: dict[str, dict[str, Any]] = {}
    for (start, model, seed), g in groups.items():
        s = out.setdefault(f"{start}|{model}", {"start": start, "model": model, "seeds": {}})
        s["seeds"][seed] = {k: float(np.median(g[k])) for k in keys} | {
            "iterations": float(np.mean(g["iterations"]))
        }
    for s in out.values():
        per = list(s["seeds"].values())
        for k in (*keys, "iterations"):
            vals = np.array([p[k] for p in per])
            s[k] = float(vals.mean())
            s[k + "_sd"] = float(vals.std(ddof=1)) if len(vals) > 1 else 0.0
        stats = [
            runs["seeds"][seed].get(s["model"], {}) for seed in s["seeds"] if seed in runs["seeds"]
        ]
        trained = bool(stats) and s["model"] not in (TRIVIAL, FIX)
        s["steps"] = int(np.mean([st["steps"] for st in stats])) if trained else 0
        s["train_wall_s"] = float(np.mean([st["train_wall_s"] for st in stats])) if trained else 0.0
    return out


MODE_KEYS = (
    "lateral_m", "nearest_mode_m", "centroid_m", "mode_recall", "best_hypothesis_m",
    "mode_recall_k", "best_answer_m",
)  # fmt: skip
MEANS = ("mode_recall", "mode_recall_k", "right_copy")  # fractions: means, not medians


def summarize_modes(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per (start, model), over the samples with more than one mode (``modes`` > 1): each
    seed's median lateral error to the true pose, to the nearest mode and from the modes'
    centroid, the fraction of answers on the right copy (their nearest mode the true one:
    the error to it is the error to the truth), its mean mode recall and median
    best-hypothesis error (where a choice rule's rows have them), then the mean over
    seeds; {} where no row has modes."""
    groups: dict[tuple[str, str, str], dict[str, list[float]]] = defaultdict(
        lambda: defaultdict(list)
    )
    for r in rows:
        if str(r.get("modes") or "1") in ("", "1"):
            continue
        g = groups[(str(r["start"]), str(r["model"]), str(r["seed"]))]
        g["modes"].append(float(r["modes"]))
        for k in MODE_KEYS:
            if str(r.get(k, "")) != "":
                g[k].append(float(r[k]))
        # the true pose is one of the modes: the nearest is it exactly when no other is nearer
        g["right_copy"].append(float(float(r["lateral_m"]) <= float(r["nearest_mode_m"]) + 1e-6))
    out: dict[str, dict[str, Any]] = {}
    for (start, model, seed), g in groups.items():
        s = out.setdefault(f"{start}|{model}", {"seeds": {}})
        s["samples"] = len(g["modes"])
        s["modes"] = sorted({int(m) for m in g["modes"]})
        s["seeds"][seed] = {
            k: float(np.mean(g[k]) if k in MEANS else np.median(g[k]))
            for k in (*MODE_KEYS, "right_copy")
            if g[k]
        }
    for s in out.values():
        per = list(s["seeds"].values())
        for k in (*MODE_KEYS, "right_copy"):
            if all(k in p for p in per):
                s[k] = float(np.mean([p[k] for p in per]))
    return out


def _mode_lines(start: str, order: list[str], modes: dict[str, dict[str, Any]]) -> list[str]:
    """The many-valued samples' table of one row set (nothing where it has none)."""
    here = [(m, modes[f"{start}|{m}"]) for m in order if f"{start}|{m}" in modes]
    if not here:
        return []
    n, counts = here[0][1]["samples"], "/".join(map(str, here[0][1]["modes"]))
    lines = [
        "",
        f"Many-valued truth: the {n} samples whose footprint lies in a look-alike patch ({counts} "
        "modes). Mean over seeds of each seed's median error to the true pose, to the nearest "
        "mode and from the modes' centroid (mode averaging is near it and far from both "
        "others); the fraction of answers on the right copy (nearer the true pose than any "
        "other mode); for a choice rule's rows, the mean fraction of the modes that one of its "
        "hypotheses (up to three) reaches within 500 m, and the median best-hypothesis error"
        + (
            "; and the same counted from every one of its K answers."
            if any("mode_recall_k" in s for _, s in here)
            else "."
        ),
        "",
        "| model | true pose (m) | nearest mode (m) | modes' centroid (m) | right copy "
        "| mode recall | best hypothesis (m) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    every = any("mode_recall_k" in s for _, s in here)  # runs from before it: as they were
    if every:
        lines[-2] += " mode recall, all K answers | best of K answers (m) |"
        lines[-1] += "---:|---:|"
    for model, s in here:
        recall = f"{s['mode_recall']:.2f}" if "mode_recall" in s else ""
        best = f"{s['best_hypothesis_m']:,.0f}" if "best_hypothesis_m" in s else ""
        line = (
            f"| {model} | {s['lateral_m']:,.0f} | {s['nearest_mode_m']:,.0f} "
            f"| {s['centroid_m']:,.0f} | {s['right_copy']:.2f} | {recall} | {best} |"
        )
        if every:
            k = f"{s['mode_recall_k']:.2f}" if "mode_recall_k" in s else ""
            b = f"{s['best_answer_m']:,.0f}" if "best_answer_m" in s else ""
            line += f" {k} | {b} |"
        lines.append(line)
    return lines


def _pm(mean: float, sd: float, digits: int) -> str:
    return f"{mean:,.{digits}f} ± {sd:,.{digits}f}"


TRAINING_HELD_OUT = "Training scenes (held-out poses of the training dates)"
TRAINING_SAME_POSES = (
    "Training scenes (the test set's poses on the training dates: not held out, "
    "train_eval_seed = eval_seed)"
)
TITLES = {
    "uninformed": "Test scenes, uninformed first hint (a unit normal draw), refined until it converges",
    "informed": "Test scenes, informed first hint (a noisy position fix), refined until it converges",
    "uninformed-train": "Training scenes (held-out poses of the training dates), uninformed first hint",
}
TITLES_POSED = {
    "uninformed": "Test split, uninformed first hint (a unit normal draw), refined until it converges",
    "informed": "Test split, informed first hint (a noisy position fix), refined until it converges",
    "uninformed-train": "Training split (a sample of its images, centre-cropped), uninformed first hint",
}


def render_tables(
    summary: dict[str, dict[str, Any]],
    runs: dict[str, Any],
    reference: list[Reference] | None = None,
    posed: bool = False,
    modes: dict[str, dict[str, Any]] | None = None,
    held_out: bool = True,
) -> str:
    """The tables of every row set; ``reference`` rows (published numbers) in the test set's
    uninformed table, labelled as not measured here; ``posed``: a posed-image set's titles;
    ``modes`` (``summarize_modes``): each set's many-valued samples, below its table;
    ``held_out`` False: the training dates' poses were the test set's (a folder whose
    ``train_eval_seed`` is its ``eval_seed``), and the titles say so rather than "held out"."""
    order = [TRIVIAL, FIX, *runs["models"]]
    seeds = sorted(runs["seeds"], key=int)
    six = any("position_m" in v for v in summary.values())
    columns = COLUMNS_6DOF if six else COLUMNS
    main = columns[0][1]  # the error "not trained" is judged by
    parts = []
    more = sorted(
        {v["start"] for v in summary.values() if fix_sigma(v["start"]) is not None},
        key=lambda x: fix_sigma(x) or 0.0,
    )
    more += sorted(  # the cloudy sets: the test scenes' first, each by its cover
        {v["start"] for v in summary.values() if cloud_cover(v["start"]) is not None},
        key=lambda x: (on_training_dates(x), cloud_cover(x)),
    )
    for start in (*STARTS, *more):
        if not any(v["start"] == start for v in summary.values()):
            continue  # a run from before this row set existed, or none of posed 6-DoF images
        trivial = summary.get(f"{start}|{TRIVIAL}")
        fix = summary.get(f"{start}|{FIX}")
        head = " | ".join(title for title, _, _ in columns)
        sigma, cover = fix_sigma(start), cloud_cover(start)
        if sigma is not None:
            title = (
                f"Test scenes, informed first hint (a position fix {sigma:,.0f} m off), refined "
                "until it converges"
            )
        elif cover is not None:
            where = TRAINING_HELD_OUT if on_training_dates(start) else "Test scenes"
            title = (
                f"{where} under synthetic clouds ({100 * cover[0]:g}-{100 * cover[1]:g} % "
                "cover, the same samples as the clear set's), uninformed first hint"
            )
        else:
            title = (TITLES_POSED if posed else TITLES)[start]
        if not held_out:
            title = title.replace(TRAINING_HELD_OUT, TRAINING_SAME_POSES)
        lines = [
            f"### {title}",
            "",
            f"Mean ± standard deviation over {len(seeds)} seed(s) ({', '.join(seeds)}) of each seed's median error.",
            "",
            f"| model | {head} | refinement iterations | training steps | training time (s) | note |",
            "|---|" + "---:|" * len(columns) + "---:|---:|---:|---|",
        ]
        for model in order:
            s = summary.get(f"{start}|{model}")
            if s is None:
                continue
            note = ""
            if model == TRIVIAL:
                note = (
                    "the mean pose, not the fix"
                    if start.startswith("informed")
                    else "always the mean training pose"
                )
            elif model == FIX:
                note = "the first hint alone: a network must beat it to add to the fix"
            elif trivial is not None and s[main] > BEATS * trivial[main]:
                note = "**not trained**: does not clearly beat the mean pose"
            elif fix is not None and s[main] >= fix[main]:
                note = "does not improve on the fix"
            if len(s["seeds"]) < len(seeds):  # a model run for only some of the seeds
                have = ", ".join(sorted(s["seeds"], key=int))
                note = "; ".join(x for x in (note, f"seed(s) {have} only") if x)
            cells = " | ".join(_pm(s[k], s[k + "_sd"], d) for _, k, d in columns)
            lines.append(
                f"| {model} | {cells} | {s['iterations']:.1f} | {s['steps']:,} "
                f"| {s['train_wall_s']:,.0f} | {note} |"
            )
        if start == "uninformed":
            for ref in reference or []:
                cells = " | ".join(
                    f"{ref.median[k]:,.{d}f}" if k in ref.median else "" for _, k, d in columns
                )
                steps = f"{ref.steps:,}" if ref.steps else ""
                lines.append(
                    f"| {ref.label} | {cells} |  | {steps} |  | the paper's number, not "
                    f"measured here ({ref.source}) |"
                )
        lines += _mode_lines(start, order, modes or {})
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"


def recompute(out: Path) -> str:
    runs_path = out / "runs.json"
    if not runs_path.is_file():
        raise TrainerError(f"{runs_path}: missing; run hinted-experiment run first")
    runs = json.loads(runs_path.read_text())
    cfg = read_config(out / "config.yaml") if (out / "config.yaml").is_file() else None
    rows = read_predictions(predictions_in(out))
    reference = cfg.reference if cfg is not None else []
    posed = cfg is not None and cfg.dataset is not None
    held_out = cfg is None or posed or cfg.train_eval_seed != cfg.eval_seed
    return render_tables(
        summarize(rows, runs), runs, reference, posed, summarize_modes(rows), held_out
    )


def by_altitude(rows: list[dict[str, Any]], runs: dict[str, Any], edges: Sequence[float]) -> str:
    """``table --by-altitude``: each row set's median lateral error per model in altitude
    bands (``edges`` in metres, ascending: bands [edges[i], edges[i + 1])), the mean over
    seeds of each seed's median, with each band's sample count and, where samples have
    modes, how many are many-valued. From the predictions alone; not part of table.md."""
    if len(edges) < 2 or any(b <= a for a, b in itertools.pairwise(edges)):
        raise TrainerError(
            f"--by-altitude {list(edges)}: give at least two ascending altitudes, metres"
        )
    if rows and "altitude" not in rows[0]:
        raise TrainerError("--by-altitude: these predictions have no altitude (posed images)")
    bands = list(itertools.pairwise(edges))
    # (start, model, band) -> seed -> lateral errors; (start, band) -> sample indices
    errors: dict[tuple[str, str, int], dict[str, list[float]]] = defaultdict(
        lambda: defaultdict(list)
    )
    samples: dict[tuple[str, int], set[tuple[str, str]]] = defaultdict(set)
    many: dict[tuple[str, int], set[tuple[str, str]]] = defaultdict(set)
    for r in rows:
        if is_extra(r):
            continue
        altitude = float(r["altitude"])
        band = next((i for i, (lo, hi) in enumerate(bands) if lo <= altitude < hi), None)
        if band is None:
            continue
        start = str(r["start"])
        errors[(start, str(r["model"]), band)][str(r["seed"])].append(float(r["lateral_m"]))
        sample = (str(r["seed"]), str(r["index"]))
        samples[(start, band)].add(sample)
        if str(r.get("modes") or "1") not in ("", "1"):
            many[(start, band)].add(sample)
    order = [TRIVIAL, FIX, *runs["models"]]
    starts = [s for s in (*STARTS, *sorted({k[0] for k in errors} - set(STARTS))) if any(
        k[0] == s for k in errors
    )]  # fmt: skip
    heads = [f"{lo:,.0f}-{hi:,.0f} m" for lo, hi in bands]
    lines = [
        "Median lateral error (m) by the sample's true altitude: the mean over seeds of each "
        "seed's median in each band.",
    ]
    for start in starts:
        seeds = {seed for (s, _m, _b), per in errors.items() if s == start for seed in per}
        counts = [len(samples[(start, b)]) // max(1, len(seeds)) for b in range(len(bands))]
        where = [
            f"{n} ({len(many[(start, b)]) // max(1, len(seeds))} many-valued)"
            if any(many.values())
            else str(n)
            for b, n in enumerate(counts)
        ]
        lines += ["", f"Row set: {start}", "", "| model | " + " | ".join(heads) + " |"]
        lines.append("|---|" + "---:|" * len(bands))
        lines.append("| samples | " + " | ".join(where) + " |")
        for model in order:
            cells = []
            for b in range(len(bands)):
                per = errors.get((start, model, b))
                cells.append(f"{np.mean([np.median(v) for v in per.values()]):,.0f}" if per else "")
            if any(cells):
                lines.append(f"| {model} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
