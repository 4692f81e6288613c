"""Scoring against a many-valued truth: where several places give the same image (the
synthetic region's look-alike patches, ``protocols.Lookalikes``), every one of them is a
right answer, and the paper's argument is about which a network gives.

Each sample has its modes, the (x, y) of every pose that gives its image (the evaluation
set's ``SampleInfo.modes``; none recorded: its own pose only). Against them:

- ``nearest_mode_m``: the lateral error to the nearest mode (a network that picks one of
  the look-alike places, and localizes within it, scores well);
- ``centroid_m``: the distance from the modes' centroid (mode averaging, plain regression's
  answer to a many-valued map, scores near zero here and badly on both other errors);
- from K answers per image (``hinted-eval --hints K``): ``recall``, the fraction of an
  image's modes that some answer reaches within ``radius`` metres, and the best of the K
  answers' lateral errors to the nearest mode.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from trainer.infer.evaluate import EvalResult

F64 = npt.NDArray[np.float64]
Modes = Sequence[tuple[float, float]]
MODE_RADIUS_M = 500.0
"""A mode is recalled by an answer within this many metres of it (hinted-eval's table)."""


def mode_arrays(modes: Sequence[Modes], truth_xy: F64) -> list[F64]:
    """Each sample's modes as a (M, 2) array, its own position where none are recorded."""
    return [
        np.asarray(m, np.float64) if len(m) else truth_xy[i][None, :].astype(np.float64)
        for i, m in enumerate(modes)
    ]


def mode_errors(pred_xy: F64, truth_xy: F64, modes: Sequence[Modes]) -> dict[str, F64]:
    """Per sample: the lateral error to the nearest mode and the distance from the modes'
    centroid, of (N, 2) predictions."""
    arrays = mode_arrays(modes, truth_xy)
    nearest = np.array([np.hypot(*(m - p).T).min() for m, p in zip(arrays, pred_xy, strict=True)])
    centroid = np.array(
        [np.hypot(*(m.mean(axis=0) - p)) for m, p in zip(arrays, pred_xy, strict=True)]
    )
    return {"nearest_mode_m": nearest, "centroid_m": centroid}


def recall_and_best(
    answers: F64, truth_xy: F64, modes: Sequence[Modes], radius: float
) -> dict[str, F64]:
    """From (K, N, 2) answers: per sample, the fraction of its modes that some answer is
    within ``radius`` metres of, and the smallest of the K lateral errors to the nearest
    mode."""
    arrays = mode_arrays(modes, truth_xy)
    recall, best = np.empty(len(arrays)), np.empty(len(arrays))
    for i, m in enumerate(arrays):
        d = np.hypot(*(answers[:, i, None, :] - m[None]).transpose(2, 0, 1))  # (K, M)
        recall[i] = float((d.min(axis=0) <= radius).mean())
        best[i] = float(d.min())
    return {"recall": recall, "best_of_k_m": best}


def many_valued(modes: Sequence[Modes]) -> npt.NDArray[np.bool_]:
    """Which samples have more than one mode."""
    return np.array([len(m) > 1 for m in modes], dtype=bool)


def mode_table(results: Sequence[EvalResult], modes: Sequence[Modes], radius: float) -> str:
    """hinted-eval's table of the many-valued samples: per model, the median lateral error to
    the true pose and to the nearest mode, and the distance from the modes' centroid; with a
    choice rule's hypotheses (up to three an image), the mean recall of the modes within
    ``radius`` metres and the median best-of-hypotheses error. Results with several answers
    per image and no rule are left out (each image's answers are not one row)."""
    amb = many_valued(modes)
    n_modes = sorted({len(m) for m, a in zip(modes, amb, strict=True) if a})
    lines = [
        f"many-valued truth: {int(amb.sum())} of {len(modes)} samples lie in a look-alike patch "
        f"({'/'.join(map(str, n_modes))} modes); on them, medians (recall: of the modes, "
        f"within {radius:.0f} m of a hypothesis):",
        f"{'model':<44} {'true pose':>10} {'nearest mode':>13} {'centroid':>9} "
        f"{'recall':>7} {'best hyp.':>10}",
    ]
    for r in results:
        pred, truth = r.predictions, r.truth
        if len(pred) != len(modes):
            continue
        xy = r.predictions_xy()
        t_xy = truth[:, :2]
        e = mode_errors(xy[amb], t_xy[amb], [m for m, a in zip(modes, amb, strict=True) if a])
        true_m = np.hypot(*(xy[amb] - t_xy[amb]).T)
        recall = best = "-"
        if r.top is not None:
            rb = hypothesis_scores(r, modes, radius)
            recall = f"{rb['recall'][amb].mean():.2f}"
            best = f"{np.median(rb['best_of_k_m'][amb]):.0f} m"
        lines.append(
            f"{r.name:<44} {np.median(true_m):>8.0f} m {np.median(e['nearest_mode_m']):>11.0f} m "
            f"{np.median(e['centroid_m']):>7.0f} m {recall:>7} {best:>10}"
        )
    return "\n".join(lines)


def add_mode_columns(rows: list[dict[str, object]], r: EvalResult, modes: Sequence[Modes]) -> None:
    """The optional ``modes``, ``nearest_mode_m`` and ``centroid_m`` columns of one aerial
    evaluation's prediction rows (``protocols.predictions.OPTIONAL``), where its set holds
    many-valued samples and it answered once per image; otherwise nothing."""
    if len(rows) != len(modes) or not many_valued(modes).any():
        return
    e = mode_errors(r.predictions_xy(), r.truth[:, :2], modes)
    for i, row in enumerate(rows):
        row["modes"] = max(1, len(modes[i]))
        row["nearest_mode_m"] = float(e["nearest_mode_m"][i])
        row["centroid_m"] = float(e["centroid_m"][i])
    if r.top is not None:  # a choice rule's hypotheses (up to three): which modes they reach
        rb = hypothesis_scores(r, modes, MODE_RADIUS_M)
        for i, row in enumerate(rows):
            row["mode_recall"] = float(rb["recall"][i])
            row["best_hypothesis_m"] = float(rb["best_of_k_m"][i])
    if r.answers_xy is not None:  # and every one of the K answers, not the top three
        ra = recall_and_best(r.answers_xy, r.truth[:, :2], modes, MODE_RADIUS_M)
        for i, row in enumerate(rows):
            row["mode_recall_k"] = float(ra["recall"][i])
            row["best_answer_m"] = float(ra["best_of_k_m"][i])


def hypothesis_scores(r: EvalResult, modes: Sequence[Modes], radius: float) -> dict[str, F64]:
    """``recall_and_best`` of a choice rule's top hypotheses (``r.top``), every image."""
    from protocols import from_targets

    assert r.top is not None
    hyps = [np.array([from_targets(h[None])[0, :2] for h, _ in t]) for t in r.top]
    k = max(len(h) for h in hyps)
    answers = np.stack([np.concatenate([h, h[-1:].repeat(k - len(h), 0)]) for h in hyps], 1)
    return recall_and_best(answers, r.truth[:, :2], modes, radius)


def top_positions(top: str) -> F64:
    """The (k, 2) positions of a predictions row's ``top`` cell ("x y altitude heading
    support; ...")."""
    return np.array(
        [[float(v) for v in part.split()[:2]] for part in top.split(";") if part.strip()]
    )
