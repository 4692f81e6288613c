"""The experiment's plots: convergence against training steps, the hint-scale sweep,
footprints on a test scene (over the overview a render server sent), and on a many-valued
region one ambiguous sample's modes and answers."""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from orchestration.experiment.config import TRIVIAL, ModelSpec
from protocols import Camera, Overview, footprint_corners, from_targets, poses_from_array
from trainer.infer.evaluate import KEYS, EvalResult
from trainer.infer.modes import top_positions


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    # JPEG for the scene photographs (a fifth of the PNG), PNG for line plots
    fig.savefig(path, dpi=110, **({"pil_kwargs": {"quality": 85}} if path.suffix == ".jpg" else {}))
    _plt().close(fig)
    return path


def plot_convergence(out: Path, runs: dict[str, Any], six: bool = False) -> Path | None:
    """Median lateral and heading error (``six``: position and orientation) against training
    steps (the paper's convergence figure): on the test scenes, and below on held-out poses
    of the training scenes where the logs have them; averaged over the seeds that have the
    curve in runs.json."""
    # the convergence columns: (lateral, heading) on the test scenes, then on the training ones
    sets = {"test scenes": (1, 2), "training scenes, held-out poses": (4, 5)}
    curves: dict[str, dict[int, list[list[float]]]] = {}
    for label in runs["models"]:
        for per_model in runs["seeds"].values():
            for p in per_model.get(label, {}).get(
                "convergence", []
            ):  # curves kept before the training-scene columns have 4 values
                p = [*p, *[math.nan] * (7 - len(p))]
                curves.setdefault(label, defaultdict(list))[int(p[0])].append(p)
    shown = [
        (name, cols)
        for name, cols in sets.items()
        if any(not math.isnan(p[cols[0]]) for c in curves.values() for ps in c.values() for p in ps)
    ]
    if not shown:
        return None
    plt = _plt()
    fig, axes = plt.subplots(len(shown), 2, figsize=(10, 3.4 * len(shown)), squeeze=False)
    for row, (name, cols) in zip(axes, shown, strict=True):
        for i, label in enumerate(runs["models"]):
            by_step = curves.get(label, {})
            steps = [s for s in sorted(by_step) if not math.isnan(by_step[s][0][cols[0]])]
            if not steps:  # a multi-hint row: no training of its own, no curve, no legend entry
                continue
            for ax, c in zip(row, cols, strict=True):
                ys = [np.nanmean([p[c] for p in by_step[s]]) for s in steps]
                ax.plot(steps, ys, marker=".", color=f"C{i % 10}", label=label)
        first, second = ("position", "orientation") if six else ("lateral", "heading")
        row[0].set_ylabel(f"median {first} error (m)\n{name}")
        row[1].set_ylabel(f"median {second} error (°)\n{name}")
        for ax in row:
            ax.set_xlabel("training step")
        row[0].set_yscale("log")
    axes[0][0].legend(fontsize=7)
    return _save(fig, out / "convergence.png")


def plot_sweep(
    out: Path, scales: list[float], specs: list[ModelSpec], summary: dict[str, dict[str, Any]]
) -> Path:
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    for ax, k, unit in zip(axes, KEYS, ("m", "°", "m"), strict=True):
        ys = [summary[f"uninformed|{s.label}"][k] for s in specs[: len(scales)]]
        ax.plot(scales, ys, marker="o", label="single scale")
        mix = summary.get(f"uninformed|{specs[-1].label}")
        if mix is not None:
            ax.axhline(mix[k], color="C1", ls="--", label="mixture")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("training hint noise scale (whitened units)")
        ax.set_ylabel(f"median {k.split('_')[0]} error ({unit})")
    axes[0].legend(fontsize=7)
    return _save(fig, out / "hint_scale.png")


def draw_footprints(
    overview: Overview,
    camera: Camera,
    results: list[EvalResult],
    scenes: list[str],
    path: Path,
    n: int = 4,
    title: str = "",
) -> Path:
    """True and predicted footprints of ``n`` samples of the overview's scene, one panel per
    model, the heading edge drawn thick."""
    d = overview.header.scene
    idx = [i for i, s in enumerate(scenes) if s == d.id][:n]
    models = [r for r in results if r.name != TRIVIAL]
    plt = _plt()
    fig, axes = plt.subplots(1, len(models), figsize=(4.2 * len(models), 4.4), squeeze=False)
    extent = (d.bounds.left, d.bounds.right, d.bounds.bottom, d.bounds.top)
    for ax, r in zip(axes[0], models, strict=True):
        ax.imshow(overview.image, extent=extent)
        true_poses = poses_from_array(r.truth[idx])
        pred = from_targets(r.predictions[idx])
        pred[:, 2] = np.maximum(pred[:, 2], 1.0)  # a footprint needs a positive altitude
        for t, p in zip(true_poses, poses_from_array(pred), strict=True):
            for pose, color in ((t, "lime"), (p, "red")):
                poly = footprint_corners(pose, camera)
                ring = np.vstack([poly, poly[:1]])
                ax.plot(ring[:, 0], ring[:, 1], color=color, lw=1.2)
                ax.plot(poly[:2, 0], poly[:2, 1], color=color, lw=2.5)  # the heading edge
        ax.set_title(f"{r.name}, {title}\n(green: truth, red: prediction)", fontsize=8)
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.tick_params(labelsize=6)
    return _save(fig, path)


def pick_ambiguous(rows: list[dict[str, Any]], modes: list[list[list[float]]]) -> int | None:
    """The test sample the many-valued figure shows: among the uninformed test rows of
    samples with several modes (in the overview's scene), the one whose multi-hint row
    ends with the most hypotheses (ties: the lowest index); None where there is none."""
    best: tuple[int, int] | None = None
    for r in rows:
        if r["start"] != "uninformed":
            continue
        i = int(r["index"])
        if i >= len(modes) or len(modes[i]) < 2:
            continue
        n = len(top_positions(str(r["top"]))) if r.get("top") else 0
        if best is None or (n, -i) > (best[0], -best[1]):
            best = (n, i)
    return None if best is None else best[1]


def draw_modes(
    overview: Overview,
    camera: Camera,
    rows: list[dict[str, Any]],
    image: np.ndarray,
    index: int,
    modes: list[list[float]],
    path: Path,
    seed: str,
) -> Path:
    """One ambiguous test sample: its crop, and on the overview its modes (every place
    that gives this image, the true one marked), the modes' centroid (where plain
    regression's average lands), each single-answer row's prediction and each multi-hint
    row's hypotheses (their support in the legend)."""
    d = overview.header.scene
    extent = (d.bounds.left, d.bounds.right, d.bounds.bottom, d.bounds.top)
    mine = [
        r
        for r in rows
        if r["start"] == "uninformed" and int(r["index"]) == index and str(r["seed"]) == seed
    ]
    plt = _plt()
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(14.0, 5.0), width_ratios=[1, 2.4])
    ax0.imshow(image)
    ax0.set_title(f"test sample {index}: the crop ({len(modes)} places give it)", fontsize=8)
    ax0.axis("off")
    ax1.imshow(overview.image, extent=extent)
    truth = mine[0]
    pose = poses_from_array(np.array([[float(truth[k]) for k in ("x", "y", "altitude", "yaw")]]))
    for k, (x, y) in enumerate(modes):
        at = pose[0].model_copy(update={"x": x, "y": y})
        ring = footprint_corners(at, camera)
        ring = np.vstack([ring, ring[:1]])
        true = abs(x - pose[0].x) < 1e-6 and abs(y - pose[0].y) < 1e-6
        ax1.plot(ring[:, 0], ring[:, 1], color="lime", lw=2.2 if true else 1.0,
                 label=("modes (thick: the true one)" if k == 0 else None))  # fmt: skip
    cx, cy = np.mean(np.asarray(modes), axis=0)
    ax1.plot(cx, cy, marker="*", ms=14, color="white", mec="black", ls="", label="modes' centroid")
    colors = iter(["red", "orange", "deepskyblue", "magenta", "yellow", "cyan", "white", "violet"])
    for r in mine:
        if r["model"] == TRIVIAL or r["model"].startswith("the position fix"):
            continue
        c = next(colors, "black")
        if r.get("top"):
            hyp = top_positions(str(r["top"]))
            support = [p.split()[4] for p in str(r["top"]).split(";") if p.strip()]
            ax1.plot(hyp[:, 0], hyp[:, 1], marker="o", ms=9, mfc="none", mew=2, color=c, ls="",
                     label=f"{r['model']}: hypotheses (support {', '.join(support)})")  # fmt: skip
        else:
            ax1.plot(float(r["pred_x"]), float(r["pred_y"]), marker="X", ms=10, color=c,
                     mec="black", ls="", label=f"{r['model']}: answer")  # fmt: skip
    ax1.set_xlim(extent[0], extent[1])
    ax1.set_ylim(extent[2], extent[3])
    ax1.tick_params(labelsize=6)
    ax1.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    ax1.set_title(f"uninformed first hint, seed {seed}", fontsize=8)
    return _save(fig, path)
