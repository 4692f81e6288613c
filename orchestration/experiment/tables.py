"""The experiment's tables, recomputed from the predictions and runs.json alone."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from orchestration.experiment.config import FIX, STARTS, TRIVIAL
from trainer.errors import TrainerError
from trainer.evaluate import KEYS
from trainer.predictions import read_predictions

BEATS = 0.75  # "clearly beats the mean pose": at most this fraction of its lateral error


def summarize(rows: list[dict[str, Any]], runs: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per (start, model): medians per seed, their mean and spread, iterations, steps, times."""
    groups: dict[tuple[str, str, str], dict[str, list[float]]] = defaultdict(
        lambda: defaultdict(list)
    )
    for r in rows:
        g = groups[(str(r["start"]), str(r["model"]), str(r["seed"]))]
        for k in (*KEYS, "iterations"):
            g[k].append(float(r[k]))
    out: dict[str, dict[str, Any]] = {}
    for (start, model, seed), g in groups.items():
        s = out.setdefault(f"{start}|{model}", {"start": start, "model": model, "seeds": {}})
        s["seeds"][seed] = {k: float(np.median(g[k])) for k in KEYS} | {
            "iterations": float(np.mean(g["iterations"]))
        }
    for s in out.values():
        per = list(s["seeds"].values())
        for k in (*KEYS, "iterations"):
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


def _pm(mean: float, sd: float, digits: int) -> str:
    return f"{mean:,.{digits}f} ± {sd:,.{digits}f}"


def render_tables(summary: dict[str, dict[str, Any]], runs: dict[str, Any]) -> str:
    order = [TRIVIAL, FIX, *runs["models"]]
    seeds = sorted(runs["seeds"], key=int)
    parts = []
    for start in STARTS:
        if not any(v["start"] == start for v in summary.values()):
            continue  # a run from before this row set existed
        trivial = summary.get(f"{start}|{TRIVIAL}")
        fix = summary.get(f"{start}|{FIX}")
        title = {
            "uninformed": "Test scenes, uninformed first hint (a unit normal draw), refined until it converges",
            "informed": "Test scenes, informed first hint (a noisy position fix), refined until it converges",
            "uninformed-train": "Training scenes (held-out poses of the training dates), uninformed first hint",
        }[start]
        lines = [
            f"### {title}",
            "",
            f"Mean ± standard deviation over {len(seeds)} seed(s) ({', '.join(seeds)}) of each seed's median error.",
            "",
            "| model | lateral (m) | heading (°) | altitude (m) | refinement iterations | training steps | training time (s) | note |",
            "|---|---:|---:|---:|---:|---:|---:|---|",
        ]
        for model in order:
            s = summary.get(f"{start}|{model}")
            if s is None:
                continue
            note = ""
            if model == TRIVIAL:
                note = (
                    "the mean pose, not the fix"
                    if start == "informed"
                    else "always the mean training pose"
                )
            elif model == FIX:
                note = "the first hint alone: a network must beat it to add to the fix"
            elif trivial is not None and s["lateral_m"] > BEATS * trivial["lateral_m"]:
                note = "**not trained**: does not clearly beat the mean pose"
            elif fix is not None and s["lateral_m"] >= fix["lateral_m"]:
                note = "does not improve on the fix"
            if len(s["seeds"]) < len(seeds):  # a model run for only some of the seeds
                have = ", ".join(sorted(s["seeds"], key=int))
                note = "; ".join(x for x in (note, f"seed(s) {have} only") if x)
            lines.append(
                f"| {model} | {_pm(s['lateral_m'], s['lateral_m_sd'], 0)} | {_pm(s['heading_deg'], s['heading_deg_sd'], 1)} "
                f"| {_pm(s['altitude_m'], s['altitude_m_sd'], 0)} | {s['iterations']:.1f} | {s['steps']:,} "
                f"| {s['train_wall_s']:,.0f} | {note} |"
            )
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"


def recompute(out: Path) -> str:
    runs_path = out / "runs.json"
    if not runs_path.is_file():
        raise TrainerError(f"{runs_path}: missing; run hinted-experiment run first")
    runs = json.loads(runs_path.read_text())
    return render_tables(summarize(read_predictions(out / "predictions.csv"), runs), runs)
